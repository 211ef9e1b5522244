"""Profile bias and track-compliance bias of the MR-IL, before and after their removal.

    python scripts/mril_bias.py HEALTHY[,HEALTHY...] OTHER... --out DIR
                                [--model carriage|halfcar] [--properties truth|default]

For a site's healthy batch(es) (comma-separated: pooled) and its other batches: the
paper's raw J⁰ (Eq 16–17 on the raw APs: profile and compliance in it), its bridge part
(compliance removed), the profile-free cross MR-IL, and the damage indicators of every route against
``d1_true`` / ``d2_true`` of truth.json. Writes PNG figures (matplotlib Agg) and
``mril_bias.json`` into DIR and prints a table. ``--properties truth`` uses each run's
true masses and speed and the true global properties (tests this stage alone).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from railopt.batch import LOCAL_KEYS, read_batch, read_truth  # noqa: E402
from railopt.damage import damage  # noqa: E402
from railopt.influence import mr_il  # noqa: E402
from railopt.profiles import profile_batch  # noqa: E402
from railopt.properties import Properties, RunProperties, default_properties  # noqa: E402


def true_properties(batch, truth) -> Properties:
    """Each run's true local properties and speed, and the true global properties."""
    keys = LOCAL_KEYS[batch.vehicle.model]
    runs = tuple(
        RunProperties(r.file, {k: t[k] for k in keys}, t["speed_mps"])
        for r, t in zip(batch.runs, truth["runs"], strict=True)
    )
    glob = dict(batch.vehicle.global_) | dict(truth.get("global_actual") or {})
    return Properties(batch.vehicle.model, glob, runs)


def analyse(path, model, which, routes):
    batch = read_batch(path)
    truth = read_truth(path) or {}
    props = true_properties(batch, truth) if which == "truth" else default_properties(batch)
    prof = profile_batch(batch, props, model)
    il = mr_il(prof, batch.site.bridge_length_m, site_id=batch.site.id, routes=routes)
    return batch, truth, il


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("healthy")
    ap.add_argument("others", nargs="+")
    ap.add_argument("--out", required=True)
    ap.add_argument("--model", choices=("carriage", "halfcar"), default="carriage")
    ap.add_argument("--properties", choices=("truth", "default"), default="truth")
    ap.add_argument("--profile-route", action="store_true", help="also the profile route")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    routes = ("raw", "cross", "profile") if args.profile_route else ("raw", "cross")

    healthy = args.healthy.split(",")
    base = [analyse(h, args.model, args.properties, routes) for h in healthy]
    hils = [b[2] for b in base]
    hil = hils[0]
    res = [(Path(h).name, b[1], b[2]) for h, b in zip(healthy, base, strict=True)]
    for p in args.others:
        _, t, il = analyse(p, args.model, args.properties, routes)
        res.append((Path(p).name, t, il))

    rows = []
    print(f"{'batch':>16} {'d1_true':>8} {'d2_true':>8} | {'route':>7} {'D1':>7} {'D2':>7}")
    for name, t, il in res:
        dm = damage(il, hils)
        row = {
            "batch": name,
            "d1_true": t.get("d1_true"),
            "d2_true": t.get("d2_true"),
            "best_route": dm.route,
            "D1": dm.D1_percent,
            "D2": dm.D2_percent,
            "D1_ci95": dm.D1_ci95,
            "D2_ci95": dm.D2_ci95,
            "D1_paper": dm.D1_paper_percent,
            "D2_paper": dm.D2_paper_percent,
            "by_route": dm.by_route,
            "compliance_m_per_N": il.compliance_m_per_N,
            "lam": {k: v for k, v in il.lam.items() if k != "raw_runs"},
        }
        rows.append(row)
        for r, (d1, d2) in dm.by_route.items():
            print(
                f"{name:>16} {t.get('d1_true', np.nan):8.2f} {t.get('d2_true', np.nan):8.2f} "
                f"| {r:>7} {d1:7.2f} {d2:7.2f}"
            )
        print(
            f"{'':>16} {'':>8} {'':>8} | {'best':>7} {dm.D1_percent:7.2f} {dm.D2_percent:7.2f}"
            f"  CI {dm.D1_ci95[0]:.1f}..{dm.D1_ci95[1]:.1f}"
            f" / {dm.D2_ci95[0]:.1f}..{dm.D2_ci95[1]:.1f}"
        )

    # Figure 1: before (raw J⁰, profile and compliance in it) / after (cross MR-IL).
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.2))
    for name, _t, il in res:
        ax[0].plot(il.x, il.j0_mean * 1e9, label=name)
        ax[1].plot(il.x, il.lines["bridge"].value * 1e9, label=name)
        ax[2].plot(il.cross_x, il.cross * 1e9, label=name)
    ax[0].set_title("before: paper's raw J⁰ (mean of runs)")
    ax[1].set_title(f"J⁰ bridge part (compliance {hil.compliance_m_per_N * 1e9:.2f} nm/N removed)")
    ax[2].set_title("after: profile-free cross MR-IL J¹(x, x−d)")
    for a in ax:
        a.set_xlabel("x, m")
        a.set_ylabel("nm/N")
        a.grid(alpha=0.3)
    ax[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "mril_before_after.png", dpi=90)
    plt.close(fig)

    # Figure 2: indicators by route against the truth.
    fig, ax = plt.subplots(1, 2, figsize=(12, 4.2))
    names = [r["batch"] for r in rows]
    xs = np.arange(len(rows))
    for k, what in enumerate(("D1", "D2")):
        a = ax[k]
        truth = [r[f"{what.lower()}_true"] for r in rows]
        a.plot(xs, truth, "k*", ms=12, label="truth (deck only)")
        routes_all = list(rows[0]["by_route"])
        for j, rt in enumerate(routes_all):
            vals = [r["by_route"][rt][k] for r in rows]
            a.bar(xs + (j - len(routes_all) / 2) * 0.18, vals, 0.18, label=rt)
        a.set_xticks(xs, names, rotation=20, fontsize=7)
        a.set_ylabel(f"{what}, %")
        a.set_title(
            f"{what} by route (paper = raw J⁰; bridge = compliance removed; cross = profile-free)",
            fontsize=8,
        )
        a.grid(alpha=0.3)
        a.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "indicators_by_route.png", dpi=90)
    plt.close(fig)
    (out / "mril_bias.json").write_text(json.dumps(rows, indent=1, default=float))
    for key in ("D1", "D2", "D1_paper", "D2_paper"):
        truth_key = "d1_true" if key.startswith("D1") else "d2_true"
        errs = [abs(r[key] - r[truth_key]) for r in rows if r[truth_key] is not None]
        if errs:
            print(f"max |{key} - {truth_key}| = {max(errs):.2f} points over {len(errs)} batches")
    print(f"wrote {out}/mril_before_after.png, indicators_by_route.png, mril_bias.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
