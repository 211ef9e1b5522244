"""`make bench`: speed figures of every stage, written to bench/results.json.

Each stage's benchmark lives in scripts/bench_<stage>.py and exposes ``run() -> dict``.
The inverse Newmark benchmark is here. All figures are measured on one core. The figure of
issue 19, ``assess.assess_seconds_per_batch_10_runs``, is the CPU time of assessing one
10-run batch against its baseline as ``railopt ingest`` does (``scripts/bench_assess.py``
says what it counts). ``--stages a,b`` measures those stages again and keeps the others'
earlier figures; each stage records the date and the load average it was measured at.
"""

from __future__ import annotations

import argparse
import ctypes
import importlib.util
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))

C_LOOP = r"""
/* The carriage inverse of railopt.apparent_profile as one compiled loop per sample:
   bogie integration, two body single-DOF Newmark filters, wheel forces, first-order step. */
void inverse(int N, double dt, const double *acc1, const double *rate1, const double *acc2,
             const double *rate2, const double *c, double *r) {
    double v1 = 0, u1 = 0, v2 = 0, u2 = 0, th1 = 0, th2 = 0, al1 = 0, al2 = 0;
    double yv[3] = {0}, qv[3] = {0}, yt[3] = {0}, qt[3] = {0}, g[4] = {0}, rr[4] = {0};
    for (int n = 0; n < N; n++) {
        if (n) {
            v1 += dt / 2 * (acc1[n] + acc1[n - 1]); v2 += dt / 2 * (acc2[n] + acc2[n - 1]);
            u1 += dt / 2 * (v1 + v1 - dt / 2 * (acc1[n] + acc1[n - 1]));
            u2 += dt / 2 * (v2 + v2 - dt / 2 * (acc2[n] + acc2[n - 1]));
            th1 += dt / 2 * (rate1[n] + rate1[n - 1]); th2 += dt / 2 * (rate2[n] + rate2[n - 1]);
            al1 = 2 / dt * (rate1[n] - rate1[n - 1]) - al1;
            al2 = 2 / dt * (rate2[n] - rate2[n - 1]) - al2;
        }
        qv[2] = qv[1]; qv[1] = qv[0]; qv[0] = c[0] * (u1 + u2) + c[1] * (v1 + v2);
        qt[2] = qt[1]; qt[1] = qt[0]; qt[0] = c[2] * (u1 - u2) + c[3] * (v1 - v2);
        double y = (c[4] * (qv[0] + 2 * qv[1] + qv[2]) - c[5] * yv[0] - c[6] * yv[1]);
        yv[1] = yv[0]; yv[0] = y;
        double z = (c[7] * (qt[0] + 2 * qt[1] + qt[2]) - c[8] * yt[0] - c[9] * yt[1]);
        yt[1] = yt[0]; yt[0] = z;
        double f1 = c[10] * acc1[n] + c[11] * v1 + c[12] * u1 - c[13] * y;
        double f2 = c[10] * acc2[n] + c[11] * v2 + c[12] * u2 - c[13] * y;
        double m1 = c[14] * al1 + c[15] * rate1[n] + c[16] * th1 - c[17] * z;
        double m2 = c[14] * al2 + c[15] * rate2[n] + c[16] * th2 + c[17] * z;
        double G[4] = {0.5 * (f1 + m1), 0.5 * (f1 - m1), 0.5 * (f2 + m2), 0.5 * (f2 - m2)};
        for (int h = 0; h < 4; h++) {
            rr[h] = c[18] * (G[h] + g[h]) + c[19] * rr[h];
            g[h] = G[h];
            r[4 * n + h] = rr[h];
        }
    }
}
"""


