"""Drift of the inverse Newmark-β and how each way of removing it does (issue 2, item 5).

A Table 4 carriage runs on rigid track with a 1 mm RMS random profile at 30 m/s; its
bogie signals get sensor noise (a fraction of each channel's RMS) and an accelerometer
bias. The AP is recovered with the true properties and compared with the truth:
- in the 1-25 m band over the off-bridge stretch (what calibration uses), and
- as the mean level over a 10 m window 'on the bridge', just after the fitted stretch
  (what the influence line uses: a drift left there reads as bridge deflection).

Usage: python scripts/drift_study.py [--seeds 5]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from conftest import random_profile, wheel_inputs  # noqa: E402

from railopt.apparent_profile import (  # noqa: E402
    apparent_profile,
    axle_positions,
    band_relative_error,
    bandpass,
    off_bridge_detrend,
    position_grid,
    to_grid,
)
from railopt.newmark import forward_signals  # noqa: E402
from railopt.vehicles import parameter_sets  # noqa: E402


def one(seed, noise, bias, speed=30.0, fs=1000.0, off=120.0):
    sysm = parameter_sets()["table4"].system()
    L = off + 10.0 + sysm.axle_offsets_m[-1] + 5
    t = np.arange(int(L / speed * fs)) / fs
    t_e = off / speed
    r, rd = wheel_inputs(sysm, lambda x: random_profile(x, seed=seed), t, speed, -off)
    sig = forward_signals(sysm, r, rd, 1 / fs)
    rng = np.random.default_rng(seed + 100)
    meas = {}
    for c in sysm.channels:
        s = sig[c] + noise * np.std(sig[c]) * rng.normal(size=len(t))
        meas[c] = s + (bias if c.endswith("_acc") else 0.0)
    ap = apparent_profile(sysm, meas, 1 / fs)
    x = axle_positions(t, speed, t_e, sysm.axle_offsets_m)
    grid = position_grid(-off, 10.0, 0.05)
    out = {}
    det, _ = off_bridge_detrend(ap, t, x)
    raw = ap - ap[:, :1]
    hp = bandpass(raw, 1 / fs * speed, 0.5, 60.0)  # high-pass in space (λ < 60 m kept)
    # What is compared on the bridge: the error's shape over the 10 m window (its mean
    # is a constant offset that any influence-line fit absorbs), and the difference of
    # the errors of a bogie's two axles at the same position (the profile-free route).
    true_det, _ = off_bridge_detrend(r.T, t, x)
    true_hp = bandpass(r.T, 1 / fs * speed, 0.5, 60.0)
    on = (grid >= 0) & (grid <= 10)
    for name, est, ref in (
        ("none", raw, r.T),
        ("quadratic off-bridge fit", det, true_det),
        ("high-pass 60 m", hp, true_hp),
    ):
        band, shape = [], []
        errs = []
        for h in range(4):
            tg, eg = to_grid(r[:, h], x[h], grid), to_grid(est[h], x[h], grid)
            offb = (grid < 0) & np.isfinite(eg)
            band.append(band_relative_error(tg[offb], eg[offb], 0.05))
            e = eg - to_grid(ref[h], x[h], grid)
            errs.append(e)
            shape.append(np.sqrt(np.mean((e[on] - np.mean(e[on])) ** 2)))
        diff = errs[0][on] - errs[1][on]
        out[name] = (np.mean(band), np.mean(shape), np.sqrt(np.mean((diff - diff.mean()) ** 2)))
    out["raw drift at bridge (m)"] = float(np.max(np.abs(raw - r.T)[:, x[0] >= 0][:, 0]))
    return out


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--seeds", type=int, default=5)
    a = p.parse_args(argv)
    cases = [
        ("clean", 0.0, 0.0),
        ("3 % noise", 0.03, 0.0),
        ("3 % noise + 0.01 m/s² bias", 0.03, 0.01),
    ]
    print(
        "| signals | drift removal | band error 1-25 m | error shape on bridge (µm) "
        "| axle 1 − axle 2 error on bridge (µm) |"
    )
    print("|---|---|---|---|---|")
    for label, noise, bias in cases:
        res = [one(s, noise, bias) for s in range(a.seeds)]
        for name in ("none", "quadratic off-bridge fit", "high-pass 60 m"):
            band = np.median([r[name][0] for r in res])
            lev = np.median([r[name][1] for r in res]) * 1e6
            dif = np.median([r[name][2] for r in res]) * 1e6
            print(f"| {label} | {name} | {100 * band:.2f} % | {lev:.2f} | {dif:.3f} |")
        dr = np.median([r["raw drift at bridge (m)"] for r in res])
        print(f"| {label} | (raw drift at the bridge entry) | | {dr * 1e6:.1f} | |")


if __name__ == "__main__":
    main()
