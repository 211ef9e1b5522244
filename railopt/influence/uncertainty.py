"""Statistics over runs of the MR-IL fits: the bootstrap over runs (resampled normal
equations, same λ) and the statistics of each run's own fit."""

from __future__ import annotations

import numpy as np

from .design import _Problem
from .regularise import _Reduced, _solve_normal


def _boot_indices(n_runs, n_boot, seed):
    rng = np.random.default_rng(seed)
    return rng.integers(0, n_runs, size=(n_boot, n_runs))


def _boot_joint(red: _Reduced, prob: _Problem, lam, idx, post):
    """Bootstrap over runs of a joint fit: resampled normal equations, same λ."""
    free = prob.free
    P, Q = prob.P[np.ix_(free, free)], prob.Q[np.ix_(free, free)]
    out = []
    for sel in idx:
        cnt = np.bincount(sel, minlength=red.A.shape[0]).astype(float)
        A = np.tensordot(cnt, red.A, 1)[np.ix_(free, free)]
        b = (cnt @ red.b)[free]
        th = np.zeros(prob.p)
        th[free] = _solve_normal(A, b, P, Q, lam)
        out.append(post(th))
    return np.array(out).reshape(len(idx), 3).T


def _per_run(red: _Reduced, prob: _Problem, lam, post):
    """Statistics of each run's own fit, with λ / n_runs (the joint fit's penalty per
    unit of data)."""
    free = prob.free
    P, Q = prob.P[np.ix_(free, free)], prob.Q[np.ix_(free, free)]
    n = red.A.shape[0]
    out = []
    for i in range(n):
        th = np.zeros(prob.p)
        th[free] = _solve_normal(red.A[i][np.ix_(free, free)], red.b[i][free], P, Q, lam / n)
        out.append(post(th))
    return np.array(out).reshape(n, 3).T
