"""railopt.calibration.lsq: scipy's least squares, its last Jacobian spared."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import optimize

from railopt.calibration.lsq import forward_difference, least_squares


def _model(p, t):
    """An exponential decay plus offset, the residuals' model (smooth, nonlinear)."""
    return p[0] * np.exp(-p[1] * t) + p[2]


@settings(max_examples=25, deadline=None)
@given(
    a=st.floats(0.5, 3.0),
    k=st.floats(0.2, 2.0),
    c=st.floats(-1.0, 1.0),
    seed=st.integers(0, 10_000),
)
def test_same_optimum_as_scipy_with_fewer_jacobians(a, k, c, seed):
    t = np.linspace(0, 5, 60)
    y = _model((a, k, c), t) + 0.01 * np.random.default_rng(seed).standard_normal(t.size)

    def fun(p):
        return _model(p, t) - y

    calls = {"n": 0}

    def jac(p):
        calls["n"] += 1
        return forward_difference(fun, 1e-6)(p)

    opts = {"bounds": ([0, 0, -5], [10, 10, 5]), "xtol": 1e-4, "gtol": 1e-4}
    ref = optimize.least_squares(fun, [1.0, 1.0, 0.0], jac=jac, ftol=1e-4, **opts)
    n_ref, calls["n"] = calls["n"], 0
    res = least_squares(fun, [1.0, 1.0, 0.0], jac, 1e-4, **opts)
    # the same path to the same point: only a Jacobian scipy would not have used is left
    np.testing.assert_allclose(res.x, ref.x, rtol=1e-9, atol=1e-12)
    assert res.nfev == ref.nfev
    assert calls["n"] == n_ref - res.njev_spared
    if ref.status == 2:  # stopped by ftol: the Jacobian at that point was not needed
        assert res.njev_spared >= 1


def test_forward_difference_takes_scipys_steps():
    """The Jacobian of a residual whose forward difference shows its step exactly
    (a quadratic: (f(x + h) − f(x)) / h = 2x + h), as scipy's diff_step takes it."""

    def fun(x):
        return x**2

    x = np.array([0.0465, -0.014, 0.2, 0.0])
    J = forward_difference(fun, 1e-3)(x)
    sign = np.where(x >= 0, 1.0, -1.0)
    h = np.where(x != 0, 1e-3 * x, np.sqrt(np.finfo(float).eps) * sign)
    np.testing.assert_allclose(np.diag(J), 2 * x + h, rtol=1e-6, atol=1e-12)
    from scipy.optimize._numdiff import approx_derivative  # scipy's own, as least_squares

    np.testing.assert_allclose(J, approx_derivative(fun, x, "2-point", rel_step=1e-3), rtol=1e-9)


def test_without_ftol_every_jacobian_is_taken():
    t = np.linspace(0, 5, 40)
    y = _model((2.0, 0.7, 0.1), t)

    def fun(p):
        return _model(p, t) - y

    res = least_squares(fun, [1.0, 1.0, 0.0], forward_difference(fun, 1e-6), None, xtol=1e-10)
    assert res.njev_spared == 0
    np.testing.assert_allclose(res.x, [2.0, 0.7, 0.1], rtol=1e-6)
