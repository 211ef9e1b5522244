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
    th = np.zeros((len(idx), prob.p))
    for j, sel in enumerate(idx):
        cnt = np.bincount(sel, minlength=red.A.shape[0]).astype(float)
        A = np.tensordot(cnt, red.A, 1)[np.ix_(free, free)]
        th[j, free] = _solve_normal(A, (cnt @ red.b)[free], P, Q, lam)
    return _stats(post, th)


def _stats(post, th):
    """``post``'s three statistics of each row of ``th``, (3, rows); the rows at once."""
    return np.array(np.broadcast_arrays(*post(th))).reshape(3, len(th))


def _per_run(red: _Reduced, prob: _Problem, lam, post):
    """Statistics of each run's own fit, with λ / n_runs (the joint fit's penalty per
    unit of data)."""
    free = prob.free
    P, Q = prob.P[np.ix_(free, free)], prob.Q[np.ix_(free, free)]
    n = red.A.shape[0]
    th = np.zeros((n, prob.p))
    for i in range(n):
        th[i, free] = _solve_normal(red.A[i][np.ix_(free, free)], red.b[i][free], P, Q, lam / n)
    return _stats(post, th)
