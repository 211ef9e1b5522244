"""MR-IL (Section 5) against closed forms of a simply supported beam.

Synthetic quasi-static moving-reference APs: for a simply supported beam the deflection
at x under a unit load at a is ``G(x, a) = a (L − x)(2Lx − x² − a²) / (6 L EI)`` (a ≤ x,
symmetric), so ``J⁰(x) = x² (L − x)² / (3 EI L)`` and ``J¹(x, x − d) = G(x, x − d)``.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import random_profile
from hypothesis import given, settings
from hypothesis import strategies as st

from railopt.apparent_profile import off_bridge_detrend, position_grid, to_grid
from railopt.errors import InputError
from railopt.influence import (
    eq18_normal_equations,
    lowpass,
    matrix_method,
    moving_reference,
    mr_il,
    offbridge_spectrum,
    scan_grid,
    track_compliance,
)
from railopt.profiles import BatchProfiles, RunProfile


def beam_G(x, a, L, EI):
    """Deflection of a simply supported beam at x under a unit load at a, m/N."""
    x, a = np.broadcast_arrays(np.asarray(x, float), np.asarray(a, float))
    lo, hi = np.minimum(x, a), np.maximum(x, a)
    out = lo * (L - hi) * (2 * L * hi - hi**2 - lo**2) / (6 * L * EI)
    return np.where((lo < 0) | (hi > L), 0.0, out)


def beam_j0(x, L, EI):
    x = np.asarray(x, float)
    return np.where((x < 0) | (x > L), 0.0, x**2 * (L - x) ** 2 / (3 * EI * L))


def synthetic_batch(
    n_runs=8,
    L=15.0,
    EI=5e9,
    d=2.56,
    profile_rms=0.0,
    compliance=0.0,
    seed=0,
    drift=0.0,
    noise=0.0,
    pre=60.0,
    post=30.0,
    fs=500.0,
    profile_seed=7,
    common_mode=0.0,
    dyn_rms=0.0,
    track_compliance=0.0,
):
    """Quasi-static APs of a 2-axle bogie over a simply supported beam.

    Each run: axle loads W ~ 110 kN ± 10 %, speed 20–35 m/s; the AP of each axle is the
    profile (same for every run) + the beam's deflection under both axles + the track
    compliance ``compliance`` (m/N) under the wheel while it is on the bridge + an
    optional quadratic drift and white noise; the drift is then removed as
    :func:`railopt.profiles.run_profile` does. With ``dyn_rms`` (N) each axle's load has
    a dynamic part of its own (random sines of 1-6 Hz), which loads the beam and, through
    ``track_compliance`` (m/N, on and off the bridge), the track under that wheel.
    """
    rng = np.random.default_rng(seed)

    def prof(x):
        if profile_rms == 0:
            return np.zeros_like(x)
        return random_profile(x, rms=profile_rms, seed=profile_seed)[0]

    runs = []
    lo, hi = -pre, L + post
    grid = position_grid(lo - d, hi, 0.05)
    for i in range(n_runs):
        W = 110e3 * (1 + 0.1 * rng.standard_normal())
        v = rng.uniform(20, 35)
        t = np.arange(int((hi - lo) / v * fs)) / fs
        te = pre / v
        xa = v * (t - te)
        xb = xa - d
        on_a = ((xa >= 0) & (xa <= L)).astype(float)
        on_b = ((xb >= 0) & (xb <= L)).astype(float)
        rng_q = np.random.default_rng([seed, i])  # apart: the other draws stay as they were
        f = rng_q.uniform(1.0, 6.0, (2, 6))
        ph = rng_q.uniform(0, 2 * np.pi, (2, 6))
        dq = dyn_rms / np.sqrt(3) * np.sin(2 * np.pi * f[..., None] * t + ph[..., None]).sum(1)
        qa, qb = W + dq[0], W + dq[1]
        ra = prof(xa) + qa * (beam_j0(xa, L, EI) + compliance * on_a) + qb * beam_G(xa, xb, L, EI)
        rb = prof(xb) + qb * (beam_j0(xb, L, EI) + compliance * on_b) + qa * beam_G(xb, xa, L, EI)
        ra, rb = ra + track_compliance * dq[0], rb + track_compliance * dq[1]
        ap = np.array([ra, rb])
        ts = t / t[-1]
        ap = ap + drift * rng.standard_normal((2, 3)) @ np.array([np.ones_like(ts), ts, ts**2])
        ap = ap + noise * rng.standard_normal(ap.shape)
        ap = ap + common_mode * np.sin(2 * np.pi * 1.2 * t + rng.uniform(0, 2 * np.pi))
        x = np.array([xa, xb])
        ap_d, dr = off_bridge_detrend(ap, t, x)
        runs.append(
            RunProfile(
                f"run_{i:03d}.csv",
                t,
                x,
                ap_d,
                dr,
                to_grid(ap_d, x, grid),
                v,
                np.array([W, W]),
                dq if dyn_rms else None,
            )
        )
    return BatchProfiles(grid, tuple(runs), "halfcar")


def test_scan_grid_divides_spacing():
    h, c = scan_grid(2.56)
    assert c == 51 and abs(c * h - 2.56) < 1e-12
    h, c = scan_grid(17.0)
    assert c == 340 and abs(h - 0.05) < 1e-12


def test_moving_reference_positions():
    P = synthetic_batch(n_runs=1)
    (ref,) = moving_reference(P, 15.0)
    x = ref.x
    run = P.runs[0]
    # Axle B's AP at position x is the one recorded when axle A was at x + d.
    i = np.argmin(abs(run.x[1] - 7.0))
    assert np.interp(run.x[1, i], x, ref.r_b) == pytest.approx(run.ap_time[1, i], abs=1e-7)
    assert ref.w_a == ref.w_b == pytest.approx(run.axle_loads_N[0])


def test_eq18_against_cvxpy_at_zero_regularisation():
    """cvxpy/Clarabel with λ = 0 and no nuisance equals the derived Eq 18 solution."""
    L, EI = 10.0, 3e9
    P = synthetic_batch(n_runs=3, L=L, EI=EI, d=2.0, pre=3.0, post=3.0, seed=3)
    refs = moving_reference(P, L, margin_m=0.0, dx=0.1)
    x, J, lam = matrix_method(refs, L, lam=0.0, nuisance_degree=-1)
    assert lam == 0.0
    # Eq 18 built from the formula, on the scans with an axle on the bridge.
    c = refs[0].c
    n = len(x)
    k0 = int(np.flatnonzero(refs[0].k == 0)[0])
    ys = []
    for r in refs:
        ra = r.r_a[k0 : k0 + n + c]
        rb = r.r_b[k0 - c : k0 + n]  # axle B when A is at x: B at x − d
        ys.append(r.w_a * ra - r.w_b * rb)
    A, b = eq18_normal_equations(np.array(ys), [r.w_a for r in refs], [r.w_b for r in refs], c)
    J18 = np.linalg.solve(A, b)
    assert np.max(abs(J - J18)) < 1e-6 * np.max(abs(J18))
    # Both recover the beam's J⁰ (the data are exact up to interpolation).
    assert np.max(abs(J18 - beam_j0(x, L, EI))) < 0.01 * np.max(beam_j0(x, L, EI))
    # The normal matrix of Eq 18 is the Gram matrix of the Eq 17 design.
    Xd = np.zeros((n + c, n))
    for j in range(n):
        Xd[j, j] = refs[0].w_a ** 2
        Xd[j + c, j] = -(refs[0].w_b ** 2)
    A1, _ = eq18_normal_equations(ys[0], refs[0].w_a, refs[0].w_b, c)
    np.testing.assert_allclose(A1, Xd.T @ Xd, rtol=1e-12)


@pytest.mark.parametrize("compress", ["none", "qr", "normal"])
def test_compressed_forms_agree(compress):
    P = synthetic_batch(n_runs=3, drift=1e-4, seed=5)
    refs = moving_reference(P, 15.0)
    _, J_np, _ = matrix_method(refs, 15.0, lam=1e2, nuisance_degree=2, solver="numpy")
    _, J_cv, _ = matrix_method(refs, 15.0, lam=1e2, nuisance_degree=2, compress=compress)
    assert np.max(abs(J_cv - J_np)) < 1e-5 * np.max(abs(J_np))


def test_closed_form_mril_no_profile():
    """Without a profile, J⁰ (raw, per run and joint) and the cross MR-IL match the beam."""
    L, EI, d = 15.0, 5e9, 2.56
    P = synthetic_batch(n_runs=6, L=L, EI=EI, d=d, drift=2e-4, seed=1)
    il = mr_il(P, L, n_boot=0)
    j_true = beam_j0(il.x, L, EI)
    scale = j_true.max()
    assert np.max(abs(il.j0_mean - j_true)) < 0.01 * scale
    assert np.max(abs(il.j0 - j_true)) < 0.01 * scale
    assert abs(il.compliance_m_per_N) < 0.01 * scale
    g_true = beam_G(il.cross_x, il.cross_x - d, L, EI)
    assert np.max(abs(il.cross - g_true)) < 0.01 * g_true.max()
    assert il.lines["paper"].mid == pytest.approx(L**3 / (48 * EI), rel=0.01)
    assert il.lines["paper"].area == pytest.approx(L**4 / (90 * EI), rel=0.01)
    assert set(il.lam) >= {"raw", "cross", "raw_runs"}


def test_compliance_term_separated():
    """A track compliance under the wheel on the bridge shows as the compliance term;
    the bridge part is the beam's own J⁰ and the cross MR-IL does not see it."""
    L, EI, d = 15.0, 5e9, 2.56
    c_t = 4.7e-9
    P = synthetic_batch(n_runs=6, L=L, EI=EI, d=d, compliance=c_t, seed=2)
    il = mr_il(P, L, n_boot=0)
    j_true = beam_j0(il.x, L, EI)
    assert il.compliance_m_per_N == pytest.approx(c_t, rel=0.05)
    inner = (il.x > 1.0) & (il.x < L - 1.0)  # the step at each abutment is smoothed
    assert np.max(abs(il.j0_bridge - j_true)[inner]) < 0.03 * j_true.max()
    assert il.lines["bridge"].mid == pytest.approx(L**3 / (48 * EI), rel=0.02)
    # The paper's raw J⁰ carries the compliance: mid-span value J⁰ + c.
    assert il.lines["paper"].mid == pytest.approx(L**3 / (48 * EI) + c_t, rel=0.02)
    g_true = beam_G(il.cross_x, il.cross_x - d, L, EI)
    assert np.max(abs(il.cross - g_true)) < 0.02 * g_true.max()


