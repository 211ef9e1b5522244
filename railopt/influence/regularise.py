"""Regularised linear least squares of the MR-IL problems.

The per-run nuisance eliminated from the normal equations (:func:`_reduce`), the
regularisation weight λ chosen by generalised cross-validation over a grid (:func:`_gcv`,
:func:`_lam_grid`), and the joint solve, by the normal equations (:func:`_solve_normal`) or
written in cvxpy and solved by Clarabel (:func:`_solve_cvxpy`); :func:`_fit` does all
three.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..errors import InputError, SolverError
from .design import _Problem, _RunData


@dataclass(frozen=True, eq=False)
class _Reduced:
    """Per-run normal equations with the nuisance eliminated (all p unknowns)."""

    A: np.ndarray  # (n_runs, m, m)
    b: np.ndarray  # (n_runs, m)
    yy: np.ndarray  # (n_runs,) ‖(I − Π_N) y‖²
    n: np.ndarray  # rows per run
    q: np.ndarray  # nuisance unknowns per run


def _reduce(prob: _Problem, per_run: bool = True) -> _Reduced:
    """Eliminate each run's nuisance: ``Ã = Xᵀ(I − Π_N)X``, ``b̃ = Xᵀ(I − Π_N)y``.

    With ``per_run=False`` only the sums are kept (one "run"): no bootstrap then.
    """
    A, b, yy, n, q = [], [], [], [], []
    for rd in prob.runs:
        X = rd.X.toarray() if sp.issparse(rd.X) else np.asarray(rd.X)
        N = rd.N
        if N.shape[1]:
            Qn, _ = np.linalg.qr(N)
            Xr = X - Qn @ (Qn.T @ X)
            yr = rd.y - Qn @ (Qn.T @ rd.y)
        else:
            Xr, yr = X, rd.y
        A.append(Xr.T @ Xr)
        b.append(Xr.T @ yr)
        yy.append(yr @ yr)
        n.append(len(rd.y))
        q.append(N.shape[1])
        if not per_run and len(A) == 2:
            A, b = [A[0] + A[1]], [b[0] + b[1]]
            yy, n, q = [yy[0] + yy[1]], [n[0] + n[1]], [q[0] + q[1]]
    return _Reduced(np.array(A), np.array(b), np.array(yy), np.array(n), np.array(q))


def _merge_runs(red: _Reduced, n_runs: int) -> _Reduced:
    """Sum the entries ``i, i + n_runs, i + 2 n_runs, …`` (one run's bogies) of a
    per-passage reduction into one entry per run."""
    k = red.A.shape[0]
    if k == n_runs or k % n_runs:
        return red
    g = k // n_runs

    def s(a):
        return a.reshape((g, n_runs) + a.shape[1:]).sum(0)

    return _Reduced(s(red.A), s(red.b), s(red.yy), s(red.n), s(red.q))


def _solve_normal(A, b, P, Q, lam):
    """θ of ``(A + λP + Q) θ = b`` (the normal equations of the penalised problem)."""
    from scipy.linalg import LinAlgError, cho_factor, cho_solve

    M = A + lam * P + Q
    try:
        return cho_solve(cho_factor(M, check_finite=False), b, check_finite=False)
    except LinAlgError:
        return np.linalg.lstsq(M, b, rcond=None)[0]


def _gcv(red: _Reduced, free, P, Q, lams) -> tuple[float, np.ndarray]:
    """Generalised cross-validation: λ minimising ``n RSS(λ) / (n − tr H(λ))²``.

    ``tr H`` counts the nuisance unknowns plus ``tr((Ã + λP + Q)⁻¹ Ã)``; the fixed prior
    Q is part of the smoother. One generalised eigen-decomposition of (P, Ã + Q) gives
    every λ at O(m²): with ``Tᵀ(Ã + Q)T = I`` and ``TᵀPT = diag(s)``,
    ``(Ã + λP + Q)⁻¹ = T diag(1/(1 + λs)) Tᵀ``.
    """
    A, b = red.A.sum(0)[np.ix_(free, free)], red.b.sum(0)[free]
    yy, n, q = red.yy.sum(), red.n.sum(), red.q.sum()
    S = A + Q
    m = len(b)
    S = S + np.eye(m) * (1e-12 * max(np.trace(S), 1e-300) / m)
    Lc = np.linalg.cholesky(S)
    Li = np.linalg.solve(Lc, np.eye(m))
    s, U = np.linalg.eigh(Li @ P @ Li.T)
    s = np.clip(s, 0.0, None)
    T = Li.T @ U
    C = T.T @ A @ T
    z = T.T @ b
    cd = np.diag(C)
    scores = np.full(len(lams), np.inf)
    for i, lam in enumerate(lams):
        f = 1.0 / (1.0 + lam * s)
        w = z * f
        rss = yy - 2 * (z @ w) + w @ C @ w
        dof = n - q - np.sum(cd * f)
        if dof > 0:
            scores[i] = n * max(rss, 0.0) / dof**2
    return float(lams[int(np.argmin(scores))]), scores


def _lam_grid(red: _Reduced, free, P) -> np.ndarray:
    """Candidate λ around the scale at which the penalty matches the data term."""
    A = red.A.sum(0)[np.ix_(free, free)]
    scale = np.trace(A) / max(np.trace(P), 1e-300)
    return scale * np.logspace(-9, 3, 49)


def _compress(rd: _RunData) -> _RunData:
    """The same misfit in p + q rows: ``‖[X N][θ; β] − y‖² = ‖R[θ; β] − Qᵀy‖² + const``."""
    p = rd.X.shape[1]
    XN = np.hstack([rd.X.toarray(), rd.N])
    if XN.shape[0] <= XN.shape[1]:
        return rd
    Qm, R = np.linalg.qr(XN)
    return _RunData(sp.csr_matrix(R[:, :p]), R[:, p:], Qm.T @ rd.y)


def _solve_cvxpy(
    prob: _Problem, lam: float, red: _Reduced | None = None, compress: str = "normal"
) -> tuple[np.ndarray, float]:
    """The joint problem in cvxpy, solved by Clarabel: θ and the solve's wall time (s).

    ``min Σ_r ‖X_r θ + N_r β_r − y_r‖² + λ θᵀPθ + θᵀQθ  s.t.  θ[zero] = 0``.

    ``compress`` gives the data term to cvxpy in one of three equal forms (equal up to a
    constant, so with the same minimiser): ``"none"`` every row with the nuisance β_r
    as variables; ``"qr"`` each run's rows reduced by QR to p + q rows, β_r still
    variables; ``"normal"`` (default, fastest) the nuisance profiled out and the data
    term ``θᵀÃθ − 2b̃ᵀθ`` written as ``‖Rθ − z‖²`` with ``RᵀR = Ã``, ``Rᵀz = b̃``.
    """
    import cvxpy as cp

    p = prob.p
    theta = cp.Variable(p)
    if compress == "normal":
        red = red or _reduce(prob)
        A, b = red.A.sum(0), red.b.sum(0)
        w, V = np.linalg.eigh(0.5 * (A + A.T))
        keep = w > w.max() * 1e-13
        R = (V[:, keep] * np.sqrt(w[keep])).T
        z = (V[:, keep].T @ b) / np.sqrt(w[keep])
        data = cp.sum_squares(R @ theta - z)
    elif compress in ("qr", "none"):
        runs = [_compress(rd) for rd in prob.runs] if compress == "qr" else list(prob.runs)
        betas = [cp.Variable(rd.N.shape[1]) for rd in runs if rd.N.shape[1]]
        X = sp.vstack([rd.X for rd in runs]).tocsr()
        y = np.concatenate([rd.y for rd in runs])
        resid = X @ theta - y
        if betas:
            N = sp.block_diag([sp.csr_matrix(rd.N) for rd in runs]).tocsr()
            resid = resid + N @ cp.hstack(betas)
        data = cp.sum_squares(resid)
    else:
        raise InputError(f"unknown compression {compress!r}")
    RP = _sqrt_psd(lam * prob.P + prob.Q)
    obj = data + cp.sum_squares(RP @ theta) if RP.shape[0] else data
    cons = [theta[np.flatnonzero(prob.zero)] == 0] if prob.zero.any() else []
    pr = cp.Problem(cp.Minimize(obj), cons)
    t0 = time.perf_counter()
    try:
        pr.solve(solver=cp.CLARABEL)
    except cp.error.SolverError as exc:
        raise SolverError(f"Clarabel failed on the MR-IL problem: {exc}") from None
    secs = time.perf_counter() - t0
    if pr.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
        raise SolverError(f"Clarabel did not solve the MR-IL problem: status {pr.status}")
    return np.asarray(theta.value, dtype=float), secs


def _sqrt_psd(M: np.ndarray) -> sp.csr_matrix:
    """A matrix R with RᵀR = M for symmetric positive semi-definite M."""
    w, V = np.linalg.eigh(0.5 * (M + M.T))
    keep = w > w.max() * 1e-14 if w.max() > 0 else np.zeros_like(w, bool)
    R = (V[:, keep] * np.sqrt(w[keep])).T
    return sp.csr_matrix(R)


def _fit(prob: _Problem, lam=None, solver="clarabel", compress="normal", red=None):
    """Reduced normal equations, λ (GCV unless given) and the joint solution θ."""
    red = red if red is not None else _reduce(prob, per_run=prob.p <= 1000)
    free = prob.free
    P, Q = prob.P[np.ix_(free, free)], prob.Q[np.ix_(free, free)]
    if lam is None:
        lam, _ = _gcv(red, free, P, Q, _lam_grid(red, free, P))
    secs = 0.0
    if solver == "clarabel":
        theta, secs = _solve_cvxpy(prob, lam, red, compress)
    elif solver == "numpy":
        theta = np.zeros(prob.p)
        A, b = red.A.sum(0)[np.ix_(free, free)], red.b.sum(0)[free]
        theta[free] = _solve_normal(A, b, P, Q, lam)
    else:
        raise InputError(f"unknown MR-IL solver {solver!r} (use clarabel or numpy)")
    return red, lam, theta, secs
