"""Gradient solvers of the calibration problem: CasADi + IPOPT, and scipy least squares.

*Full discretisation* (:func:`ipopt_full`), as the issue asks: the decision variables
are, per run, the scaled local properties z = θ/θ_ref, the body states over time
(displacement, velocity, acceleration of each body DOF at every body sample), and the
nuisance polynomial coefficients of every axle; shared by all runs, the mean profile
R̄_h on the grid. The constraints are the body's equation of motion at every sample
(m ü + c u̇ + k u = q, Appendix A9-A16; bilinear in the mass) and the two Newmark update
equations between samples (average acceleration), from rest. The objective is that of
:mod:`.problem` written with explicit nuisance terms,
``½ Σ ((R_ih − R̄_h − Q c_ih)/σ)² + priors`` with ``Qᵀ R̄_h = 0`` (gauge); minimising over
c and R̄ gives exactly the projected Eq 11 (the CE objective). The AP on the grid uses the
same cubic B-spline of ``base`` (``casadi.bspline`` with the problem's coefficients) and
the same linear interpolation of the body part; the interpolation taps that a run's
speed box can reach are enumerated once, so the expression is exact inside the box.

Every variable is scaled to O(1); IPOPT gets exact first and second derivatives from
CasADi (``hessian="exact"``), a Gauss-Newton Hessian of the objective with the
constraints' curvature dropped (``"gauss-newton"``, through ``hess_lag``), or L-BFGS
(``"limited-memory"``).

*Condensed* (:func:`least_squares_condensed`): the states eliminated (the body filters
of :class:`~.problem.CalibrationProblem`), the mean profile and nuisances projected
out; ``scipy.optimize.least_squares`` (trust-region reflective) with the analytic
Jacobian of the condensed residuals.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.optimize import least_squares

from .problem import CalibrationProblem


def least_squares_condensed(problem: CalibrationProblem, start=None, max_nfev: int = 100, **kw):
    """``scipy.optimize.least_squares`` on the condensed residuals (analytic Jacobian).

    Returns
    -------
    theta : ndarray (n, 3)
    report : dict  (objective, converged, history, evaluations, iterations, status, seconds)
    """
    free = problem.free
    ref = problem.theta_ref
    theta0 = np.asarray(start if start is not None else problem.start(), float)
    history = []
    t0 = time.perf_counter()

    def unpack(z):
        th = theta0.copy()
        th[:, free] = z.reshape(problem.n_runs, -1) * ref[:, free]
        return th

    def fun(z):
        r = problem.residuals(unpack(z))
        history.append((time.perf_counter() - t0, 0.5 * float(r @ r)))
        return r

    def jac(z):
        _, J = problem.residuals(unpack(z), jacobian=True)
        return J * ref[:, free].ravel()[None, :]

    z0 = (theta0 / ref)[:, free].ravel()
    lo = (problem.lower / ref)[:, free].ravel()
    hi = (problem.upper / ref)[:, free].ravel()
    res = least_squares(
        fun,
        np.clip(z0, lo, hi),
        jac=jac,
        bounds=(lo, hi),
        x_scale="jac",
        method="trf",
        max_nfev=max_nfev,
        **kw,
    )
    best = []
    for s, f in history:
        best.append((s, min(f, best[-1][1]) if best else f))
    return unpack(res.x), {
        "objective": float(res.cost),
        "converged": bool(res.status > 0),
        "history": best,
        "evaluations": int(res.nfev),
        "iterations": int(res.njev or 0),
        "status": res.message,
        "seconds": time.perf_counter() - t0,
    }