def test_long_span_mril_against_closed_form():
    """A 60 m span (coarser scans, :func:`scan_target`): the lines still match the beam,
    with their bootstrap. At 0.05 m scans its cross line had more unknowns than the
    per-run normal equations are kept for, and the bootstrap stopped with a shape error."""
    L, EI = 60.0, 5e9 * 4**3
    P = synthetic_batch(n_runs=4, L=L, EI=EI, pre=120.0, post=65.0, seed=2)
    il = mr_il(P, L, routes=("raw", "cross"), n_boot=8)
    assert il.lines["paper"].mid == pytest.approx(L**3 / (48 * EI), rel=0.01)
    assert il.lines["paper"].area == pytest.approx(L**4 / (90 * EI), rel=0.01)
    g_true = beam_G(il.cross_x, il.cross_x - 2.56, L, EI)
    assert np.max(abs(il.cross - g_true)) < 0.01 * g_true.max()
    boot = il.lines["cross"].boot_mid
    assert boot.shape == (8,) and np.all(np.isfinite(boot))


@settings(max_examples=4, deadline=None)
@given(st.floats(1.5, 4.0), st.integers(0, 1000))
def test_cross_mril_scales_with_flexibility(d, seed):
    """The profile-free cross MR-IL is unchanged by the profile and scales with 1/EI."""
    L = 12.0
    a = synthetic_batch(n_runs=3, L=L, EI=4e9, d=d, profile_rms=1e-3, seed=seed)
    b = synthetic_batch(n_runs=3, L=L, EI=4e9 * 0.9, d=d, profile_rms=1e-3, seed=seed + 1)
    la, lb = (mr_il(p, L, n_boot=0, routes=("raw", "cross")) for p in (a, b))
    ga = beam_G(la.cross_x, la.cross_x - d, L, 4e9)
    # 3 runs and GCV smoothing: at d = L/3 the mid-span bias reaches ~2 % (hypothesis).
    assert np.max(abs(la.cross - ga)) < 0.03 * ga.max()
    assert lb.lines["cross"].mid / la.lines["cross"].mid == pytest.approx(1 / 0.9, rel=0.005)
    assert lb.lines["cross"].area / la.lines["cross"].area == pytest.approx(1 / 0.9, rel=0.005)


