"""Speed of the train–track–bridge simulator (wired into `make bench`).

``run()`` returns

- ``sim_seconds_per_wall_second``: simulated seconds per wall-clock second of one
  blind-test run (profile 1, state 1, run 0) on one core, the structure already
  factorised (``structure_setup_s`` is that one-off cost, per batch and worker);
- ``run_wall_s`` and ``run_sim_s``: that run's wall time and record length;
- ``blind_test_wall_s``: wall time of the whole default blind-test scenario
  (``railopt simulate problems/blind-test.toml``: 14 batches, its default runs per
  batch) on every core of this machine, and ``blind_test_runs``, ``workers``;
- CPU-time figures beside the wall-clock ones (``sim_seconds_per_cpu_second``,
  ``blind_test_cpu_s``) and the load average: on a machine shared with other jobs the
  wall-clock figures say more about the others than about the simulator.

Run as a script it prints them as JSON.
"""

from __future__ import annotations

import json
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from railopt.simulate.coupled import StructureSolver, simulate_run  # noqa: E402
from railopt.simulate.scenarios import plan_scenario, simulate_scenario  # noqa: E402
from railopt.vehicles import make_vehicle  # noqa: E402

PROBLEM = ROOT / "problems" / "blind-test.toml"


def single_run() -> dict:
    plan = plan_scenario(PROBLEM)
    bp = plan.batches[0]
    r = bp.runs[0]
    t0 = time.perf_counter()
    spec = plan.structures[(bp.profile_index, bp.state_index)]
    solver = StructureSolver(spec.build(), plan.dt_out / plan.substeps)
    setup = time.perf_counter() - t0
    system = make_vehicle(plan.model, dict(plan.actual) | r.local).system()
    profile = plan.profiles[bp.profile_index]
    t0, c0 = time.perf_counter(), time.process_time()
    simulate_run(solver, system, profile, r.speed_mps, plan.x1_start, r.n_out, plan.substeps)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    sim = (r.n_out - 1) * plan.dt_out
    return {
        "sim_seconds_per_wall_second": sim / wall,
        "sim_seconds_per_cpu_second": sim / cpu,
        "run_wall_s": wall,
        "run_sim_s": sim,
        "structure_dofs": solver.n,
        "structure_setup_s": setup,
        "time_step_s": plan.dt_out / plan.substeps,
    }


def _cpu() -> float:
    """CPU seconds of this process and its finished children (the workers)."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def whole_scenario() -> dict:
    plan = plan_scenario(PROBLEM)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        c0 = _cpu()
        paths = simulate_scenario(PROBLEM, Path(tmp) / "bt", progress=False)
        wall, cpu = time.perf_counter() - t0, _cpu() - c0
    return {
        "blind_test_wall_s": wall,
        "blind_test_cpu_s": cpu,
        "load_average_1min": os.getloadavg()[0],
        "blind_test_batches": len(paths),
        "blind_test_runs": sum(len(b.runs) for b in plan.batches),
        "workers": os.cpu_count(),
    }


def run() -> dict:
    return single_run() | whole_scenario()


if __name__ == "__main__":
    print(json.dumps(run(), indent=1))
