"""How a batch's cross line moves along each principal axis of its vehicle posterior.

For one batch, analysed with its fit's own properties (refinement off), prints per axis
of the posterior of ln φ (:data:`railopt.vehicle_uncertainty.PHI_KEYS`): its sd, its three
largest components, and the change of ln(mid) and ln(area) of the cross line (%, its λ,
no bootstrap) at −1, −½, +½ and +1 sd: a line that responds linearly there is what
:func:`railopt.vehicle_uncertainty.line_gradient` assumes.

    .venv/bin/python scripts/sigma_points.py BATCH
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from railopt.assess import analyse_batch  # noqa: E402
from railopt.batch import read_batch  # noqa: E402
from railopt.errors import RailoptError  # noqa: E402
from railopt.vehicle_uncertainty import PHI_KEYS, cross_stats_at  # noqa: E402

FRACTIONS = (-1.0, -0.5, 0.5, 1.0)


def axes(path: Path) -> list[str]:
    batch = read_batch(path)
    an = analyse_batch(str(path), batch, calibrate_globals=True, refine=False)
    il = an.influence
    stats_at = cross_stats_at(batch, an.properties, il)

    def stats(step):
        s = stats_at(step)
        return np.log(np.abs([s["mid"], s["area"]]))

    s0 = stats(np.zeros(len(PHI_KEYS)))
    w, V = np.linalg.eigh(il.vehicle.cov)
    out = [
        "| axis sd % | along | Δ ln mid % at −1, −½, +½, +1 sd | Δ ln area % |",
        "|---|---|---|---|",
    ]
    for k in np.flatnonzero(w > 1e-12):
        step = np.sqrt(w[k]) * V[:, k]
        d = np.array([stats(f * step) - s0 for f in FRACTIONS]) * 100
        along = ", ".join(f"{PHI_KEYS[j]} {V[j, k]:+.2f}" for j in np.argsort(-abs(V[:, k]))[:3])
        out.append(f"| {100 * np.sqrt(w[k]):.2f} | {along} | "
                   + " ".join(f"{x:+.2f}" for x in d[:, 0]) + " | "
                   + " ".join(f"{x:+.2f}" for x in d[:, 1]) + " |")  # fmt: skip
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("batch", type=Path)
    args = ap.parse_args(argv)
    try:
        print("\n".join(axes(args.batch)))
    except RailoptError as exc:  # a batch that cannot be read or analysed: one line
        print(f"sigma_points: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
