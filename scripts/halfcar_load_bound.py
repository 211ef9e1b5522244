"""The floor that site-mean axle loads put under a half-car's damage indicators.

    python scripts/halfcar_load_bound.py PROBLEM [--runs 10,30,50] [--draws K]
                                         [--batches DIR] [--seed S]

With the site-mean masses of Section 6.2 every run's deflection is divided by the
site-mean axle load instead of its own. A batch's mean MR-IL then carries ``1 + ε``, the
ratio of its runs' mean axle load to the site-mean one, and ``D = 1 − J_h / J_d`` against
a healthy baseline ``h`` carries the error ``(1 − D)(ε_d − ε_h) / (1 + ε_d)``, whatever
the MR-IL is fitted by: the static load is invisible in accelerations zeroed at rest, so
no analysis of the half-car's own record can tell a heavier run from a stiffer deck.

Prints

* a Monte Carlo of that error alone for the scenario's fleet (its ``[vehicle] mass_sd``,
  vehicle, damage states and track profiles): the largest |error| over the damaged
  batches, median and 90th percentile, and the probability that it stays under 2 points
  (issue 6's target for the half-car), for each number of runs;
* with ``--batches`` (a simulated blind test): the error that each batch's actual runs
  imply (truth.json, read only for this), beside the measured difference between the
  half-car with site-mean masses and with the carriage calibration's masses, when
  ``DIR/../halfcar`` and ``DIR/../halfcar-calibrated-masses`` hold their
  assessment.json (as ``railopt blind-test --out DIR/..`` writes them).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from railopt.batch import CARRIAGE, HALFCAR, LOCAL_KEYS, read_batch, read_truth  # noqa: E402
from railopt.simulate.scenarios import load_scenario  # noqa: E402
from railopt.vehicles import Carriage, make_vehicle, parameter_sets  # noqa: E402

TARGET_POINTS = 2.0


def load_share(model: str, props: dict) -> float:
    """d ln W / d ln m of axle 1's static load W against the body mass m (exact: W is
    linear in the masses)."""
    m_key = LOCAL_KEYS[model][0]
    w0 = make_vehicle(model, props).system().axle_loads()[0]
    w1 = make_vehicle(model, props | {m_key: 2.0 * props[m_key]}).system().axle_loads()[0]
    return float((w1 - w0) / w0)


def d_error(d_percent, eps_d, eps_h):
    """Error of D (points) from the batches' load ratios ε (Eq 24 with J ∝ 1 + ε)."""
    return (100.0 - d_percent) * (eps_d - eps_h) / (1.0 + eps_d)


def monte_carlo(cfg: dict, runs: int, draws: int, rng) -> np.ndarray:
    """Largest |D error| over the damaged batches of the scenario, one per draw."""
    veh = cfg["vehicle"]
    sets = parameter_sets()
    vehicle = sets[veh["parameters"]]
    props = {f: getattr(vehicle, f) for f in vehicle.__dataclass_fields__}
    props = {k: v for k, v in props.items() if v is not None}
    model = CARRIAGE if isinstance(vehicle, Carriage) else HALFCAR
    share = load_share(model, props)
    damage = np.asarray(cfg["bridge"]["damage_percent"], float)
    healthy = damage == 0.0
    n_prof = int(cfg["profile"]["count"])
    if veh.get("same_fleet"):
        return np.zeros(draws)
    # the simulator's draw: m = m_mean max(0.3, 1 + sd N(0, 1))
    z = rng.standard_normal((draws, n_prof, damage.size, runs))
    rel = np.maximum(0.3, 1 + veh["mass_sd"] * z)
    eps = share * (rel.mean(-1) - 1.0)
    eps_h = eps[:, :, healthy].mean(-1, keepdims=True)
    err = d_error(damage[~healthy], eps[:, :, ~healthy], eps_h)
    return np.abs(err).reshape(draws, -1).max(-1)


def actual(batches: Path) -> None:
    dirs = sorted(p for p in batches.iterdir() if (p / "batch.json").exists())
    rows = []
    for d in dirs:
        b, t = read_batch(d), read_truth(d)
        model = b.vehicle.model
        m_key = LOCAL_KEYS[model][0]
        props = dict(b.vehicle.global_) | dict(b.vehicle.local_mean)
        share = load_share(model, props)
        m = np.array([r[m_key] for r in t["runs"]])
        eps = share * (m.mean() / b.vehicle.local_mean[m_key] - 1.0)
        rows.append((d.name, t["profile_id"], t["damage_percent"], t["d1_true"], eps))
    measured = {}
    for name in ("halfcar", "halfcar-calibrated-masses"):
        f = batches.parent / name / "assessment.json"
        if f.exists():
            measured[name] = {
                Path(x["path"]).name: x["D1_percent"] for x in json.loads(f.read_text())["batches"]
            }
    both = len(measured) == 2
    print(f"\n{'batch':24s} {'mean load':>9s} {'implied':>8s}" + ("  measured" if both else ""))
    print(f"{'':24s} {'vs site':>9s} {'D1 err':>8s}" + ("  site − calibrated" if both else ""))
    base = {p: e for _, p, dmg, _, e in rows if dmg == 0.0}
    implied = []
    for name, prof, dmg, d1, eps in rows:
        line = f"{name:24s} {100 * eps:+8.2f}%"
        if dmg != 0.0:
            err = d_error(d1, eps, base[prof])
            implied.append(err)
            line += f" {err:+8.2f}"
            if both:
                diff = measured["halfcar"][name] - measured["halfcar-calibrated-masses"][name]
                line += f"  {diff:+8.2f}"
        print(line)
    worst = np.max(np.abs(implied))
    print(f"largest implied |error| {worst:.2f} points over {len(implied)} batches")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("problem")
    ap.add_argument("--runs", default="10,30,50")
    ap.add_argument("--draws", type=int, default=20000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--batches", type=Path, default=None)
    args = ap.parse_args(argv)
    cfg = load_scenario(args.problem)
    rng = np.random.default_rng(args.seed)
    print(
        f"{args.problem}: m sd {cfg['vehicle']['mass_sd']:.3f} per run; largest |D error| "
        f"(points) from the batches' mean loads alone, {args.draws} draws"
    )
    print(f"{'runs':>5s} {'median':>7s} {'p90':>7s} {'P(< 2)':>7s}")
    for n in (int(x) for x in args.runs.split(",")):
        mx = monte_carlo(cfg, n, args.draws, rng)
        print(
            f"{n:5d} {np.median(mx):7.2f} {np.quantile(mx, 0.9):7.2f} "
            f"{np.mean(mx < TARGET_POINTS):7.3f}"
        )
    if args.batches:
        actual(args.batches)
    return 0


if __name__ == "__main__":
    sys.exit(main())
