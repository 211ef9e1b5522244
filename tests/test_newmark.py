"""Forward and inverse Newmark-β against closed forms, symmetry and round trips."""

from __future__ import annotations

import numpy as np
from conftest import random_profile, wheel_inputs
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.signal import lfilter

from railopt.apparent_profile import (
    ProfileOperator,
    apparent_profile,
    band_relative_error,
    body_masses,
    position_grid,
    to_grid,
)
from railopt.newmark import forward_signals, integrate, lfilter_rows, sdof_filters
from railopt.vehicles import Carriage, G, HalfCar, parameter_sets


def test_sdof_step_response_matches_closed_form():
    m, k, zeta = 10.0, 4.0e4, 0.05
    wn = np.sqrt(k / m)
    c = 2 * zeta * m * wn
    T = 2 * np.pi / wn
    dt = T / 200
    t = np.arange(int(3 * T / dt)) * dt
    F0 = 100.0
    u, v, a = integrate(
        np.array([[m]]), np.array([[c]]), np.array([[k]]), np.full((len(t), 1), F0), dt
    )
    wd = wn * np.sqrt(1 - zeta**2)
    exact = (
        F0
        / k
        * (
            1
            - np.exp(-zeta * wn * t)
            * (np.cos(wd * t) + zeta / np.sqrt(1 - zeta**2) * np.sin(wd * t))
        )
    )
    assert np.max(np.abs(u[:, 0] - exact)) < 5e-3 * F0 / k
    # Equation of motion holds at every step (Newmark enforces it exactly).
    np.testing.assert_allclose(m * a[:, 0] + c * v[:, 0] + k * u[:, 0], F0, rtol=1e-9)


def test_sdof_filter_form_equals_integration():
    rng = np.random.default_rng(1)
    m, c, k, dt = 3.0, 20.0, 5e3, 1e-3
    f = rng.normal(size=400)
    f[0] = 0.0
    u, v, a = integrate(np.array([[m]]), np.array([[c]]), np.array([[k]]), f[:, None], dt)
    den, nu, nv, na = sdof_filters(m, c, k, dt)
    np.testing.assert_allclose(lfilter(nu, den, f), u[:, 0], atol=1e-12)
    np.testing.assert_allclose(lfilter(nv, den, f), v[:, 0], atol=1e-10)
    np.testing.assert_allclose(lfilter(na, den, f), a[:, 0], atol=1e-8)


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 4), st.integers(1, 3), st.integers(3, 60))
def test_lfilter_rows_equals_lfilter_per_series(seed, n_den, n_x, N):
    """One denominator per series (broadcast against the inputs), one or two numerators:
    the banded solve against scipy's lfilter, series by series."""
    rng = np.random.default_rng(seed)
    den = sdof_filters(rng.uniform(1, 10, (n_den, 1)), 20.0, 5e3, 1e-3)[0]
    x = rng.normal(size=(n_x, N))
    nums = rng.normal(size=(2, 3))
    y = lfilter_rows(nums, den, x)
    assert y.shape == (2, n_den, n_x, N)
    for o, i, j in np.ndindex(y.shape[:3]):
        want = lfilter(nums[o], den[i, 0], x[j])
        # Round-off is relative to the series' scale, not to an element crossing zero.
        np.testing.assert_allclose(y[o, i, j], want, rtol=1e-10, atol=1e-12 * np.abs(want).max())
    np.testing.assert_array_equal(lfilter_rows(nums[0], den, x), y[0])


def test_static_solution_is_rigid_translation():
    """A constant wheel displacement moves every body down by it, without pitch."""
    sysm = parameter_sets()["table1"].system()
    dt, N = 2e-3, 20000
    r = np.full((N, 4), 1e-3)
    r[0] = 0.0
    rd = np.zeros((N, 4))
    rd[1] = 1e-3 / dt  # a step: first-order rate of the jump
    sig = forward_signals(sysm, r, rd, dt)
    u = sig["states"][0]
    np.testing.assert_allclose(u[-1], [1e-3, 1e-3, 1e-3, 0, 0, 0], atol=1e-6)


def test_axle_loads_carry_the_weight():
    veh = parameter_sets()["table4"]
    W = veh.system().axle_loads()
    total = (veh.m_v + 2 * veh.m_b + 4 * veh.m_w) * G
    np.testing.assert_allclose(W.sum(), total, rtol=1e-12)
    np.testing.assert_allclose(W, total / 4, rtol=1e-12)  # symmetric vehicle
    hc = HalfCar(m_s=2.0e4, I_s=1e6, K=1e6, C=1e4, D=5.0)
    np.testing.assert_allclose(hc.system().axle_loads(), 1e4 * G)


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 10_000), lam=st.floats(2.0, 40.0))
def test_carriage_mirror_symmetry(seed, lam):
    """Exciting bogie 2 as bogie 1 was excited mirrors the response front to back."""
    sysm = parameter_sets()["table1"].system()
    dt, N = 2e-3, 800
    t = np.arange(N) * dt
    p, dp = random_profile(30 * t, rms=1e-3, lam_min=lam, lam_max=lam * 2, seed=seed)
    q, dq = np.roll(p, 40), np.roll(dp, 40)
    z = np.zeros(N)
    r1 = np.column_stack([p - p[0], q - q[0], z, z])
    r2 = np.column_stack([z, z, p - p[0], q - q[0]])
    d1 = np.column_stack([30 * dp, 30 * dq, z, z])
    d2 = np.column_stack([z, z, 30 * dp, 30 * dq])
    u1 = forward_signals(sysm, r1, d1, dt)["states"][0]
    u2 = forward_signals(sysm, r2, d2, dt)["states"][0]
    scale = np.abs(u1).max()
    np.testing.assert_allclose(u1[:, 1], u2[:, 2], atol=1e-9 * scale + 1e-15)  # bogie bounce
    np.testing.assert_allclose(u1[:, 4], u2[:, 5], atol=1e-9 * scale + 1e-15)  # bogie pitch
    np.testing.assert_allclose(u1[:, 0], u2[:, 0], atol=1e-9 * scale + 1e-15)  # body bounce
    np.testing.assert_allclose(u1[:, 3], -u2[:, 3], atol=1e-9 * scale + 1e-15)  # body pitch


