"""Benchmark: wall time of one batch's joint MR-IL solve in cvxpy/Clarabel.

``run()`` returns a dict; ``python scripts/bench_influence.py`` prints it as JSON.

Data: the independent sample batch ``sample-bridge/healthy`` (6 runs, 15 m span, true
properties from its truth.json) and the same runs repeated to 48 (the size of a paper
batch, 50 runs) — the solve's cost depends on the sizes, not on the values. Times are the
Clarabel solve of the joint problem only (``solve_seconds``), for each route and for the
two forms of the data term (``normal``: nuisance profiled out, the default; ``none``:
every row, the nuisance as variables), plus the whole ``mr_il`` call (GCV, per-run fits
and 100 bootstrap replicates included).
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # the machine's 2 cores are shared

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SAMPLES = Path(os.environ.get("RAILOPT_SAMPLES", ROOT.parent / "shared" / "samples"))


def _profiles():
    from railopt.batch import read_batch, read_truth
    from railopt.profiles import BatchProfiles, profile_batch
    from railopt.properties import Properties, RunProperties

    path = SAMPLES / "sample-bridge" / "healthy"
    if not path.exists():
        path = Path("/work/shared/samples/sample-bridge/healthy")
    batch, truth = read_batch(path), read_truth(path)
    runs = tuple(
        RunProperties(r.file, {"m_v": t["m_v"], "I_v": t["I_v"]}, t["speed_mps"])
        for r, t in zip(batch.runs, truth["runs"], strict=True)
    )
    props = Properties(batch.vehicle.model, dict(truth["global_actual"]), runs)
    p6 = profile_batch(batch, props)
    p48 = BatchProfiles(p6.grid, p6.runs * 8, p6.analysis)
    return batch.site.bridge_length_m, {"6_runs": p6, "48_runs": p48}


def run() -> dict:
    from railopt.influence import mr_il

    L, sets = _profiles()
    out = {"bridge_length_m": L, "solver": "cvxpy + Clarabel", "cases": {}}
    for name, prof in sets.items():
        case = {}
        for compress in ("normal", "none"):
            t0 = time.perf_counter()
            il = mr_il(prof, L, compress=compress, n_boot=100)
            total = time.perf_counter() - t0
            case[compress] = {
                "joint_solve_seconds": {k: round(v, 4) for k, v in il.solve_seconds.items()},
                "mr_il_total_seconds": round(total, 3),
            }
        out["cases"][name] = case
    secs = out["cases"]["48_runs"]["normal"]["joint_solve_seconds"]
    out["joint_solve_seconds_48_runs"] = max(secs.values())
    out["under_one_second"] = out["joint_solve_seconds_48_runs"] < 1.0
    return out


if __name__ == "__main__":
    print(json.dumps(run(), indent=2))
