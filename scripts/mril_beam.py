"""Section 5 of the paper on problems/mril-beam.toml: Figures 7 and 8 and Table 3.

    python scripts/mril_beam.py --out DIR [--data DIR] [--runs N] [--seed S]

Simulates the scenario (the Table 2 half-car fleet on a 20 m simply supported beam at 2,
10 and 20 m/s, 0 / 5 / 10 % loss of EI) into ``--data`` unless batches are already
there, computes the MR-ILs with the known axle weights (Section 5 assumes them known:
the runs' true masses from truth.json), and writes:

- ``fig7_mril_speeds.png``: the runs' J⁰ at each speed against the static MR-IL
  ``x²(L − x)²/(3 EI L)`` (Unit Load Theorem);
- ``fig8_mean_mril_damage.png``: mean J⁰ per damage state at 10 and 20 m/s;
- ``table3.json`` and the printed Table 3: D1, D2 per speed and state, the paper's
  (raw J⁰, with and without the low-pass filter) and the best estimates; the FFT peak
  of the first vehicle's 20 m/s MR-IL; the 2 m/s MR-IL against the static one.

The low-pass filter removes wavelengths shorter than L/2 (a static deflection line of a
span has no shorter content; the bridge's oscillation in the MR-IL has wavelength v/f₁).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tomllib
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from railopt.batch import LOCAL_KEYS, read_batch, read_truth  # noqa: E402
from railopt.damage import damage  # noqa: E402
from railopt.influence import lowpass, mr_il  # noqa: E402
from railopt.profiles import profile_batch  # noqa: E402
from railopt.properties import Properties, RunProperties  # noqa: E402

PROBLEM = ROOT / "problems" / "mril-beam.toml"


def true_properties(batch, truth) -> Properties:
    keys = LOCAL_KEYS[batch.vehicle.model]
    runs = tuple(
        RunProperties(r.file, {k: t[k] for k in keys}, t["speed_mps"])
        for r, t in zip(batch.runs, truth["runs"], strict=True)
    )
    glob = dict(batch.vehicle.global_) | dict(truth.get("global_actual") or {})
    return Properties(batch.vehicle.model, glob, runs)


def batches(data: Path, runs, seed) -> list[Path]:
    found = sorted(p.parent for p in data.glob("*/batch.json"))
    if found:
        return found
    from railopt.simulate.scenarios import simulate_scenario

    data.mkdir(parents=True, exist_ok=True)
    return list(simulate_scenario(PROBLEM, data, runs=runs, seed=seed))


def fft_peak_hz(j0, dx, speed, span):
    """Frequency (Hz) of the largest peak above 1.5 Hz of an MR-IL's dynamic part.

    The dynamic part is the line less its low-pass (wavelengths ≥ L/2); x becomes time
    t = x / v; zero-padded FFT with a Hann window.
    """
    dyn = j0 - lowpass(j0, dx, span / 2)
    n = 1 << 16
    spec = np.abs(np.fft.rfft(dyn * np.hanning(len(dyn)), n))
    f = np.fft.rfftfreq(n, dx / speed)
    band = f > 1.5
    return float(f[band][np.argmax(spec[band])])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--data", default="/tmp/railopt-mril-beam")
    ap.add_argument("--runs", type=int)
    ap.add_argument("--seed", type=int)
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = tomllib.loads(PROBLEM.read_text())
    L = float(cfg["bridge"]["span_m"])
    EI0 = float(cfg["bridge"]["EI"])

    res = {}  # (speed, damage) → (il, il_filtered, truth)
    for path in batches(Path(args.data), args.runs, args.seed):
        b, t = read_batch(path), read_truth(path)
        speed = round(float(np.mean([r["speed_mps"] for r in t["runs"]])), 1)
        dmg = float(t["damage_percent"])
        prof = profile_batch(b, true_properties(b, t), "halfcar")
        il = mr_il(prof, L, site_id=b.site.id)
        ilf = mr_il(prof, L, site_id=b.site.id, lowpass_wavelength_m=L / 2)
        res[speed, dmg] = (il, ilf, t)
        print(f"{path.name}: v={speed} m/s, damage {dmg} %, {len(b.runs)} runs", flush=True)
    speeds = sorted({k[0] for k in res})
    dmgs = sorted({k[1] for k in res})

    def static(x, dmg):
        EI = EI0 * (1 - dmg / 100)
        return x**2 * (L - x) ** 2 / (3 * EI * L)

    # Figure 7.
    fig, ax = plt.subplots(1, len(speeds), figsize=(5 * len(speeds), 4), squeeze=False)
    for a, v in zip(ax[0], speeds, strict=True):
        il = res[v, dmgs[0]][0]
        for j in il.j0_runs:
            a.plot(il.x, j * 1e9, color="0.6", lw=0.6)
        a.plot(il.x, static(il.x, dmgs[0]) * 1e9, "b--", lw=2, label="true (static)")
        a.plot(il.x, il.j0_mean * 1e9, "r", lw=1.2, label="mean calculated")
        a.set_title(f"{v:g} m/s")
        a.set_xlabel("x, m")
        a.set_ylabel("J⁰, nm/N")
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "fig7_mril_speeds.png", dpi=90)
    plt.close(fig)

    # Figure 8.
    dyn_speeds = [v for v in speeds if v > 2.5]
    fig, ax = plt.subplots(1, len(dyn_speeds), figsize=(6 * len(dyn_speeds), 4), squeeze=False)
    for a, v in zip(ax[0], dyn_speeds, strict=True):
        for dmg in dmgs:
            il = res[v, dmg][0]
            a.plot(il.x, il.j0_mean * 1e9, label=f"{dmg:g} % (calculated)")
            a.plot(il.x, static(il.x, dmg) * 1e9, "--", lw=0.8, label=f"{dmg:g} % (static)")
        a.set_title(f"mean MR-IL, {v:g} m/s")
        a.set_xlabel("x, m")
        a.set_ylabel("J⁰, nm/N")
        a.grid(alpha=0.3)
        a.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "fig8_mean_mril_damage.png", dpi=90)
    plt.close(fig)

    # Table 3.
    table = []
    print(
        f"\n{'speed':>6} {'true':>5} | {'D1':>6} {'D2':>6} | {'D1pap':>6} {'D1pap_f':>7} "
        f"{'D2pap':>6} | {'D1_f':>6}"
    )
    for v in speeds:
        base, basef = res[v, dmgs[0]][0], res[v, dmgs[0]][1]
        for dmg in dmgs:
            il, ilf, t = res[v, dmg]
            d, df = damage(il, [base]), damage(ilf, [basef])
            row = {
                "speed_mps": v,
                "damage_percent": dmg,
                "d1_true": t.get("d1_true"),
                "d2_true": t.get("d2_true"),
                "route": d.route,
                "D1": d.D1_percent,
                "D2": d.D2_percent,
                "D1_filtered": df.D1_percent,
                "D1_paper": d.D1_paper_percent,
                "D2_paper": d.D2_paper_percent,
                "D1_paper_filtered": df.D1_paper_percent,
                "D1_ci95": d.D1_ci95,
                "D2_ci95": d.D2_ci95,
            }
            table.append(row)
            print(
                f"{v:6g} {dmg:5g} | {d.D1_percent:6.2f} {d.D2_percent:6.2f} | "
                f"{d.D1_paper_percent:6.2f} {df.D1_paper_percent:7.2f} "
                f"{d.D2_paper_percent:6.2f} | {df.D1_percent:6.2f}"
            )

    summary = {"table3": table}
    v_hi = max(speeds)
    il = res[v_hi, dmgs[0]][0]
    summary["fft_peak_hz_first_vehicle"] = fft_peak_hz(il.j0_runs[0], il.x[1] - il.x[0], v_hi, L)
    print(
        f"\nFFT peak of the first vehicle's {v_hi:g} m/s MR-IL: "
        f"{summary['fft_peak_hz_first_vehicle']:.2f} Hz (beam: 4.31 Hz)"
    )
    v_lo = min(speeds)
    il, _, t = res[v_lo, dmgs[0]]
    st = static(il.x, dmgs[0])
    cmp = {
        "speed_mps": v_lo,
        "mid_rel_error": il.lines["paper"].mid / (L**3 / (48 * EI0 * (1 - dmgs[0] / 100))) - 1,
        "area_rel_error": il.lines["paper"].area / np.trapezoid(st, il.x) - 1,
        "max_abs_error_rel_to_mid": float(np.max(abs(il.j0_mean - st)) / st.max()),
        "truth_j0_mid": t.get("j0_mid"),
    }
    summary["slow_vs_static"] = cmp
    print(
        f"{v_lo:g} m/s mean MR-IL vs static: mid {100 * cmp['mid_rel_error']:+.2f} %, area "
        f"{100 * cmp['area_rel_error']:+.2f} %, max |error| "
        f"{100 * cmp['max_abs_error_rel_to_mid']:.2f} % of the mid-span value"
    )
    (out / "table3.json").write_text(json.dumps(summary, indent=1, default=float))
    print(f"wrote {out}/fig7_mril_speeds.png, fig8_mean_mril_damage.png, table3.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
