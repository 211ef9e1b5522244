"""The Newmark-constrained NLP's own parts, against closed forms.

The NLP picks each grid point's four B-spline taps by index in MX (``_spline``) and
composes the Newmark steps in SX; those steps against the problem's own Newmark filters
and its optimum against the condensed problem's are in ``tests/test_calibration.py``.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from railopt.calibration.constrained import _spline, _spline_derivatives

# inside the taps, away from the clip that only guards the line search
positions = st.lists(st.floats(2.5, 35.0), min_size=1, max_size=8)


def _eval_spline(values, s):
    import casadi as ca

    return np.asarray(_spline(ca.DM(values), ca.DM.zeros(len(s)), ca.DM(s), len(values))).ravel()


@settings(max_examples=30, deadline=None)
@given(s=positions, a=st.floats(-5, 5), b=st.floats(-5, 5))
def test_the_cubic_b_spline_reproduces_lines_and_shifts_parabolas(s, a, b):
    """Σ_t B(s − t) (a + b t) = a + b s and Σ_t B(s − t) t² = s² + 1/3 (the cardinal
    cubic B-spline's moments), wherever s falls between the taps."""
    t = np.arange(40.0)
    np.testing.assert_allclose(_eval_spline(a + b * t, s), a + b * np.asarray(s), atol=1e-9)
    np.testing.assert_allclose(_eval_spline(t**2, s), np.asarray(s) ** 2 + 1 / 3, rtol=1e-12)


@settings(max_examples=20, deadline=None)
@given(s=positions, seed=st.integers(0, 2**16))
def test_the_spline_derivatives_are_its_derivatives(s, seed):
    """Values linear in the other unknowns (values = M x) at positions bending with x_v
    alone (s = s0 + a x_v + b x_v²/2): the Jacobian and the speed's curvature column match
    central differences of the value and of the weighted gradient."""
    import casadi as ca

    rng = np.random.default_rng(seed)
    nx, v = 3, 2
    M = rng.normal(size=(40, nx))
    M[:, v] = 0.0  # the values (body samples, base coefficients) do not move with speed
    a, b = rng.normal(scale=0.3, size=(2, len(s)))
    w = rng.normal(size=len(s))
    x = ca.MX.sym("x", nx)
    xv = x[v]
    out = _spline_derivatives(ca.mtimes(ca.DM(M), x), ca.DM.zeros(len(s)),
                              ca.DM(s) + ca.DM(a) * xv + ca.DM(b) * xv * xv / 2, 40,
                              ca.DM(a) + ca.DM(b) * xv, v, nx, ca.MX(ca.DM(M)), ca.DM(w),
                              ca.DM(b))  # fmt: skip
    f = ca.Function("f", [x], list(out))
    x0 = rng.normal(scale=0.2, size=nx)
    y0, J, h = (np.asarray(o) for o in f(x0))
    step = 1e-6
    for k in range(nx):
        e = np.zeros(nx)
        e[k] = step
        up, down = f(x0 + e), f(x0 - e)
        fd = (np.asarray(up[0]) - np.asarray(down[0])).ravel() / (2 * step)
        np.testing.assert_allclose(J[:, k], fd, rtol=1e-5, atol=1e-6 * np.abs(y0).max())
        # ∂/∂x_k of wᵀ ∂y/∂x_v: the curvature's column of the speed, by symmetry its row
        gv = (w @ np.asarray(up[1])[:, v] - w @ np.asarray(down[1])[:, v]) / (2 * step)
        assert h.ravel()[k] == pytest.approx(gv, rel=1e-5, abs=1e-6 * np.abs(h).max())
