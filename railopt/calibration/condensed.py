"""The condensed calibration problem's gradient solvers: IPOPT (CasADi) and scipy.

*Condensed*: the body states are eliminated by the body filters of
:class:`~.problem.CalibrationProblem`, the mean profile and nuisances projected out, so
the unknowns are the runs' scaled properties only and the residuals have an analytic
Jacobian. :func:`ipopt_condensed` hands IPOPT the objective, its exact gradient and a
Gauss-Newton Hessian JᵀJ through CasADi callbacks (CasADi does no symbolic work);
:func:`least_squares_condensed` is ``scipy.optimize.least_squares`` (trust-region
reflective) on the same residuals. Both reach the Newmark-constrained NLP's optimum
(:mod:`.constrained`) to 1e-10 in the properties.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.optimize import least_squares

from .problem import CalibrationProblem
from .solution import best_so_far, ipopt_report


def least_squares_condensed(problem: CalibrationProblem, start=None, max_nfev: int = 100, **kw):
    """``scipy.optimize.least_squares`` on the condensed residuals (analytic Jacobian).

    Returns
    -------
    theta : ndarray (n, 3)
    report : dict  (objective, converged, history, evaluations, iterations, status, seconds)
    """
    free = problem.free
    ref = problem.theta_ref
    n = problem.n_runs
    nf = int(free.sum())
    theta0 = problem.anchored_if_asked(
        np.asarray(start if start is not None else problem.start(), float)
    )
    history = []
    t0, c0 = time.perf_counter(), time.process_time()
    # Anchoring by elimination: the last run's scaled masses are n − Σ of the others'.
    E = np.eye(n * nf)
    dep = [(n - 1) * nf + j for j in range(problem.n_anchor)]
    for k in dep:
        E[k, k % nf :: nf] = -1.0
        E[k, k] = 0.0
    keep = [k for k in range(n * nf) if k not in dep]
    E = E[:, keep]  # z = z0 + E (y − y0)
    z0 = (theta0 / ref)[:, free].ravel()

    def unpack(y):
        th = theta0.copy()
        th[:, free] = (z0 + E @ (y - z0[keep])).reshape(n, nf) * ref[:, free]
        return th

    def fun(y):
        r = problem.residuals(unpack(y))
        history.append((time.perf_counter() - t0, 0.5 * float(r @ r)))
        return r

    def jac(y):
        _, J = problem.residuals(unpack(y), jacobian=True)
        return (J * ref[:, free].ravel()[None, :]) @ E

    lo = (problem.lower / ref)[:, free].ravel()[keep]
    hi = (problem.upper / ref)[:, free].ravel()[keep]
    res = least_squares(
        fun,
        np.clip(z0[keep], lo, hi),
        jac=jac,
        bounds=(lo, hi),
        x_scale="jac",
        method="trf",
        max_nfev=max_nfev,
        **kw,
    )
    return unpack(res.x), {
        "objective": float(res.cost),
        "converged": bool(res.status > 0),
        "history": best_so_far(history),
        "evaluations": int(res.nfev),
        "iterations": int(res.njev or 0),
        "status": res.message,
        "seconds": time.perf_counter() - t0,
        "cpu_seconds": time.process_time() - c0,
    }


def ipopt_condensed(
    problem: CalibrationProblem,
    start=None,
    max_iter: int = 300,
    tol: float = 1e-8,
    print_level: int = 0,
    acceptable_tol: float = 1e-4,
):
    """IPOPT on the condensed problem: the states, mean profile and nuisances eliminated.

    The unknowns are the scaled local properties only; the objective, its exact gradient
    and a Gauss-Newton Hessian JᵀJ come from the condensed residuals of
    :meth:`CalibrationProblem.residuals` (analytic Jacobian) through CasADi callbacks.

    ``acceptable_tol`` is IPOPT's: it stops once the scaled NLP error has stayed below it
    for 15 iterations. The fleet's APs never agree exactly (a large-residual problem), so
    with a Gauss-Newton Hessian the dual infeasibility falls only linearly after the
    properties have stopped moving: on a second vehicle (``problems/blind-test-coach.toml``)
    4 of 6 batches hit 100 iterations (and 300) short of ``tol``; with 1e-4 they stop at
    63-111 iterations with the same properties to 2e-7 relative (the blind test's batches
    unchanged to 5e-11). Hence also ``max_iter`` 300: a limit, not a cost, where the stop
    comes earlier.

    Returns
    -------
    theta : ndarray (n, 3)
    report : dict
    """
    import casadi as ca

    from .callbacks import CondensedEvaluator, Grad, Hess, Obj

    pb = problem
    free = pb.free
    n, nf = pb.n_runs, int(free.sum())
    ref = pb.theta_ref
    theta0 = pb.anchored_if_asked(np.asarray(start if start is not None else pb.start(), float))
    c0 = time.process_time()
    ev = CondensedEvaluator(pb, theta0)
    t0, theta_of, history = ev.t0, ev.theta_of, ev.history
    N = n * nf
    obj, grad, hess = Obj(ev, N), Grad(ev, N), Hess(ev, N, pb.n_anchor)
    x = ca.MX.sym("z", N)
    g = []
    for j in range(pb.n_anchor):
        g.append(ca.sum1(x[j::nf]) / n - 1)
    gg = ca.vertcat(*g) if g else ca.MX(0, 1)
    solver = ca.nlpsol(
        "calib_condensed",
        "ipopt",
        {"x": x, "f": obj(x), "g": gg},
        {
            "grad_f": grad,
            "hess_lag": hess,
            "ipopt.print_level": print_level,
            "print_time": 0,
            "ipopt.max_iter": max_iter,
            "ipopt.tol": tol,
            "ipopt.acceptable_tol": acceptable_tol,
            "ipopt.sb": "yes",
        },
    )
    z0 = (theta0 / ref)[:, free].ravel()
    sol = solver(
        x0=z0,
        lbx=(pb.lower / ref)[:, free].ravel(),
        ubx=(pb.upper / ref)[:, free].ravel(),
        lbg=np.zeros(pb.n_anchor),
        ubg=np.zeros(pb.n_anchor),
    )
    stats = solver.stats()
    return theta_of(np.asarray(sol["x"]).ravel()), ipopt_report(sol, stats, history, t0, c0)
