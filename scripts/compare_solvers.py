"""Compare the calibration solvers per scenario (problems/*.toml) or on batch folders.

For CE and every gradient solver: CPU seconds (``time.process_time`` of the whole
``calibrate`` call, build included, after one untimed build that every method then
shares; the least of three calls, CE's one: the machine is shared, wall time is not a
measure),
IPOPT / generation iterations, the objective, the median errors of speed, m_v and I_v
against ``truth.json``, the formulation; optionally (``--ap``) the calibrated APs
against the true ones (``truth_ap/``) in the 1-25 m band. With ``--problems``, each
scenario is simulated once (its first profile, one healthy state, ``--runs`` runs) into
``--cache``. Writes ``OUT/compare.json``, ``OUT/compare.md`` (the table, also printed)
and figures: ``OUT/fig10_<batch>.png`` (estimated vs true per run, the paper's Figure
10) and ``OUT/convergence_<batch>.png`` (objective vs wall time).

    .venv/bin/python scripts/compare_solvers.py --problems problems/blind-test.toml,... --out OUT
    .venv/bin/python scripts/compare_solvers.py --problems all --runs 10 --out OUT
    .venv/bin/python scripts/compare_solvers.py DIR --out OUT [--methods ce,ipopt,...]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from scipy.signal import butter, sosfiltfilt

from railopt.batch import CARRIAGE, read_batch, read_truth, read_truth_ap
from railopt.calibration import build_problem, calibrate
from railopt.errors import RailoptError
from railopt.profiles import profile_batch
from railopt.properties import Properties, RunProperties, default_properties

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_METHODS = ("ipopt-constrained", "ipopt-condensed", "lsq", "ce")
#: Scenario files that are not batches of a carriage blind test (vehicle tables, beams).
NOT_SCENARIOS = ("vehicles.toml", "mril-beam.toml", "ap-recovery.toml")


def scenario_batch(problem: Path, cache: Path, runs: int, seed: int = 7) -> Path:
    """The scenario's first profile in one healthy state with ``runs`` runs, simulated
    once into ``cache``; returns the batch folder."""
    from railopt.simulate.scenarios import simulate_scenario

    out = cache / f"{problem.stem}-runs{runs}-seed{seed}"
    done = sorted(p.parent for p in (out / "batches").glob("*/truth.json"))
    if done:
        return done[0]
    out.mkdir(parents=True, exist_ok=True)
    toml = out / "scenario.toml"
    toml.write_text(
        f'extends = "{problem.resolve().as_posix()}"\n'
        f"[scenario]\nruns = {runs}\n[bridge]\ndamage_percent = [0.0]\n"
        'state_names = ["healthy"]\n[profile]\ncount = 1\n'
    )
    (path, *_) = simulate_scenario(toml, out / "batches", runs=runs, seed=seed, progress=False)
    return Path(path)


def truth_matrix(truth) -> np.ndarray:
    nan = float("nan")  # a 2-axle vehicle has no body mass unknowns
    return np.array([[r.get("m_v", nan), r.get("I_v", nan), r["speed_mps"]] for r in truth["runs"]])


def ap_band_error(batch, props, band_m=(1.0, 25.0), t_skip=0.5, analysis="carriage"):
    """Relative RMS error of the APs against ``truth_ap`` in a wavelength band, off-bridge.

    Both are band-passed in time at [v / λ_max, v / λ_min] with the run's true speed
    (from truth.json when present, else the calibrated one) and compared where the axle
    is off the bridge. Returns the median over runs and axles.
    """
    truth = read_truth(batch.path) or {}
    prof = profile_batch(batch, props, analysis)
    errs = []
    for i, (run, rp) in enumerate(zip(batch.runs, prof.runs, strict=True)):
        try:
            tap = read_truth_ap(batch.path, run.stem)
        except Exception:  # noqa: BLE001 - no truth AP for this run
            return float("nan")
        v = truth["runs"][i]["speed_mps"] if truth else rp.speed_mps
        fs = batch.sample_rate_hz
        hi = min(v / band_m[0], 0.45 * fs)
        sos = butter(4, [v / band_m[1], hi], btype="band", fs=fs, output="sos")
        for h in range(rp.ap_time.shape[0]):
            col = f"axle{h + 1}_m"
            if col not in tap:
                continue
            n = min(len(tap[col]), rp.ap_time.shape[1])
            a = sosfiltfilt(sos, rp.ap_time[h, :n])
            b = sosfiltfilt(sos, tap[col][:n] - tap[col][0])
            ok = (rp.x[h, :n] < -1.0) & (run.time_s[:n] > t_skip)
            if ok.sum() > 100:
                errs.append(np.sqrt(np.mean((a[ok] - b[ok]) ** 2) / np.mean(b[ok] ** 2)))
    return float(np.median(errs)) if errs else float("nan")


def compare_batch(path: Path, methods, ce_options=None, ap=True, repeat: int = 3) -> dict:
    batch = read_batch(path)
    truth = read_truth(path)
    tr = truth_matrix(truth)
    lm = batch.vehicle.local_mean
    site = np.array([lm.get("m_v", np.nan), lm.get("I_v", np.nan)])
    analysis = "carriage" if batch.vehicle.model == CARRIAGE else "halfcar"
    gps = np.array([r.speed_gps_mps for r in batch.runs])
    out = {
        "batch": str(path),
        "runs": len(batch.runs),
        "truth": tr.tolist(),
        "site_mean_abs_err": np.abs(site[None] / tr[:, :2] - 1).mean(axis=0).tolist(),
        "gps_median_abs_err": float(np.median(np.abs(gps / tr[:, 2] - 1))),
        "site_mean": site.tolist(),
        "gps": gps.tolist(),
        "methods": {},
    }
    if ap:
        # site means + GPS, and the floor: the true local properties with the batch's
        # (reference) globals, which the calibration does not touch
        base = default_properties(batch)
        out["ap_band_err_reference"] = ap_band_error(batch, base)
        true_local = tuple(
            RunProperties(r.file, {"m_v": t[0], "I_v": t[1]}, t[2])
            for r, t in zip(base.runs, tr, strict=True)
        )
        out["ap_band_err_true_locals"] = ap_band_error(
            batch, Properties(base.model, base.global_, true_local)
        )
    # The signal processing a problem's build shares (filters, delays) is remembered by
    # content within the process: built once untimed, every method then pays the same.
    build_problem(batch, analysis)
    for m in methods:
        opts = dict(ce_options or {}) if m == "ce" else {}
        cpus = []
        for _ in range(1 if m == "ce" else repeat):  # the least of a few: a shared machine
            c0 = time.process_time()
            res = calibrate(batch, method=m, analysis=analysis, **opts)
            cpus.append(time.process_time() - c0)
        cpu = min(cpus)
        e = res.theta / tr - 1
        site_level = res.extra["theta_site_level"] / tr - 1
        rec = {
            "cpu_seconds": cpu,
            "formulation": res.formulation,
            "seconds": res.seconds,
            "build_seconds": res.build_seconds,
            "objective": res.objective,
            "converged": res.converged,
            "status": res.status,
            "evaluations": res.evaluations,
            "iterations": res.iterations,
            "estimate": res.theta.tolist(),
            "median_abs_err": np.median(np.abs(e), axis=0).tolist(),
            "mean_abs_err": np.abs(e).mean(axis=0).tolist(),
            "site_level_median_abs_err": np.median(np.abs(site_level), axis=0).tolist(),
            "site_level_mean_abs_err": np.abs(site_level).mean(axis=0).tolist(),
            "delay_speed_median_abs_err": float(
                np.median(np.abs(res.delay_speed_mps / tr[:, 2] - 1))
            ),
            "posterior_sd_rel_median": np.nanmedian(res.posterior_sd / res.theta, axis=0).tolist(),
            "data_share_median": np.nanmedian(res.data_share, axis=0).tolist(),
            "history": res.history,
            "build_cpu_seconds": res.extra.get("build_cpu_seconds"),
            "ipopt_timings": res.extra.get("timings"),
        }
        if ap:
            rec["ap_band_err"] = ap_band_error(batch, res.properties)
        out["methods"][m] = rec
        print(
            f"  {path.name} {m}: {cpu:.1f} s CPU, F {res.objective:.6g}, "
            f"median |err| m_v {rec['median_abs_err'][0]:.2%} I_v {rec['median_abs_err'][1]:.2%} "
            f"v {rec['median_abs_err'][2]:.3%}",
            file=sys.stderr,
            flush=True,
        )
    return out


def table(results) -> str:
    """One row per batch and method: CPU s, iterations, F, median |error| of v, m_v, I_v."""
    head = (
        "| scenario | runs | method | formulation | CPU s | iterations | F | conv | "
        "v err | m_v err | I_v err |\n|---|---|---|---|---|---|---|---|---|---|---|\n"
    )
    rows = []
    for r in results:
        name = r.get("scenario") or Path(r["batch"]).name
        for m, d in r["methods"].items():
            e = d["median_abs_err"]
            rows.append(
                f"| {name} | {r['runs']} | {m} | {d['formulation']} | {d['cpu_seconds']:.1f} | "
                f"{d['iterations']} | {d['objective']:.7g} | {'yes' if d['converged'] else 'NO'} | "
                f"{e[2]:.3%} | {e[0]:.2%} | {e[1]:.2%} |"
            )
    return head + "\n".join(rows) + "\n"


def figures(results, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    for r in results:
        name = Path(r["batch"]).name
        tr = np.array(r["truth"])
        fig, axes = plt.subplots(3, 1, figsize=(9, 9), sharex=True)
        labels = ("m_v (kg)", "I_v (kg m²)", "v (m/s)")
        idx = np.arange(len(tr))
        for j, ax in enumerate(axes):
            ax.plot(idx, tr[:, j], "ko", mfc="none", label="true")
            if j < 2:
                ax.axhline(r["site_mean"][j], color="0.6", ls="--", lw=1, label="site mean")
            else:
                ax.plot(idx, r["gps"], "x", color="0.5", label="GPS")
            for m, d in r["methods"].items():
                ax.plot(idx, np.array(d["estimate"])[:, j], ".", label=m)
            ax.set_ylabel(labels[j])
        axes[0].legend(ncol=3, fontsize=8)
        axes[-1].set_xlabel("run")
        fig.suptitle(f"{name}: calibrated local properties (Figure 10)")
        fig.tight_layout()
        fig.savefig(out / f"fig10_{name}.png", dpi=110)
        plt.close(fig)
        fig, ax = plt.subplots(figsize=(7, 4.5))
        for m, d in r["methods"].items():
            h = np.array(d["history"])
            if len(h):
                ax.semilogy(np.maximum(h[:, 0], 1e-3), h[:, 1], label=m)
        ax.set_xscale("log")
        ax.set_xlabel("wall time, s (shared machine)")
        ax.set_ylabel("objective F")
        ax.legend()
        ax.set_title(f"{name}: convergence")
        fig.tight_layout()
        fig.savefig(out / f"convergence_{name}.png", dpi=110)
        plt.close(fig)


def _batches(args) -> list[tuple[str | None, Path]]:
    if args.problems:
        names = args.problems.split(",")
        if names == ["all"]:
            files = sorted(
                p for p in (ROOT / "problems").glob("*.toml") if p.name not in NOT_SCENARIOS
            )
        else:
            files = [Path(n) for n in names]
        return [(f.stem, scenario_batch(f, args.cache, args.runs)) for f in files]
    roots = (
        [args.root]
        if (args.root / "batch.json").exists()
        else sorted(d for d in args.root.iterdir() if (d / "batch.json").exists())
    )
    if args.max_batches:
        roots = roots[: args.max_batches]
    return [(None, r) for r in roots if (r / "truth.json").exists()]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("root", type=Path, nargs="?", help="directory of batch folders (or one batch)")
    p.add_argument("--problems", help="scenario files, comma-separated, or 'all' (problems/)")
    p.add_argument("--runs", type=int, default=10, help="runs of a scenario's batch (default 10)")
    p.add_argument("--cache", type=Path, default=Path("/tmp/railopt-compare-solvers"))
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--methods", default=",".join(DEFAULT_METHODS))
    p.add_argument("--max-batches", type=int, default=0)
    p.add_argument("--population", type=int, default=0, help="CE population (default: CE's)")
    p.add_argument("--ap", action="store_true", help="also compare the APs with truth_ap/")
    args = p.parse_args(argv)
    if not args.problems and args.root is None:
        p.error("give a batch directory or --problems")
    if args.root is not None and not args.root.is_dir():
        p.error(f"{args.root}: no such batch directory")
    methods = [m for m in args.methods.split(",") if m]
    ce_opts = {"population": args.population} if args.population else {}
    args.out.mkdir(parents=True, exist_ok=True)
    results = []
    try:
        for scenario, path in _batches(args):
            rec = compare_batch(path, methods, ce_opts, ap=args.ap)
            rec["scenario"] = scenario
            results.append(rec)
            (args.out / "compare.json").write_text(json.dumps(results, indent=1))
    except RailoptError as e:  # a bad batch or scenario: one line, what was done is kept
        print(f"compare_solvers: error: {e}", file=sys.stderr)
        return 2
    md = table(results)
    (args.out / "compare.md").write_text(md)
    print(md)
    figures(results, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
