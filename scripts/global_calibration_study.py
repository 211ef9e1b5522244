"""Study: batch-level calibration of the global properties and its effect on damage.

For each batch ``<root>/profile-P_state-S`` (S = 1..7, state 7 the reference): calibrate
the locals (lsq), then the globals jointly with the locals
(:func:`railopt.calibration.globals.calibrate_globals`); print the recovered globals
against truth.json ``global_actual`` and the damage errors of every route of
:func:`railopt.damage.damage` for four property sets:

* ``ref+true``  reference globals, true locals and speeds (the lead's baseline)
* ``cal+true``  calibrated globals, true locals and speeds
* ``ref+lsq``   reference globals, lsq locals (the current pipeline)
* ``cal+cal``   calibrated globals and their locals (the proposed pipeline)

truth.json is read only to score. Usage::

    python scripts/global_calibration_study.py ROOT [PROFILE ...]
    python scripts/global_calibration_study.py --pair HEALTHY LATER   # e.g. the samples
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import sys  # noqa: E402

import numpy as np  # noqa: E402

from railopt.batch import read_batch, read_truth  # noqa: E402
from railopt.calibration import calibrate  # noqa: E402
from railopt.calibration.globals import calibrate_globals  # noqa: E402
from railopt.damage import damage  # noqa: E402
from railopt.influence import mr_il  # noqa: E402
from railopt.profiles import profile_batch  # noqa: E402
from railopt.properties import Properties, RunProperties  # noqa: E402

SETS = ("ref+true", "cal+true", "ref+lsq", "cal+cal")


def true_locals(b, tr, glob):
    runs = tuple(
        RunProperties(r.file, {"m_v": t["m_v"], "I_v": t["I_v"]}, t["speed_mps"])
        for r, t in zip(b.runs, tr["runs"], strict=True)
    )
    return Properties(b.vehicle.model, dict(glob), runs)


def main(root, profiles):
    for prof in profiles:
        ils = {k: {} for k in SETS}
        truth = {}
        for s in range(1, 8):
            p = f"{root}/profile-{prof}_state-{s}"
            b, tr = read_batch(p), read_truth(p)
            truth[s] = tr
            lsq = calibrate(b, method="lsq").properties
            cal, info = calibrate_globals(b, lsq)
            ga, gr = tr["global_actual"], b.vehicle.global_
            keys = list(info["ratio"])
            print(
                f"P{prof} S{s} globals ref/true "
                + " ".join(f"{k}={gr[k] / ga[k]:.3f}" for k in keys)
                + " | cal/true "
                + " ".join(f"{k}={cal.global_[k] / ga[k]:.3f}" for k in keys)
                + f" | F {info['objective_start']:.0f}->{info['objective']:.0f}"
                f" {info['seconds']:.0f}s",
                flush=True,
            )
            sets = {
                "ref+true": true_locals(b, tr, gr),
                "cal+true": true_locals(b, tr, cal.global_),
                "ref+lsq": lsq,
                "cal+cal": cal,
            }
            for k, pr in sets.items():
                ils[k][s] = mr_il(profile_batch(b, pr), b.site.bridge_length_m, site_id=b.site.id)
        summary = {}
        for k in SETS:
            errs = []
            for s in range(1, 7):
                d = damage(ils[k][s], [ils[k][7]])
                t1, t2 = truth[s]["d1_true"], truth[s]["d2_true"]
                br = {r: (v[0] - t1, v[1] - t2) for r, v in d.by_route.items()}
                errs.append(br)
                print(
                    f"P{prof} S{s} {k:9s} true {t1:6.2f} {t2:6.2f} "
                    + " ".join(f"{r}:{e[0]:+6.2f},{e[1]:+6.2f}" for r, e in br.items()),
                    flush=True,
                )
            for r in errs[0]:
                e = np.array([x[r] for x in errs])
                summary[(k, r)] = np.sqrt(np.mean(e**2, axis=0))
        print(f"P{prof} RMS error over states 1-6 (D1, D2), points:")
        for (k, r), v in summary.items():
            print(f"  {k:9s} {r:12s} {v[0]:6.2f} {v[1]:6.2f}")


def pair(healthy, later):
    """Damage of ``later`` against ``healthy`` for the property sets (+ true globals)."""
    ils = {}
    for name in (healthy, later):
        b, tr = read_batch(name), read_truth(name)
        lsq = calibrate(b, method="lsq").properties
        cal, info = calibrate_globals(b, lsq)
        ga, gr = tr["global_actual"], b.vehicle.global_
        print(
            name,
            " ".join(
                f"{k} {gr[k] / ga[k]:.3f}->{cal.global_[k] / ga[k]:.3f}" for k in info["ratio"]
            ),
        )
        sets = {
            "ref+true": true_locals(b, tr, gr),
            "cal+true": true_locals(b, tr, cal.global_),
            "ref+lsq": lsq,
            "cal+cal": cal,
            "true+true": true_locals(b, tr, ga),
        }
        ils[name] = {
            k: mr_il(profile_batch(b, v), b.site.bridge_length_m, site_id=b.site.id)
            for k, v in sets.items()
        }
    tr = read_truth(later)
    print("truth D1, D2:", tr.get("d1_true"), tr.get("d2_true"))
    for k in ils[later]:
        d = damage(ils[later][k], [ils[healthy][k]])
        print(f"{k:9s}", " ".join(f"{r}:{v[0]:6.2f},{v[1]:6.2f}" for r, v in d.by_route.items()))


if __name__ == "__main__":
    if sys.argv[1] == "--pair":
        pair(sys.argv[2], sys.argv[3])
    else:
        main(sys.argv[1], [int(a) for a in sys.argv[2:]] or [1, 2])