def _best(fn, repeat=5):
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def bench_inverse() -> dict:
    """Throughput of the carriage inverse in run-samples per second (all four axles)."""
    from conftest import random_profile, wheel_inputs

    from railopt.apparent_profile import ProfileOperator, apparent_profile
    from railopt.newmark import forward_signals
    from railopt.vehicles import parameter_sets

    sysm = parameter_sets()["table4"].system()
    fs, speed = 1000.0, 30.0
    N = 6000
    t = np.arange(N) / fs
    r, rd = wheel_inputs(sysm, lambda x: random_profile(x, seed=1), t, speed, 25.0)
    sig = forward_signals(sysm, r, rd, 1 / fs)
    sig = {c: sig[c] for c in sysm.channels}
    full = _best(lambda: apparent_profile(sysm, sig, 1 / fs))
    op = ProfileOperator.build(sysm, sig, 1 / fs)
    P = 200
    trials = np.column_stack([np.linspace(2.8e4, 3.6e4, P), np.linspace(1.7e6, 2.3e6, P)])
    many = _best(lambda: op(trials), repeat=3)
    out = {
        "inverse_samples": N,
        "inverse_single_run_samples_per_s": N / full,
        "inverse_trial_sets_run_samples_per_s": P * N / many,
        "inverse_trial_sets": P,
    }
    out.update(_bench_c_loop(sig, N, fs))
    return out


def _bench_c_loop(sig, N, fs) -> dict:
    """What a compiled per-sample loop reaches (gcc -O2, same arithmetic per sample)."""
    with tempfile.TemporaryDirectory() as d:
        src, lib = Path(d) / "inv.c", Path(d) / "inv.so"
        src.write_text(C_LOOP)
        try:
            subprocess.run(
                ["gcc", "-O2", "-shared", "-fPIC", str(src), "-o", str(lib)],
                check=True,
                capture_output=True,
            )
        except (OSError, subprocess.CalledProcessError):
            return {"compiled_loop_run_samples_per_s": None}
        so = ctypes.CDLL(str(lib))
        dbl = ctypes.POINTER(ctypes.c_double)
        arrs = [
            np.ascontiguousarray(sig[c], dtype=float)
            for c in ("bogie1_acc", "bogie1_pitch_rate", "bogie2_acc", "bogie2_pitch_rate")
        ]
        coef = np.linspace(0.1, 0.9, 20)
        out = np.zeros(4 * N)
        args = [ctypes.c_int(N), ctypes.c_double(1 / fs)] + [a.ctypes.data_as(dbl) for a in arrs]
        args += [coef.ctypes.data_as(dbl), out.ctypes.data_as(dbl)]
        reps = 200
        secs = _best(lambda: [so.inverse(*args) for _ in range(reps)], repeat=3) / reps
        return {"compiled_loop_run_samples_per_s": N / secs}


def _stage(name: str) -> dict:
    path = HERE / f"bench_{name}.py"
    if not path.exists():
        return {"missing": str(path.name)}
    spec = importlib.util.spec_from_file_location(f"bench_{name}", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    try:
        return mod.run()
    except Exception as exc:  # a failing stage must not hide the others' figures
        return {"error": f"{type(exc).__name__}: {exc}"}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="bench/results.json")
    p.add_argument("--stages", default="inverse,simulate,calibration,influence,refine,assess")
    args = p.parse_args(argv)
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    out = Path(args.out)
    # Stages not run keep their earlier figures; each stage says when and under what load
    # it was measured (other jobs on the cores slow every figure).
    try:
        results = json.loads(out.read_text()) if out.is_file() else {}
    except json.JSONDecodeError as exc:
        print(f"{out}: not a results file ({exc.msg}, line {exc.lineno}); move it away",
              file=sys.stderr)  # fmt: skip
        return 2
    results["machine"] = {"cpus_used": 1, "python": sys.version.split()[0]}
    for stage in args.stages.split(","):
        print(f"bench: {stage} ...", file=sys.stderr)
        load = os.getloadavg()[0]
        results[stage] = bench_inverse() if stage == "inverse" else _stage(stage)
        results[stage]["measured"] = {"date": time.strftime("%Y-%m-%d"), "load_average_1min": load}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=1) + "\n")
    print(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