def table1_round_trip(veh: Carriage, speed=33.0, length=100.0, fs=1000.0, seed=3):
    sysm = veh.system()
    dt = 1 / fs
    span = length + sysm.axle_offsets_m[-1]
    t = np.arange(int(span / speed * fs)) * dt
    prof = lambda x: random_profile(x, rms=1e-3, lam_min=0.5, lam_max=60, seed=seed)  # noqa: E731
    r, rd = wheel_inputs(sysm, prof, t, speed, sysm.axle_offsets_m[-1])
    sig = forward_signals(sysm, r, rd, dt)
    ap = apparent_profile(sysm, sig, dt)
    return t, r, ap, sysm


def test_round_trip_table1_within_one_percent_in_band():
    veh = parameter_sets()["table1"]
    t, r, ap, sysm = table1_round_trip(veh)
    dx = 0.05
    grid = position_grid(0, 100, dx)
    for h, off in enumerate(sysm.axle_offsets_m):
        x = 33.0 * t - off + sysm.axle_offsets_m[-1]
        true = to_grid(r[:, h], x, grid)
        est = to_grid(ap[h], x, grid)
        err = band_relative_error(true, est, dx, 1.0, 25.0)
        assert err < 0.01, (h, err)
    # Raw drift (no detrending) of the exact round trip: far below the profile.
    assert np.max(np.abs(ap.T - r)) < 1e-3 * np.abs(r).max() + 1e-7


@settings(max_examples=8, deadline=None)
@given(
    m_v=st.floats(2.0e4, 4.5e4),
    I_v=st.floats(1.0e6, 3.0e6),
    k_s=st.floats(0.5e6, 1.5e6),
    speed=st.floats(10.0, 45.0),
)
def test_round_trip_any_carriage(m_v, I_v, k_s, speed):
    base = parameter_sets()["table1"]
    veh = Carriage(**{**base.__dict__, "m_v": m_v, "I_v": I_v, "k_s": k_s})
    t, r, ap, _ = table1_round_trip(veh, speed=speed, length=40.0, fs=500.0)
    rel = np.sqrt(np.mean((ap.T - r) ** 2)) / r.std()
    assert rel < 0.02


def test_round_trip_halfcar():
    hc = parameter_sets()["table6"]
    sysm = hc.system()
    dt = 1e-3
    t = np.arange(3000) * dt
    r, rd = wheel_inputs(sysm, lambda x: random_profile(x, seed=5), t, 25.0, 5.0)
    sig = forward_signals(sysm, r, rd, dt)
    ap = apparent_profile(sysm, {c: sig[c] for c in sysm.channels}, dt)
    assert np.sqrt(np.mean((ap.T - r) ** 2)) / r.std() < 0.01


def test_profile_operator_vectorised_equals_direct():
    base = parameter_sets()["table1"]
    t, r, ap, sysm = table1_round_trip(base, length=30.0)
    sig = forward_signals(sysm, r, np.gradient(r, t, axis=0), t[1])
    op = ProfileOperator.build(sysm, sig, t[1])
    trials = np.array([[3.0e4, 1.8e6], [3.6e4, 2.2e6], list(body_masses(sysm))])
    many = op(trials)
    for p, (mv, iv) in enumerate(trials):
        direct = apparent_profile(
            Carriage(**{**base.__dict__, "m_v": mv, "I_v": iv}).system(), sig, t[1]
        )
        np.testing.assert_allclose(many[p], direct, atol=1e-12)


def test_inverse_on_independent_samples(sample_copy):
    """Signals of an independent simulator, inverted with its true properties."""
    from railopt.batch import read_batch, read_truth, read_truth_ap
    from railopt.vehicles import make_vehicle

    b = read_batch(sample_copy)
    truth = read_truth(sample_copy)
    for i, run in enumerate(b.runs[:2]):
        props = truth["global_actual"] | {k: truth["runs"][i][k] for k in ("m_v", "I_v")}
        sysm = make_vehicle(b.vehicle.model, props).system()
        ap = apparent_profile(sysm, run.signals, b.dt)
        ta = read_truth_ap(sample_copy, run.stem)
        for h in range(4):
            true = ta[f"axle{h + 1}_m"] - ta[f"axle{h + 1}_m"][0]
            assert np.sqrt(np.mean((ap[h] - true) ** 2)) < 1e-3 * true.std()
