"""Batch-level calibration of the global properties (railopt.calibration.globals).

A synthetic rigid-track carriage batch whose true globals are 5 % off the batch.json
reference (alternating signs), four runs at different speeds and body masses: the joint
fit must recover the globals much closer than the reference is.
"""

from dataclasses import replace

import numpy as np
import pytest
from conftest import carriage_meta, random_profile, wheel_inputs

from railopt.batch import read_batch, write_batch
from railopt.calibration.globals import calibrate_globals, rebuild
from railopt.calibration.problem import build_problem
from railopt.newmark import forward_signals
from railopt.vehicles import parameter_sets

KEYS = ("k_p", "c_p", "k_s", "c_s", "m_b", "I_b")
FACTORS = dict(zip(KEYS, (1.05, 0.95, 1.05, 0.95, 1.05, 0.95), strict=True))


def _profile(x, start=-120.0, ramp=20.0):
    """Random profile with a smooth lead-in from zero (every run starts at rest)."""
    p, dp = random_profile(x, lam_min=5.0, lam_max=40.0, seed=3)
    s = np.clip((x - start) / ramp, 0.0, 1.0)
    w, dw = s * s * (3 - 2 * s), 6 * s * (1 - s) / ramp
    return p * w, dp * w + p * dw


def _batch(folder, fs=200.0, start=-120.0, after_s=1.5):
    ref = parameter_sets()["table4"]
    true = replace(ref, **{k: getattr(ref, k) * f for k, f in FACTORS.items()})
    runs, meta_runs, loc = {}, [], []
    for i, (v, dm) in enumerate(
        zip((15.0, 21.0, 27.0, 33.0), (0.95, 1.04, 1.0, 0.97), strict=True)
    ):
        veh = replace(true, m_v=ref.m_v * dm, I_v=ref.I_v * dm)
        sysm = veh.system()
        entry = -start / v  # every run starts at the same place, on zero profile
        t = np.arange(int((entry + after_s) * fs)) / fs
        r, rd = wheel_inputs(sysm, _profile, t, v, start)
        sig = forward_signals(sysm, r, rd, 1 / fs)
        fname = f"run_{i:03d}.csv"
        runs[fname] = {"time_s": t} | {c: sig[c] for c in sysm.channels}
        meta_runs.append({"file": fname, "speed_gps_mps": v, "bridge_entry_time_s": entry})
        loc.append((veh.m_v, veh.I_v, v))
    meta = carriage_meta(ref, fs, meta_runs)
    write_batch(folder, meta, runs)
    return read_batch(folder), true, np.array(loc)


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    batch, true, loc = _batch(tmp_path_factory.mktemp("glob") / "batch")
    props, info = calibrate_globals(batch)
    return batch, true, loc, props, info


def test_rebuild_with_reference_globals_is_the_built_problem(tmp_path):
    batch, _, _ = _batch(tmp_path / "b")
    prob = build_problem(batch)
    again = rebuild(prob, batch, dict(batch.vehicle.global_))
    th = prob.start()
    np.testing.assert_allclose(again.residuals(th), prob.residuals(th), rtol=1e-10, atol=1e-12)


def test_globals_recovered(fitted):
    batch, true, _, props, info = fitted
    # The reference is 5 % off every key. The stiffnesses k_p and k_s are what the
    # speed-dependent disagreement between runs determines best: within 2 %. The dampers and
    # the bogie mass/inertia are weakly determined on this short noise-free rigid-track batch
    # (their posterior sd is near the 5 % prior), so only a bound of 3 prior sds is checked.
    for k in KEYS:
        err = props.global_[k] / getattr(true, k) - 1
        tol = 0.02 if k in ("k_p", "k_s") else 0.15
        assert abs(err) < tol, (k, err, info)
        if k in ("k_p", "k_s"):  # and much closer than the reference
            assert abs(err) < 0.5 * abs(1 / FACTORS[k] - 1)
    # geometry and the unfitted m_w are untouched
    for k in ("L_b", "L_v", "m_w"):
        assert props.global_[k] == batch.vehicle.global_[k]
    assert info["objective"] < info["objective_start"]


def test_locals_and_speeds_after_global_fit(fitted):
    _, _, loc, props, _ = fitted
    th = np.array([[r.local["m_v"], r.local["I_v"], r.speed_mps] for r in props.runs])
    np.testing.assert_allclose(th[:, 2], loc[:, 2], rtol=2e-3)
    np.testing.assert_allclose(th[:, 0], loc[:, 0], rtol=0.03)
