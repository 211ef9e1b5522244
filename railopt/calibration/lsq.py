"""``scipy.optimize.least_squares`` without the Jacobian it takes where it stops.

scipy's trust-region solvers take the Jacobian at every accepted point, then test the
reduction of the step that got there against ``ftol``: the Jacobian at the last point,
where that test stops them, only serves ``result.jac``. When each Jacobian is forward
differences of an expensive residual (the globals' fit rebuilds every run's problem per
global, the refinement inverts every run per property), that last one is a sixth of
the fit (docs/network.md, "Cost of a batch"). :func:`least_squares` keeps the previous
Jacobian for a step that lowered the cost by less than ``ftol`` of it: scipy stops
there, or (had the step's predicted reduction been far off) goes on from a Jacobian a
step of that size old, as a quasi-Newton method would.
"""

from __future__ import annotations

import numpy as np
from scipy import optimize


class _SparedJacobian:
    """``fun`` and ``jac`` for scipy that remember each point's cost and skip the
    Jacobian after a step of too little reduction (module doc)."""

    def __init__(self, fun, jac, ftol: float | None):
        self._fun, self._jac, self.ftol = fun, jac, ftol
        self.costs: dict = {}
        self.last = None  # (cost at the last Jacobian's point or the step since, J)
        self.spared = 0

    def fun(self, x):
        r = np.asarray(self._fun(x), dtype=float)
        self.costs[np.asarray(x, dtype=float).tobytes()] = 0.5 * float(r @ r)
        return r

    def jac(self, x, *_):
        cost = self.costs.get(np.asarray(x, dtype=float).tobytes())
        if self.ftol is not None and self.last is not None and cost is not None:
            before, J = self.last
            if before - cost < self.ftol * before:  # scipy's ftol test of this step
                self.last = (cost, J)
                self.spared += 1
                return J
        J = self._jac(x)
        self.last = (cost if cost is not None else np.inf, J)
        return J


def least_squares(fun, x0, jac, ftol: float | None, **options) -> optimize.OptimizeResult:
    """:func:`scipy.optimize.least_squares` with the last Jacobian spared (module doc).

    Parameters
    ----------
    fun, x0 : as scipy's
    jac : callable
        ``jac(x)``, the Jacobian of ``fun`` at ``x`` (a callable: the point of this
        function is to skip calls of it).
    ftol : float or None
        scipy's ``ftol``, also the reduction below which the Jacobian is kept (None:
        scipy's test off, every Jacobian taken).
    **options
        Passed on to scipy (``bounds``, ``x_scale``, ``xtol``, ...).

    Returns
    -------
    scipy.optimize.OptimizeResult
        scipy's, with ``njev_spared``: the Jacobians not taken.
    """
    spared = _SparedJacobian(fun, jac, ftol)
    res = optimize.least_squares(spared.fun, x0, jac=spared.jac, ftol=ftol, **options)
    res.njev_spared = spared.spared
    return res


def forward_difference(fun, rel_step: float):
    """``jac(x)`` by forward differences of ``fun`` with scipy's relative steps
    (``least_squares(..., diff_step=rel_step)``: ``rel_step · |x|``, signed as x, and
    where that is 0, √ε · max(1, |x|)), so that a fit moved onto :func:`least_squares`
    takes the steps it took before."""

    def jac(x):
        x = np.asarray(x, dtype=float)
        sign = np.where(x >= 0, 1.0, -1.0)
        h = rel_step * sign * np.abs(x)
        fallback = np.sqrt(np.finfo(float).eps) * sign * np.maximum(1.0, np.abs(x))
        h = np.where((x + h) - x == 0, fallback, h)
        return optimize.approx_fprime(x, fun, h)

    return jac
