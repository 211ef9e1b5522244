"""Dynamic wheel loads from the bogie signals, and the within-bogie refinement.

The loads are checked against the forward model (the vehicle driven over a known profile,
its contact forces from its own states) and against the balance of vertical momentum of
the whole vehicle.
"""

from __future__ import annotations

import numpy as np
from conftest import SAMPLES, random_profile, wheel_inputs
from hypothesis import given, settings
from hypothesis import strategies as st

from railopt import refine as refine_mod
from railopt.apparent_profile import dynamic_wheel_loads
from railopt.batch import read_batch
from railopt.newmark import forward_signals
from railopt.properties import default_properties
from railopt.refine import refine_bogie
from railopt.vehicles import halfcar_for_bogie, parameter_sets


def _forward(system, speed, seed, fs=1000.0, seconds=6.0):
    t = np.arange(int(seconds * fs)) / fs
    r, rd = wheel_inputs(system, lambda x: random_profile(x, rms=2e-3, seed=seed), t, speed, 0.0)
    sig = forward_signals(system, r, rd, 1 / fs)
    u, v, a = sig["states"]
    rdd = np.gradient(rd, 1 / fs, axis=0)
    spring = system.k_p * (r - u @ system.S) + system.c_p * (rd - v @ system.S)
    true_dq = (-spring - system.m_w * rdd).T
    return t, r.T, sig, a, true_dq


@settings(max_examples=4, deadline=None)
@given(st.sampled_from(["carriage", "halfcar"]), st.floats(10.0, 40.0), st.integers(0, 99))
def test_loads_match_the_forward_model(model, speed, seed):
    """The inverse's loads equal those of the forward model's own states (1 % RMS)."""
    car = parameter_sets()["table4"]
    system = (car if model == "carriage" else halfcar_for_bogie(car)).system()
    t, r, sig, _, true_dq = _forward(system, speed, seed)
    dq = dynamic_wheel_loads(system, sig, t[1] - t[0], r)
    inner = slice(100, -100)  # the ends of the numerical derivatives
    err = dq[:, inner] - true_dq[:, inner]
    assert np.sqrt(np.mean(err**2)) < 0.01 * np.sqrt(np.mean(true_dq[:, inner] ** 2))


def test_loads_balance_the_vehicles_momentum():
    """Σ ΔQ = −(m_v ü_v + m_b (ü_b1 + ü_b2) + m_w Σ r̈): the suspensions' forces are
    internal to the vehicle."""
    car = parameter_sets()["table4"]
    system = car.system()
    t, r, sig, a, _ = _forward(system, 25.0, 3)
    dt = t[1] - t[0]
    dq = dynamic_wheel_loads(system, sig, dt, r)
    rdd = np.gradient(np.gradient(r, dt, axis=1), dt, axis=1)
    momentum = car.m_v * a[:, 0] + car.m_b * (a[:, 1] + a[:, 2]) + car.m_w * rdd.sum(0)
    inner = slice(100, -100)
    assert np.max(abs(dq.sum(0) + momentum)[inner]) < 0.01 * np.max(abs(momentum[inner]))


def test_no_profile_no_load():
    system = parameter_sets()["table4"].system()
    n = 500
    sig = {c: np.zeros(n) for c in system.channels}
    assert np.all(dynamic_wheel_loads(system, sig, 1e-3, np.zeros((4, n))) == 0)


def test_refinement_raises_the_within_bogie_agreement():
    """On the independent sample (reference globals 5 % off), calibrated as ``assess``
    does (the batch's own globals, then the runs), the refinement makes the track
    compliance explain most of the off-bridge difference of each bogie's two axles, within
    its bounds. (From the reference globals it reaches only 0.16: it refines a
    calibration, it does not replace the unit's.)"""
    from railopt.calibration import calibrate
    from railopt.calibration.globals import calibrate_globals

    batch = read_batch(SAMPLES / "healthy")
    props = calibrate_globals(batch, calibrate(batch, method="lsq").properties)[0]
    res = refine_bogie(batch, props)
    assert res.applied and res.r2_after > max(res.r2_before + 0.2, refine_mod.MIN_COMPLIANCE_R2)
    assert all(abs(np.log(f)) <= refine_mod.MAX_LOG_SCALE + 1e-9 for f in res.scales.values())
    assert res.properties.global_["m_b"] == props.global_["m_b"]  # the gauge


