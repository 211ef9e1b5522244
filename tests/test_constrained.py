"""The Newmark-constrained NLP's own parts, against closed forms.

The NLP picks each grid point's four B-spline taps by index in MX (``_spline``) and
composes the Newmark steps in SX; its optimum against the condensed problem's is in
``tests/test_calibration.py``.
"""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from railopt.calibration.constrained import _spline, newmark_states

# inside the taps, away from the clip that only guards the line search
positions = st.lists(st.floats(2.5, 35.0), min_size=1, max_size=8)


def _eval_spline(values, s, jac=None, ds=None):
    import casadi as ca

    nx = 1 if jac is None else jac.shape[1]
    x = ca.MX.sym("x", nx)
    v = ca.MX(ca.DM(values)) if jac is None else ca.mtimes(ca.DM(jac), x)
    out = _spline(v, ca.DM.zeros(len(s)), ca.DM(s) + (0 if ds is None else ca.mtimes(ca.DM(ds), x)),
                  len(values), None if ds is None else ca.MX(ca.DM(ds)),
                  None if jac is None else ca.MX(ca.DM(jac)))  # fmt: skip
    return ca.Function("s", [x], list(out) if ds is not None else [out])


@settings(max_examples=30, deadline=None)
@given(s=positions, a=st.floats(-5, 5), b=st.floats(-5, 5))
def test_the_cubic_b_spline_reproduces_lines_and_shifts_parabolas(s, a, b):
    """Σ_t B(s − t) (a + b t) = a + b s and Σ_t B(s − t) t² = s² + 1/3 (the cardinal
    cubic B-spline's moments), wherever s falls between the taps."""
    t = np.arange(40.0)
    f = _eval_spline(a + b * t, s)
    np.testing.assert_allclose(np.asarray(f(0)).ravel(), a + b * np.asarray(s), atol=1e-9)
    f2 = _eval_spline(t**2, s)
    np.testing.assert_allclose(np.asarray(f2(0)).ravel(), np.asarray(s) ** 2 + 1 / 3, rtol=1e-12)


@settings(max_examples=20, deadline=None)
@given(s=positions, seed=st.integers(0, 2**16))
def test_the_spline_jacobian_is_its_derivative(s, seed):
    """Values linear in x (values = M x) at positions moving with x (s = s0 + C x): the
    returned Jacobian matches central differences of the value."""
    rng = np.random.default_rng(seed)
    M = rng.normal(size=(40, 3))
    C = rng.normal(scale=0.3, size=(len(s), 3))
    f = _eval_spline(np.zeros(40), s, jac=M, ds=C)
    x0 = rng.normal(scale=0.2, size=3)
    y0, J = (np.asarray(v) for v in f(x0))
    h = 1e-6
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        fd = (np.asarray(f(x0 + e)[0]) - np.asarray(f(x0 - e)[0])).ravel() / (2 * h)
        np.testing.assert_allclose(J[:, k], fd, rtol=1e-5, atol=1e-6 * np.abs(y0).max())


def test_newmark_from_rest_under_a_constant_force_tends_to_the_static_deflection():
    """m ü + c u̇ + k u = q from rest: the average-acceleration recursion settles at the
    static deflection q/k, and its first step is the scheme's closed form."""
    m, c, k, q, dt = 2.0, 40.0, 800.0, 3.0, 1e-3
    u, v = newmark_states(m, c, k, np.full(4000, q), dt)
    assert abs(u[-1] - q / k) < 1e-9 and abs(v[-1]) < 1e-8
    # the first step: a0 = q/m, a1 = (q − c dt/2 a0 − k dt²/4 a0)/m_eff, u1 = dt²/4 (a0 + a1)
    a0 = q / m
    a1 = (q - c * dt / 2 * a0 - k * dt * dt / 4 * a0) / (m + c * dt / 2 + k * dt * dt / 4)
    assert u[1] == np.float64(dt * dt / 4 * (a0 + a1))
