"""CasADi callbacks of the condensed problem
(:func:`railopt.calibration.condensed.ipopt_condensed`): the objective, its exact
gradient and a Gauss-Newton Hessian from the condensed residuals of
:meth:`CalibrationProblem.residuals`, evaluated once per point.

Imported only when IPOPT runs (CasADi loads on first use).
"""

from __future__ import annotations

import time

import casadi as ca
import numpy as np


class CondensedEvaluator:
    """Residuals and their Jacobian in the scaled unknowns z, kept for the last points
    (IPOPT asks for the objective, the gradient and the Hessian at one point in turn)."""

    def __init__(self, problem, theta0: np.ndarray):
        self.pb, self.theta0 = problem, theta0
        self.free, self.ref = problem.free, problem.theta_ref
        self.n, self.nf = problem.n_runs, int(problem.free.sum())
        self.cache: dict = {}
        self.history: list = []
        self.t0 = time.perf_counter()

    def theta_of(self, z) -> np.ndarray:
        th = self.theta0.copy()
        th[:, self.free] = np.asarray(z).reshape(self.n, self.nf) * self.ref[:, self.free]
        return th

    def evaluate(self, z, need_jac: bool):
        key = (np.asarray(z).tobytes(), need_jac)
        if key not in self.cache:
            if len(self.cache) > 8:
                self.cache.clear()
            if need_jac:
                r, J = self.pb.residuals(self.theta_of(z), jacobian=True)
                self.cache[key] = (r, J * self.ref[:, self.free].ravel()[None, :])
            else:
                self.cache[key] = (self.pb.residuals(self.theta_of(z)), None)
        return self.cache[key]


class Hess(ca.Callback):
    """Gauss-Newton Hessian of the Lagrangian, ``σ_f JᵀJ`` (upper triangle)."""

    def __init__(self, ev: CondensedEvaluator, N: int, n_anchor: int):
        ca.Callback.__init__(self)
        self.ev, self.N, self.n_anchor = ev, N, n_anchor
        self.construct("gn_hess", {})

    def get_n_in(self):
        return 4

    def get_n_out(self):
        return 1

    def get_name_in(self, i):
        return ("x", "p", "lam_f", "lam_g")[i]

    def get_name_out(self, i):
        return "triu_hess_gamma_x_x"

    def get_sparsity_in(self, i):
        return [
            ca.Sparsity.dense(self.N),
            ca.Sparsity(0, 0),
            ca.Sparsity.scalar(),
            ca.Sparsity.dense(self.n_anchor),
        ][i]

    def get_sparsity_out(self, i):
        return ca.Sparsity.upper(self.N)

    def eval(self, arg):
        z = np.asarray(arg[0]).ravel()
        _, J = self.ev.evaluate(z, True)
        H = float(arg[2]) * (J.T @ J)
        return [ca.triu(ca.DM(H))]


class Grad(ca.Callback):
    """The objective and its exact gradient ``Jᵀr``."""

    def __init__(self, ev: CondensedEvaluator, N: int):
        ca.Callback.__init__(self)
        self.ev, self.N = ev, N
        self.construct("grad_f", {})

    def get_n_in(self):
        return 2

    def get_n_out(self):
        return 2

    def get_name_in(self, i):
        return ("x", "p")[i]

    def get_name_out(self, i):
        return ("f", "grad_f_x")[i]

    def get_sparsity_in(self, i):
        return [ca.Sparsity.dense(self.N), ca.Sparsity(0, 0)][i]

    def get_sparsity_out(self, i):
        return [ca.Sparsity.scalar(), ca.Sparsity.dense(self.N)][i]

    def eval(self, arg):
        z = np.asarray(arg[0]).ravel()
        r, J = self.ev.evaluate(z, True)
        return [0.5 * float(r @ r), J.T @ r]


class Obj(ca.Callback):
    """The objective ``½ rᵀr`` (its history kept), with :class:`Jac` as its Jacobian."""

    def __init__(self, ev: CondensedEvaluator, N: int):
        ca.Callback.__init__(self)
        self.ev, self.N = ev, N
        self.construct("f", {})

    def get_n_in(self):
        return 1

    def get_n_out(self):
        return 1

    def get_sparsity_in(self, i):
        return ca.Sparsity.dense(self.N)

    def get_sparsity_out(self, i):
        return ca.Sparsity.scalar()

    def eval(self, arg):
        r, _ = self.ev.evaluate(np.asarray(arg[0]).ravel(), False)
        f = 0.5 * float(r @ r)
        self.ev.history.append((time.perf_counter() - self.ev.t0, f))
        return [f]

    def has_jacobian(self):
        return True

    def get_jacobian(self, name, inames, onames, opts):
        self._jac = Jac(name, opts, self.ev, self.N)
        return self._jac


class Jac(ca.Callback):
    """The objective's gradient as a row, for CasADi's Jacobian of :class:`Obj`."""

    def __init__(self, name, opts, ev: CondensedEvaluator, N: int):
        ca.Callback.__init__(self)
        self.ev, self.N = ev, N
        self.construct(name, opts)

    def get_n_in(self):
        return 2

    def get_n_out(self):
        return 1

    def get_sparsity_in(self, i):
        return [ca.Sparsity.dense(self.N), ca.Sparsity.scalar()][i]

    def get_sparsity_out(self, i):
        return ca.Sparsity.dense(1, self.N)

    def eval(self, arg):
        r, J = self.ev.evaluate(np.asarray(arg[0]).ravel(), True)
        return [ca.DM(J.T @ r).T]
