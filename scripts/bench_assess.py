"""Benchmark: CPU seconds of one core to assess one 10-run batch against its baseline.

``run()`` returns a dict; ``python scripts/bench_assess.py`` prints it as JSON.

Data: the independent sample ``short-culvert`` (two batches of 10 runs, each its own
unit, 9 m culvert, 1 kHz). What ``assess_seconds_per_batch_10_runs`` counts is what
``railopt ingest`` does for a new batch of a site whose healthy baseline is already in
the store (:mod:`railopt.ingest`: ``analyse``, ``compare``, ``write_artefacts``):

1. the batch's analysis, ``analyse_batch(..., calibrate_globals=True, refine=True)``:
   the calibration of its runs (IPOPT, condensed), the fit of its unit's globals, the
   within-bogie refinement, the profiles and dynamic loads, the MR-ILs with their
   bootstrap, the track condition;
2. D1, D2 against the baseline's analysis (``damage``, its bootstrap included);
3. its ``assessment.json``, ``report.md`` and figures (matplotlib Agg) in a temporary
   folder.

Not counted: reading the batch, importing the modules (matplotlib's too, which
``railopt.report`` imports on first use: once per ingest process, not per batch), and the
baseline's own analysis (done first, as the store holds it). ``time.process_time`` of
this process, one BLAS thread (``scripts/bench.py`` pins the process to one core); the
stages' own times are given beside the total. Each stage starts from memos that hold
nothing of the batch (``railopt.memo``), as a new batch finds them.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
SAMPLE = ROOT / "tests" / "data" / "short-culvert"


def _analysis(path: Path):
    from railopt.batch import read_batch
    from railopt.ingest import analyse

    batch = read_batch(path)
    out = analyse(str(path), batch, "carriage", "ipopt")
    if isinstance(out, str):
        raise RuntimeError(out)
    return batch, out


def _clear_memos() -> None:
    from railopt import apparent_profile, zerophase
    from railopt.calibration import speed

    for memo in (apparent_profile._STATES, speed._SPEEDS, zerophase._ZI):
        memo.clear()


#: Repetitions of the assessment; the least total is reported (as ``timeit`` does): on a
#: shared machine the same code's CPU time varies by a quarter from one run to the next.
REPEAT = 3


def _once(path: Path, batch, base) -> dict:
    """One timed assessment of ``batch`` against ``base``, from empty memos."""
    from railopt.ingest import analyse, compare, write_artefacts

    _clear_memos()
    clock = time.process_time
    t0 = clock()
    analysis = analyse(str(path), batch, "carriage", "ipopt")
    t1 = clock()
    d = compare(analysis, [base])
    t2 = clock()
    with tempfile.TemporaryDirectory() as tmp:
        write_artefacts(Path(tmp), "carriage", "ipopt", analysis, d)
    t3 = clock()
    return {
        "assess_seconds_per_batch_10_runs": t3 - t0,
        "analysis_s": t1 - t0,
        "damage_s": t2 - t1,
        "report_and_figures_s": t3 - t2,
        "D1_percent": d.D1_percent,
        "D2_percent": d.D2_percent,
    }


def run(repeat: int = REPEAT) -> dict:
    from railopt.batch import read_batch
    from railopt.report import _plt

    _plt()  # matplotlib's import: once per process (module doc)
    _, base = _analysis(SAMPLE / "healthy")
    path = SAMPLE / "later"
    batch = read_batch(path)
    times = [_once(path, batch, base) for _ in range(repeat)]
    best = min(times, key=lambda t: t["assess_seconds_per_batch_10_runs"])
    return {
        "sample": "short-culvert/later against short-culvert/healthy",
        "runs": len(batch.runs),
        **best,
        "all_totals_s": [round(t["assess_seconds_per_batch_10_runs"], 3) for t in times],
        "clock": f"time.process_time, one process, one BLAS thread; least of {repeat}",
    }


if __name__ == "__main__":
    print(json.dumps(run(), indent=1))
