"""Figure 4 of the paper: true vs recovered apparent profile (Table 1 carriage, 33 m/s).

Forward Newmark-β of the carriage over a random profile, then the inverse Newmark-β of
railopt; prints the relative RMS error per axle in a wavelength band and the raw drift,
and saves the figure.

Usage: python scripts/ap_recovery.py [problems/ap-recovery.toml] [--out out/ap-recovery]
"""

from __future__ import annotations

import argparse
import sys
import tomllib
from pathlib import Path

import numpy as np

from railopt.apparent_profile import (
    apparent_profile,
    band_relative_error,
    position_grid,
    to_grid,
)
from railopt.newmark import forward_signals
from railopt.simulate.irregularity import synthesize
from railopt.vehicles import parameter_sets

ROOT = Path(__file__).resolve().parents[1]


def recover(problem: dict):
    """Forward then inverse; returns positions, true and recovered AP per axle (m)."""
    sc, pr = problem["scenario"], problem["profile"]
    veh = parameter_sets()[sc["vehicle"]]
    sysm = veh.system()
    v, fs, length = sc["speed_mps"], sc["sample_rate_hz"], sc["track_length_m"]
    rng = np.random.default_rng(sc["seed"])
    back = sysm.axle_offsets_m[-1]
    prof = synthesize(
        -back - 5,
        length + 5,
        rng,
        name=pr["spectrum"],
        rms=pr["rms_m"],
        wavelength_min=pr["wavelength_min_m"],
        wavelength_max=pr["wavelength_max_m"],
    )
    t = np.arange(int((length + back) / v * fs)) / fs
    x = v * t[None, :] - sysm.axle_offsets_m[:, None]  # axle 1 starts at x = 0
    r = prof(x) - prof(x[:, :1])
    rd = v * prof(x, 1)
    sig = forward_signals(sysm, r.T, rd.T, 1 / fs)
    ap = apparent_profile(sysm, {c: sig[c] for c in sysm.channels}, 1 / fs)
    return t, x, r, ap


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("problem", nargs="?", default=str(ROOT / "problems" / "ap-recovery.toml"))
    p.add_argument("--out", default="out/ap-recovery")
    a = p.parse_args(argv)
    with open(a.problem, "rb") as f:
        problem = tomllib.load(f)
    t, x, r, ap = recover(problem)
    lo, hi = problem["check"]["band_m"]
    dx = 0.05
    grid = position_grid(0.0, problem["scenario"]["track_length_m"] - dx, dx)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    worst = 0.0
    print(f"| axle | relative RMS error {lo:g}-{hi:g} m | raw drift max (m) | profile RMS (m) |")
    print("|---|---|---|---|")
    for h in range(r.shape[0]):
        tg, eg = to_grid(r[h], x[h], grid), to_grid(ap[h], x[h], grid)
        err = band_relative_error(tg, eg, dx, lo, hi)
        worst = max(worst, err)
        drift = np.max(np.abs(ap[h] - r[h]))
        print(f"| {h + 1} | {100 * err:.3f} % | {drift:.2e} | {np.nanstd(tg):.2e} |")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 3.5))
    ax.plot(grid, to_grid(r[0], x[0], grid) * 1e3, label="true AP (axle 1)")
    ax.plot(grid, to_grid(ap[0], x[0], grid) * 1e3, "--", label="calculated AP (axle 1)")
    ax.set_xlabel("position (m)")
    ax.set_ylabel("AP (mm, down +)")
    ax.invert_yaxis()
    ax.legend()
    ax.set_title("Inverse Newmark-β, Table 1 carriage at 33 m/s (paper Figure 4)")
    fig.tight_layout()
    fig.savefig(out / "figure4_ap_recovery.png", dpi=120)
    print(f"figure: {out / 'figure4_ap_recovery.png'}")
    ok = worst < problem["check"]["max_relative_error"]
    print(f"worst band error {100 * worst:.3f} % ({'pass' if ok else 'FAIL'})")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
