"""The within-bogie refinement under sensor noise: the band of the off-bridge differences,
the residual's independent rows and the calibration's posterior as the refinement's prior.

Checked against closed forms: a Butterworth low-pass's pass and stop bands, the integrated
autocorrelation time of an AR(1) process, ``(1 + φ) / (1 − φ)``, and the linear-Gaussian
posterior of a linear model, solved as one stacked least-squares problem.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.signal import lfilter

from railopt.calibration.globals import PHI_KEYS
from railopt.influence import band_limited
from railopt.refine import REFINE_GLOBALS, correlation_length, effective_rows, prior_update

NAMES = (*REFINE_GLOBALS, "m_v", "I_v")


@settings(max_examples=20, deadline=None)
@given(st.floats(0.5, 3.0), st.floats(0.0, 6.3))
def test_band_limit_keeps_long_waves_and_removes_short_ones(cutoff, phase):
    """A wave four times the cut-off wavelength passes (1 % in the interior); one a quarter
    of it is gone (below 1 %)."""
    h = 0.05
    x = np.arange(0.0, 60.0, h)
    inner = (x > 10) & (x < 50)
    long = np.sin(2 * np.pi * x / (4 * cutoff) + phase)
    short = np.sin(2 * np.pi * x / (cutoff / 4) + phase)
    out_long = band_limited(long, x, cutoff)
    out_short = band_limited(short, x, cutoff)
    assert np.max(abs(out_long - long)[inner]) < 0.01
    assert np.max(abs(out_short)[inner]) < 0.01


@settings(max_examples=10, deadline=None)
@given(st.floats(0.3, 3.0), st.integers(0, 2**32 - 1))
def test_band_limit_is_the_forward_backward_butterworth(cutoff, seed):
    """Away from the ends it is scipy's ``sosfiltfilt`` of an order-4 Butterworth at the
    cut-off (the same |H|², 1 / (1 + (tan(π k h) / tan(π k_c h))⁸)), to 1e-6 of the
    signal."""
    from scipy.signal import butter, sosfiltfilt

    h = 0.05
    x = np.arange(0.0, 200.0, h)
    v = np.random.default_rng(seed).standard_normal(len(x))
    want = sosfiltfilt(butter(4, 2 * h / cutoff, output="sos"), v)
    inner = (x > 50) & (x < 150)
    got = band_limited(v, x, cutoff)
    assert np.max(abs(got - want)[inner]) < 1e-6 * np.max(abs(v))


def test_band_limit_filters_each_side_of_a_gap_on_its_own():
    """The off-bridge rows lie on both sides of the deck: each side is filtered alone, so
    nothing of one reaches the other; no cut-off leaves the values as they are."""
    h = 0.05
    rng = np.random.default_rng(1)
    before, after = np.arange(-40.0, -1.0, h), np.arange(11.0, 50.0, h)
    x = np.r_[before, after]
    v = rng.standard_normal(len(x))
    out = band_limited(v, x, 1.0)
    n = len(before)
    np.testing.assert_allclose(out[:n], band_limited(v[:n], before, 1.0), atol=1e-14)
    np.testing.assert_allclose(out[n:], band_limited(v[n:], after, 1.0), atol=1e-14)
    np.testing.assert_array_equal(band_limited(v, x, None), v)


@settings(max_examples=8, deadline=None)
@given(st.floats(0.0, 0.8), st.integers(0, 2**32 - 1))
def test_correlation_length_of_an_ar1_process(phi, seed):
    """AR(1) with coefficient φ: τ = 1 + 2 Σ φ^k = (1 + φ) / (1 − φ) (15 % on 200 000
    samples, about five of the estimate's sd; the sum cut at its first negative lag)."""
    e = np.random.default_rng(seed).standard_normal(200_000)
    r = lfilter([1.0], [1.0, -phi], e)
    assert correlation_length(r) == pytest.approx((1 + phi) / (1 - phi), rel=0.15, abs=0.05)


def test_effective_rows_add_over_blocks():
    """Each block counts its own length over its own correlation length."""
    rng = np.random.default_rng(3)
    a = rng.standard_normal(5000)
    b = lfilter([1.0], [1.0, -0.8], rng.standard_normal(8000))
    want = 5000 / correlation_length(a) + 8000 / correlation_length(b)
    assert effective_rows(np.r_[a, b], [5000, 8000]) == pytest.approx(want)
    assert effective_rows(np.r_[a, b], [5000, 8000]) < 5000 + 8000 / 5


def _linear_problem(seed, n_rows=200):
    rng = np.random.default_rng(seed)
    J = rng.standard_normal((n_rows, len(NAMES)))
    b = J @ rng.uniform(-0.05, 0.05, len(NAMES)) + 0.3 * rng.standard_normal(n_rows)
    z0 = np.linalg.lstsq(J, b, rcond=None)[0]
    a = rng.standard_normal((9, 9))
    prior = 1e-3 * (a @ a.T + 0.5 * np.eye(9))
    return J, b, z0, J @ z0 - b, prior


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 2**32 - 1), st.floats(1.0, 1e4))
def test_prior_update_is_the_linear_gaussian_posterior(seed, n_eff):
    """For a linear residual ``J z − b`` the update is exact: its mode solves the stacked
    problem [√w J; Lᵀ] z = [√w b; 0] (w = n_eff / ‖r(z0)‖², L Lᵀ the prior's precision
    given the held m_b, m_w), its covariance is (Σ⁻¹ + w JᵀJ)⁻¹ on ln φ."""
    J, b, z0, r0, prior = _linear_problem(seed)
    z, cov = prior_update(z0, r0, J, n_eff, prior, NAMES)
    idx = [PHI_KEYS.index(k) for k in NAMES]
    precision = np.linalg.inv(prior)
    L = np.linalg.cholesky(precision[np.ix_(idx, idx)])
    w = n_eff / (r0 @ r0)
    A = np.vstack([np.sqrt(w) * J, L.T])
    rhs = np.r_[np.sqrt(w) * b, np.zeros(len(NAMES))]
    np.testing.assert_allclose(z, np.linalg.lstsq(A, rhs, rcond=None)[0], rtol=1e-8, atol=1e-12)
    Jphi = np.zeros((len(b), 9))
    Jphi[:, idx] = J
    want = np.linalg.inv(precision + w * Jphi.T @ Jphi)
    np.testing.assert_allclose(cov, want, rtol=1e-7, atol=1e-14)
    # the data only add information: no variance grows
    assert np.all(np.diag(cov) <= np.diag(prior) * (1 + 1e-9))


def test_prior_update_between_its_limits():
    """Without data weight the mode is the prior's (the calibration: z = 0); with a
    dominant one it is the data-only optimum."""
    J, _, z0, r0, prior = _linear_problem(7)
    weak = prior_update(z0, r0, J, 1e-9, prior, NAMES)[0]
    strong = prior_update(z0, r0, J, 1e12, prior, NAMES)[0]
    assert np.max(abs(weak)) < 1e-6 * np.max(abs(z0))
    np.testing.assert_allclose(strong, z0, rtol=1e-6, atol=1e-9)
