"""Which MR-IL route is best where: D by every route against the truth, per scenario.

    python scripts/route_study.py PROBLEM_OR_BATCHES... [--out DIR] [--runs N]

Each argument is a scenario (``problems/*.toml``, simulated into ``DIR/<name>/batches``
unless the same scenario is there already) or a folder of batches (e.g. a blind test's
``out/blind-test/batches``). Every batch is assessed as ``railopt assess`` does (carriage
model, defaults); then, against its site's healthy baselines, D1 and D2 are computed by
every route the lines have and scored against ``d1_true`` / ``d2_true`` of truth.json
(read only to score). Prints, per batch, each route's errors and the width of its 95 %
bootstrap interval, the route the rule (:data:`railopt.damage.BEST_ROUTE_RULE`) picks,
and per scenario the largest and mean error of the picked route and of each route.

The README's "Route rule" figures come from

    python scripts/route_study.py problems/span-3m.toml problems/span-5m.toml \
        problems/span-30m.toml out/blind-test/batches out/blind-test-noisy/batches
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from railopt.assess import assess  # noqa: E402
from railopt.batch import read_batch, read_truth  # noqa: E402
from railopt.blindtest import simulate_cached  # noqa: E402
from railopt.damage import best_route, damage  # noqa: E402

ROUTES = ("cross", "cross-gls", "weights", "bridge")


def batch_folders(arg: str, out: Path, runs) -> list[Path]:
    path = Path(arg)
    if path.suffix == ".toml":
        return simulate_cached(path, out / path.stem / "batches", runs=runs)
    return sorted(p.parent for p in path.glob("*/batch.json"))


def study(paths: list[Path]) -> dict:
    """Errors of D1, D2 (points) and interval widths per damaged batch and route."""
    result = assess([(str(p), read_batch(p)) for p in paths])
    ok = [b for b in result.batches if b.analysis is not None]
    for b in result.batches:
        if b.analysis is None:
            print(f"  {Path(b.path).name}: {b.error}", file=sys.stderr)
    rows = []
    for b in ok:
        site = b.analysis.batch.site
        if site.healthy:
            continue
        base = [
            o.analysis.influence
            for o in ok
            if o.analysis.batch.site.id == site.id and o.analysis.batch.site.healthy
        ]
        if not base:
            continue
        il, truth = b.analysis.influence, read_truth(b.path)
        row = {"batch": Path(b.path).name, "picked": best_route(il, base), "routes": {}}
        for route in ROUTES:
            try:
                dm = damage(il, base, route=route)
            except Exception:  # a route this batch lacks, or an upward line
                continue
            row["routes"][route] = (
                dm.D1_percent - truth["d1_true"],
                dm.D2_percent - truth["d2_true"],
                dm.D1_ci95[1] - dm.D1_ci95[0],
                dm.D2_ci95[1] - dm.D2_ci95[0],
            )
        row["error_ratio"] = max(g.cross_error_ratio for g in [il, *base])
        rows.append(row)
    return rows


def summary(rows, route=None) -> str:
    errs = [abs(e) for r in rows for e in r["routes"].get(route or r["picked"], (np.nan,) * 2)[:2]]
    errs = np.array(errs, float)
    if not len(errs) or np.all(np.isnan(errs)):
        return "–"
    return f"{np.nanmax(errs):.2f} / {np.nanmean(errs):.2f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("inputs", nargs="+", help="scenario .toml files or folders of batches")
    ap.add_argument("--out", type=Path, default=Path("out/route-study"))
    ap.add_argument("--runs", type=int, default=None, help="runs per batch (scenarios)")
    args = ap.parse_args(argv)
    table = []
    for arg in args.inputs:
        print(f"== {arg}")
        rows = study(batch_folders(arg, args.out, args.runs))
        for r in rows:
            cells = " | ".join(
                f"{k} {v[0]:+.2f} {v[1]:+.2f} (±{v[2] / 2:.1f} ±{v[3] / 2:.1f})"
                for k, v in r["routes"].items()
            )
            print(f"{r['batch']:24s} error {r['error_ratio']:.3f} picks {r['picked']:9s} {cells}")
        table.append([arg, summary(rows)] + [summary(rows, k) for k in ROUTES])
    print("\n| scenario | picked route | " + " | ".join(ROUTES) + " |")
    print("|---" * (len(ROUTES) + 2) + "|")
    for row in table:
        print("| " + " | ".join(row) + " |")
    print("(largest / mean |error| of D1 and D2 over the damaged batches, points)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