def test_refinement_needs_off_bridge_track(monkeypatch):
    batch = read_batch(SAMPLES / "healthy")
    monkeypatch.setattr(refine_mod, "MIN_OFFBRIDGE_M", 1e6)
    res = refine_bogie(batch, default_properties(batch))
    assert not res.applied and "off-bridge" in res.message
    assert res.properties == default_properties(batch)


def _noisy_sample():
    """The sample's healthy batch with white noise of 20 % of each channel's sd."""
    from dataclasses import replace

    batch = read_batch(SAMPLES / "healthy")
    rng = np.random.default_rng(0)
    runs = []
    for r in batch.runs:
        sig = {k: v + 0.2 * np.std(v) * rng.standard_normal(len(v)) for k, v in r.signals.items()}
        runs.append(replace(r, signals=sig))
    noisy = replace(batch, runs=tuple(runs))
    return noisy


def test_refinement_kept_off_where_noise_swamps_the_physics():
    """With sensor noise far above the within-bogie signal the compliance cannot explain
    the axles' difference, so the calibrated properties are kept as they are."""
    noisy = _noisy_sample()
    props = default_properties(noisy)
    res = refine_bogie(noisy, props)
    assert not res.applied and res.properties == props and not res.shown
    assert res.r2_after < 0.5 and res.cov is None


def test_refinement_with_a_prior_is_its_update_where_noise_swamps_the_physics():
    """The same noisy batch with the calibration's covariance as the prior: the refinement
    is applied as the prior's update (``shown`` False), within its bounds, m_b held, and
    its posterior is no wider than the prior on any axis and narrower on some."""
    from railopt.calibration.globals import PHI_KEYS, UNIT_SD

    noisy = _noisy_sample()
    props = default_properties(noisy)
    prior = np.diag(np.full(len(PHI_KEYS), UNIT_SD**2))
    res = refine_bogie(noisy, props, prior_cov=prior)
    assert res.applied and not res.shown and res.cov is not None
    assert res.properties.global_["m_b"] == props.global_["m_b"]
    assert all(abs(np.log(f)) <= refine_mod.MAX_LOG_SCALE + 1e-9 for f in res.scales.values())
    var = np.diag(res.cov)
    assert np.all(var <= np.diag(prior) * (1 + 1e-9)) and np.min(var) < 0.5 * UNIT_SD**2
    assert 0 < res.effective_rows < len(refine_mod._differences(noisy, props, "carriage")[0])
    assert res.to_json()["with_prior"] and not res.to_json()["shown"]


@settings(max_examples=3, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_refinement_differences_at_trial_properties_equal_the_batch_path(seed):
    """What the refinement evaluates at each trial (positions, rows and drift fits held)
    against the whole path (profiles, moving references, off-bridge differences)."""
    batch = read_batch(SAMPLES / "healthy")
    props = default_properties(batch)
    keys, local = refine_mod.REFINE_GLOBALS, tuple(props.runs[0].local)
    profiles = refine_mod._differences(batch, props, "carriage")[3]
    at = refine_mod._OffbridgeMap(batch, profiles, "carriage")
    z = np.random.default_rng(seed).uniform(-0.1, 0.1, len(keys) + len(local))
    trial = refine_mod._scaled(props, z, keys, local)
    y0, q0 = refine_mod._differences(batch, trial, "carriage")[:2]
    y1, q1 = at(trial)
    np.testing.assert_allclose(y1, y0, rtol=0, atol=1e-12 * np.abs(y0).max())
    np.testing.assert_allclose(q1, q0, rtol=0, atol=1e-12 * np.abs(q0).max())


def test_drift_fit_is_the_least_squares_polynomial_off_the_bridge():
    """:class:`~railopt.apparent_profile.DriftFit` against ``lstsq`` axle by axle."""
    from railopt.apparent_profile import off_bridge_detrend

    rng = np.random.default_rng(2)
    t = np.linspace(0.0, 5.0, 800)
    x = 20.0 * t[None, :] - np.array([[40.0], [42.5], [70.0]])
    ap = rng.normal(size=(3, len(t))) + (t**2)[None, :]
    detrended, drift = off_bridge_detrend(ap, t, x)
    ts = t / t[-1]
    V = np.vander(ts, 3)
    for h in range(3):
        ok = x[h] < 0
        coef = np.linalg.lstsq(V[ok], ap[h, ok], rcond=None)[0]
        np.testing.assert_allclose(drift[h], V @ coef, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(detrended + drift, ap, rtol=1e-14, atol=1e-14)
