"""Half-car (and carriage) MR-IL damage indicators on the blind test against the truth.

    python scripts/halfcar_mril.py BT_DIR [--model halfcar|carriage] [--speeds true|gps]
                                   [--masses mean|truth] [--cache DIR] [--routes auto,...]

For every batch of a simulated blind test (``railopt simulate problems/blind-test.toml``):
APs with the true global properties, the site-mean (or true) masses and the true (or GPS)
speeds; MR-IL by :func:`railopt.influence.mr_il`; D1, D2 by :func:`railopt.damage.damage`
against the healthy batch(es) of the site; prints the errors against ``d1_true`` /
``d2_true`` of truth.json (read only to build the properties named and to score).
"""

from __future__ import annotations

import argparse
import os
import pickle
import sys
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


from railopt.batch import LOCAL_KEYS, read_batch, read_truth  # noqa: E402
from railopt.damage import damage  # noqa: E402
from railopt.influence import mr_il  # noqa: E402
from railopt.profiles import profile_batch  # noqa: E402
from railopt.properties import Properties, RunProperties  # noqa: E402


def properties(batch, truth, masses, speeds) -> Properties:
    keys = LOCAL_KEYS[batch.vehicle.model]
    runs = []
    for r, t in zip(batch.runs, truth["runs"], strict=True):
        local = {k: (t[k] if masses == "truth" else batch.vehicle.local_mean[k]) for k in keys}
        v = t["speed_mps"] if speeds == "true" else r.speed_gps_mps
        runs.append(RunProperties(r.file, local, v))
    glob = dict(batch.vehicle.global_) | dict(truth.get("global_actual") or {})
    return Properties(batch.vehicle.model, glob, tuple(runs))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("bt")
    ap.add_argument("--model", choices=("carriage", "halfcar"), default="halfcar")
    ap.add_argument("--speeds", choices=("true", "gps"), default="true")
    ap.add_argument("--masses", choices=("mean", "truth"), default="mean")
    ap.add_argument("--cache", default=None, help="folder for pickled APs")
    ap.add_argument("--routes", default="auto", help="comma-separated routes to print")
    ap.add_argument(
        "--body-correction",
        choices=("off", "quasi_static", "run_misfit"),
        default="off",
        help="mr_il's body_correction (opt-in common-mode corrections of the half-car)",
    )
    ap.add_argument("--margin", type=float, default=None, help="mr_il's margin_m, m")
    args = ap.parse_args(argv)
    bc = False if args.body_correction == "off" else args.body_correction
    dirs = sorted(p for p in Path(args.bt).iterdir() if (p / "batch.json").exists())
    ils, truths, healthy = {}, {}, {}
    for p in dirs:
        batch = read_batch(p)
        truth = read_truth(p)
        cache = None
        if args.cache:
            tag = f"{p.name}_{args.model}_{args.speeds}_{args.masses}.pkl"
            cache = Path(args.cache) / tag
        if cache is not None and cache.exists():
            prof = pickle.loads(cache.read_bytes())
        else:
            prof = profile_batch(
                batch, properties(batch, truth, args.masses, args.speeds), args.model
            )
            if cache is not None:
                cache.parent.mkdir(parents=True, exist_ok=True)
                cache.write_bytes(pickle.dumps(prof))
        ils[p.name] = mr_il(
            prof,
            batch.site.bridge_length_m,
            site_id=batch.site.id,
            body_correction=bc,
            margin_m=args.margin,
        )
        truths[p.name] = truth
        healthy[p.name] = bool(batch.site.healthy)
    routes = args.routes.split(",")
    print(
        f"{'batch':>18} {'d1_true':>7} {'d2_true':>7} | "
        + " | ".join(f"{r:>8} D1    D2  " for r in routes)
    )
    err = {r: [[], []] for r in routes}
    for name, il in ils.items():
        base = [ils[n] for n, h in healthy.items() if h]
        t = truths[name]
        cells = []
        for r in routes:
            dm = damage(il, base, route=r)
            e1, e2 = dm.D1_percent - t["d1_true"], dm.D2_percent - t["d2_true"]
            err[r][0].append(abs(e1))
            err[r][1].append(abs(e2))
            cells.append(f"{dm.route:>8} {dm.D1_percent:5.1f} {dm.D2_percent:5.1f}")
        cm = il.common_mode
        extra = f" | err {il.cross_error_ratio:.3f}"
        if cm is not None:
            extra += f" a {cm.a:+.3f} b {cm.b:+.3f} R2 {cm.explained:.2f}"
        print(f"{name:>18} {t['d1_true']:7.2f} {t['d2_true']:7.2f} | " + " | ".join(cells) + extra)
    for r in routes:
        print(
            f"route {r}: max |D1 - d1_true| = {max(err[r][0]):.2f}, "
            f"max |D2 - d2_true| = {max(err[r][1]):.2f} over {len(err[r][0])} batches"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
