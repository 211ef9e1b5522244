"""Compare the calibration solvers on every batch folder under a directory.

For CE and every gradient solver: per-run errors of m_v, I_v and v against
``truth.json``, wall time, evaluations, convergence history; the delay-based and GPS
speeds; the calibrated APs against the true ones (``truth_ap/``) in the 1-25 m band.
Writes ``OUT/compare.json``, ``OUT/compare.md`` (the table, also printed) and figures:
``OUT/fig10_<batch>.png`` (estimated vs true per run, the paper's Figure 10) and
``OUT/convergence_<batch>.png`` (objective vs wall time).

    .venv/bin/python scripts/compare_solvers.py DIR --out OUT [--methods ce,ipopt,...]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from scipy.signal import butter, sosfiltfilt

from railopt.batch import read_batch, read_truth, read_truth_ap
from railopt.calibration import calibrate
from railopt.profiles import profile_batch
from railopt.properties import Properties, RunProperties, default_properties

DEFAULT_METHODS = ("ce", "ipopt", "ipopt-full", "ipopt-full-gn", "lsq")


def truth_matrix(truth) -> np.ndarray:
    return np.array([[r["m_v"], r["I_v"], r["speed_mps"]] for r in truth["runs"]])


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


def compare_batch(path: Path, methods, ce_options=None, ap=True) -> dict:
    batch = read_batch(path)
    truth = read_truth(path)
    tr = truth_matrix(truth)
    site = np.array([batch.vehicle.local_mean["m_v"], batch.vehicle.local_mean["I_v"]])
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
    for m in methods:
        opts = dict(ce_options or {}) if m == "ce" else {}
        res = calibrate(batch, method=m, **opts)
        e = res.theta / tr - 1
        site_level = res.extra["theta_site_level"] / tr - 1
        rec = {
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
        }
        if ap:
            rec["ap_band_err"] = ap_band_error(batch, res.properties)
        out["methods"][m] = rec
        print(
            f"  {path.name} {m}: {res.seconds:.1f} s, F {res.objective:.4g}, "
            f"median |err| m_v {rec['median_abs_err'][0]:.2%} I_v {rec['median_abs_err'][1]:.2%} "
            f"v {rec['median_abs_err'][2]:.3%}",
            file=sys.stderr,
            flush=True,
        )
    return out


def table(results) -> str:
    head = (
        "| batch | method | runs | wall s | evals | F | conv | m_v med | I_v med | v med | "
        "m_v, I_v med at site level | m_v mean at site level (site mean) | "
        "AP 1-25 m (site/true locals) |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|\n"
    )
    rows = []
    for r in results:
        name = Path(r["batch"]).name
        for m, d in r["methods"].items():
            rows.append(
                f"| {name} | {m} | {r['runs']} | {d['seconds']:.1f} | {d['evaluations']} | "
                f"{d['objective']:.5g} | {'yes' if d['converged'] else 'NO'} | "
                f"{d['median_abs_err'][0]:.2%} | {d['median_abs_err'][1]:.2%} | "
                f"{d['median_abs_err'][2]:.3%} | {d['site_level_median_abs_err'][0]:.2%}, "
                f"{d['site_level_median_abs_err'][1]:.2%} | {d['site_level_mean_abs_err'][0]:.2%} "
                f"({r['site_mean_abs_err'][0]:.2%}) | {d.get('ap_band_err', float('nan')):.2%} "
                f"({r.get('ap_band_err_reference', float('nan')):.2%}/"
                f"{r.get('ap_band_err_true_locals', float('nan')):.2%}) |"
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
        ax.set_xlabel("wall time, s")
        ax.set_ylabel("objective F")
        ax.legend()
        ax.set_title(f"{name}: convergence")
        fig.tight_layout()
        fig.savefig(out / f"convergence_{name}.png", dpi=110)
        plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("root", type=Path, help="directory of batch folders (or one batch)")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--methods", default=",".join(DEFAULT_METHODS))
    p.add_argument("--max-batches", type=int, default=0)
    p.add_argument("--population", type=int, default=0, help="CE population (default: CE's)")
    p.add_argument("--no-ap", action="store_true", help="skip the AP-vs-truth comparison")
    args = p.parse_args(argv)
    roots = (
        [args.root]
        if (args.root / "batch.json").exists()
        else sorted(d for d in args.root.iterdir() if (d / "batch.json").exists())
    )
    if args.max_batches:
        roots = roots[: args.max_batches]
    methods = [m for m in args.methods.split(",") if m]
    ce_opts = {"population": args.population} if args.population else {}
    args.out.mkdir(parents=True, exist_ok=True)
    results = []
    for r in roots:
        if not (r / "truth.json").exists():
            continue
        results.append(compare_batch(r, methods, ce_opts, ap=not args.no_ap))
        (args.out / "compare.json").write_text(json.dumps(results, indent=1))
    md = table(results)
    (args.out / "compare.md").write_text(md)
    print(md)
    figures(results, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
