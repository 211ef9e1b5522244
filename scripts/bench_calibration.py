"""Benchmark of the calibration: IPOPT against Cross-Entropy on one batch, in one run.

``run()`` calibrates one batch (by default a 50-run healthy blind-test batch simulated
on first use into ``BENCH_CACHE``) with every method asked for and returns their wall
times, objectives and accuracies against ``truth.json``, and the ratio of IPOPT's time
to CE's. Printed as JSON when run as a script:

    .venv/bin/python scripts/bench_calibration.py [--batch DIR] [--methods ipopt,ce,lsq]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
BENCH_CACHE = Path("/tmp/railopt-bench-calibration")


def default_batch(runs: int = 50, seed: int = 7) -> Path:
    """A healthy blind-test batch (one profile, one state) with ``runs`` runs, cached."""
    from railopt.simulate.scenarios import simulate_scenario

    out = BENCH_CACHE / f"runs{runs}-seed{seed}"
    batch = out / "batches" / "profile-1_state-1"
    if (batch / "truth.json").exists():
        return batch
    out.mkdir(parents=True, exist_ok=True)
    toml = out / "scenario.toml"
    toml.write_text(
        f'extends = "{ROOT / "problems" / "blind-test.toml"}"\n'
        f"[scenario]\nruns = {runs}\n[bridge]\ndamage_percent = [0.0]\n[profile]\ncount = 1\n"
    )
    simulate_scenario(toml, out / "batches", runs=runs, seed=seed, progress=False)
    return batch


def run(batch_dir: Path | None = None, methods=("ipopt", "ce"), **ce_options) -> dict:
    """Calibrate one batch with each method; times and accuracies in one dict."""
    from railopt.batch import read_batch, read_truth
    from railopt.calibration import calibrate

    path = Path(batch_dir) if batch_dir else default_batch()
    batch = read_batch(path)
    truth = read_truth(path)
    tr = np.array([[r["m_v"], r["I_v"], r["speed_mps"]] for r in truth["runs"]])
    site = np.array([batch.vehicle.local_mean["m_v"], batch.vehicle.local_mean["I_v"]])
    out = {
        "batch": str(path),
        "runs": len(batch.runs),
        "site_mean_mean_abs_err": dict(
            zip(("m_v", "I_v"), np.abs(site / tr[:, :2] - 1).mean(axis=0).tolist(), strict=True)
        ),
        "methods": {},
    }
    for m in methods:
        t0 = time.perf_counter()
        res = calibrate(batch, method=m, **(ce_options if m == "ce" else {}))
        wall = time.perf_counter() - t0
        e = np.abs(res.theta / tr - 1)
        out["methods"][m] = {
            "solver_seconds": res.seconds,
            "wall_seconds_with_build": wall,
            "objective": res.objective,
            "converged": res.converged,
            "evaluations": res.evaluations,
            "iterations": res.iterations,
            "median_abs_err": dict(zip(("m_v", "I_v", "v"), np.median(e, 0).tolist(), strict=True)),
            "mean_abs_err": dict(zip(("m_v", "I_v", "v"), e.mean(0).tolist(), strict=True)),
            "site_level_median_abs_err": dict(
                zip(
                    ("m_v", "I_v", "v"),
                    np.median(np.abs(res.extra["theta_site_level"] / tr - 1), 0).tolist(),
                    strict=True,
                )
            ),
        }
    ms = out["methods"]
    if "ipopt" in ms and "ce" in ms:
        out["ipopt_over_ce_time"] = ms["ipopt"]["solver_seconds"] / ms["ce"]["solver_seconds"]
        out["ipopt_objective_minus_ce"] = ms["ipopt"]["objective"] - ms["ce"]["objective"]
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=Path)
    p.add_argument("--methods", default="ipopt,ce")
    p.add_argument("--population", type=int, default=0)
    args = p.parse_args(argv)
    opts = {"population": args.population} if args.population else {}
    print(json.dumps(run(args.batch, tuple(args.methods.split(",")), **opts), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
