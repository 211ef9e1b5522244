"""Benchmark: wall time of the within-bogie refinement (:mod:`railopt.refine`) of a batch.

``run()`` returns a dict; ``python scripts/bench_refine.py`` prints it as JSON.

Data: the independent sample batch ``sample-bridge/healthy`` (6 runs, 120 m of approach,
15 m span, 1 kHz) from its reference properties (site-mean masses, GPS speeds): the time
of one residual evaluation (the APs and dynamic loads of every run, their within-bogie
differences off the bridge) and of the whole refinement, with its evaluations and R².
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def run() -> dict:
    from railopt.batch import read_batch
    from railopt.properties import default_properties
    from railopt.refine import _differences, _OffbridgeMap, refine_bogie

    batch = read_batch(ROOT / "tests" / "data" / "sample-bridge" / "healthy")
    props = default_properties(batch)
    differences_at = _OffbridgeMap(batch, _differences(batch, props, "carriage")[3], "carriage")
    t0 = time.perf_counter()
    for _ in range(3):
        differences_at(props)
    one = (time.perf_counter() - t0) / 3
    t0 = time.perf_counter()
    res = refine_bogie(batch, props)
    total = time.perf_counter() - t0
    return {
        "runs": len(batch.runs),
        "residual_evaluation_s": one,
        "refine_s": total,
        "nfev": res.nfev,
        "r2_before": res.r2_before,
        "r2_after": res.r2_after,
    }


if __name__ == "__main__":
    print(json.dumps(run(), indent=1))