def test_lowpass_removes_short_waves_keeps_mid_span():
    """Table 3's filter: an oscillation at half the cut-off wavelength is cut by 4× or
    more, while the static line's mid-span value (what D1 reads) moves by < 1 %."""
    x = np.arange(0, 20.0001, 0.05)
    static = beam_j0(x, 20.0, 1e10)
    mid = static[len(x) // 2]
    for lam_c in (8.0, 10.0):
        wave = 0.1 * mid * np.sin(2 * np.pi * x / (lam_c / 2))
        assert np.max(abs(lowpass(wave, 0.05, lam_c))) < 0.25 * np.max(abs(wave))
        assert lowpass(static, 0.05, lam_c)[len(x) // 2] == pytest.approx(mid, rel=0.01)


def test_bad_inputs_are_one_line_errors():
    P = synthetic_batch(n_runs=1)
    with pytest.raises(InputError, match="bridge length"):
        mr_il(P, -1.0)
    with pytest.raises(InputError, match="route"):
        mr_il(P, 15.0, routes=("raw", "magic"))
    with pytest.raises(InputError, match="bogie 2"):
        mr_il(P, 15.0, bogie=2)
    empty = BatchProfiles(P.grid, (), "halfcar")
    with pytest.raises(InputError, match="no runs"):
        mr_il(empty, 15.0)


@pytest.mark.parametrize(("post", "L", "axle"), [(-5.0, 15.0, 1), (1.0, 15.0, 2), (30.0, 60.0, 1)])
def test_record_that_ends_on_the_bridge_is_refused(post, L, axle):
    # The record stops with axle 1 (or only axle 2, 2.56 m behind it) still on the deck,
    # or the span given is longer than what the record crosses: no line, but the reason.
    P = synthetic_batch(n_runs=2, L=15.0, post=post)
    with pytest.raises(InputError, match=f"run_000.csv: the record ends with axle {axle} "):
        mr_il(P, L)


def _two_bogies(a: BatchProfiles, b: BatchProfiles) -> BatchProfiles:
    """A 4-axle batch whose bogie 2 passages are those of ``b`` (same bridge); the
    shorter record of each pair is padded (positions continued, APs NaN)."""

    def pad(r, n):
        k = n - r.x.shape[1]
        if k <= 0:
            return r.x[:, :n], r.ap_time[:, :n]
        step = (r.x[:, -1] - r.x[:, -2])[:, None]
        x = np.hstack([r.x, r.x[:, -1:] + step * np.arange(1, k + 1)[None, :]])
        return x, np.hstack([r.ap_time, np.full((r.x.shape[0], k), np.nan)])

    runs = []
    for ra, rb in zip(a.runs, b.runs, strict=True):
        n = max(ra.x.shape[1], rb.x.shape[1])
        (xa, apa), (xb, apb) = pad(ra, n), pad(rb, n)
        t = np.arange(n) * (ra.t[1] - ra.t[0])
        runs.append(
            RunProfile(
                ra.file,
                t,
                np.vstack([xa, xb]),
                np.vstack([apa, apb]),
                np.zeros((4, n)),
                np.vstack([ra.ap, rb.ap]),
                ra.speed_mps,
                np.concatenate([ra.axle_loads_N, rb.axle_loads_N]),
            )
        )
    return BatchProfiles(a.grid, tuple(runs), "carriage")


def test_cross_route_uses_both_bogies():
    """The cross MR-IL is the bridge's, whichever bogie loads it: fitted to the passages
    of both bogies (twice the passages, independent noise) it is closer to the beam's
    than from bogie 1 alone."""
    L, EI, d = 15.0, 5e9, 2.56
    kw = dict(n_runs=6, L=L, EI=EI, d=d, noise=1e-4)
    P = _two_bogies(synthetic_batch(seed=1, **kw), synthetic_batch(seed=2, **kw))
    both = mr_il(P, L, routes=("raw", "cross"), n_boot=20)
    one = mr_il(P, L, routes=("raw", "cross"), n_boot=20, cross_bogies="one")
    g_true = beam_G(both.cross_x, both.cross_x - d, L, EI)
    err_both = np.max(abs(both.cross - g_true)) / g_true.max()
    err_one = np.max(abs(one.cross - g_true)) / g_true.max()
    assert err_both < 0.03 and err_both < 0.9 * err_one
    assert len(both.lines["cross"].run_mid) == 6  # per run: its two bogies together


def test_short_approach_leaves_out_the_gls_line():
    """Records that start 15 m before the bridge hold too little track for the GLS error
    model: the cross-gls line is left out, the others are still computed."""
    L = 15.0
    P = synthetic_batch(n_runs=4, L=L, pre=15.0, noise=1e-5)
    il = mr_il(P, L, n_boot=0)
    assert "cross-gls" not in il.lines and "cross" in il.lines and "paper" in il.lines
    with pytest.raises(InputError, match="too little off-bridge track"):
        offbridge_spectrum(P)


def test_track_compliance_recovered_off_the_bridge():
    """Off the bridge the axles' difference is the compliance times their dynamic loads:
    :func:`track_compliance` finds it (drift and all) and explains all of it."""
    c_t = 6e-9
    P = synthetic_batch(n_runs=4, dyn_rms=2e3, track_compliance=c_t, drift=1e-4, seed=5)
    c, r2 = track_compliance(moving_reference(P, 15.0), 15.0)
    assert c == pytest.approx(c_t, rel=0.01)
    assert r2 > 0.99
    # Without dynamic loads there is nothing to fit.
    assert track_compliance(moving_reference(synthetic_batch(n_runs=2), 15.0), 15.0) == (0, 0)


@pytest.mark.parametrize("seeds", [(11, 12), (31, 32)])
def test_cross_route_with_dynamic_loads(seeds):
    """Each axle's own dynamic load on a compliant track biases the static-load cross
    MR-IL; with the loads, the compliance fitted off the bridge and the deck's deflection
    under the loads' difference (``dynamic_j0``) the loss of EI is read within 0.3
    points; the default (without that last term) halves the static route's error."""
    L, d, EI = 15.0, 2.56, 1.6e10
    kw = dict(n_runs=8, L=L, d=d, dyn_rms=3e3, track_compliance=7e-9, profile_rms=1e-3)
    healthy = synthetic_batch(EI=EI, seed=seeds[0], **kw)
    damaged = synthetic_batch(EI=EI * 0.9, seed=seeds[1], **kw)
    err = {}
    for name, opts in {
        "static": dict(dynamic_loads=False),
        "default": {},
        "j0": dict(dynamic_j0=True),
    }.items():
        h, g = (mr_il(p, L, n_boot=0, routes=("raw", "cross"), **opts) for p in (healthy, damaged))
        D = [
            100 * (1 - getattr(h.lines["cross"], s) / getattr(g.lines["cross"], s))
            for s in ("mid", "area")
        ]
        err[name] = np.max(np.abs(np.array(D) - 10.0))
        assert g.lam["dynamic_loads"] == float(name != "static")
        assert g.lam["track_compliance"] == pytest.approx(7e-9, rel=0.02)
    assert err["j0"] < 0.3
    assert err["default"] < 0.6 * err["static"]


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 41), st.booleans())
def test_centro_eigh_is_the_eigen_decomposition(seed, n, toeplitz_rows):
    """Symmetric Toeplitz matrices (the cross rows' error covariance) split into their
    even and odd halves; any other symmetric matrix goes to eigh whole. Either way
    V diag(ev) Vᵀ is the matrix, V orthonormal, ev its eigenvalues ascending."""
    from scipy.linalg import toeplitz

    from railopt.influence.gls import centro_eigh

    rng = np.random.default_rng(seed)
    if toeplitz_rows:
        f, w = rng.uniform(0, 30, 20), rng.uniform(0, 1, 20)
        C = toeplitz((w * np.cos(2 * np.pi * np.arange(n)[:, None] * 0.01 * f)).sum(1))
    else:
        A = rng.normal(size=(n, n))
        C = A + A.T
    ev, V = centro_eigh(C)
    scale = max(np.abs(C).max(), 1e-300)
    np.testing.assert_allclose(V @ np.diag(ev) @ V.T, C, rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(V.T @ V, np.eye(n), rtol=0, atol=1e-12)
    np.testing.assert_allclose(ev, np.linalg.eigvalsh(C), rtol=0, atol=1e-12 * scale)


@settings(max_examples=30, deadline=None)
@given(
    n=st.integers(12, 80),
    rows=st.integers(1, 5),
    cut=st.floats(0.5, 10.0),
    x=st.floats(-1.0, 11.0),
    seed=st.integers(0, 2**16),
)
def test_line_statistics_of_stacked_lines_are_each_lines_own(n, rows, cut, x, seed):
    """The bootstrap's replicates go through the low-pass and the statistics at once: each
    row must come out as that line alone does (and the mid-span read as ``np.interp``)."""
    from railopt.influence.steps import _interp_weights

    rng = np.random.default_rng(seed)
    xk = np.sort(rng.uniform(0.0, 10.0, n))
    xk[1:] += np.cumsum(np.full(n - 1, 1e-3))  # strictly increasing
    lines = rng.normal(size=(rows, n))
    stacked = lowpass(lines, 0.1, cut)
    for r in range(rows):
        np.testing.assert_allclose(stacked[r], lowpass(lines[r], 0.1, cut), rtol=0, atol=1e-12)
        assert lines[r] @ _interp_weights(x, xk) == pytest.approx(np.interp(x, xk, lines[r]))
