"""The error model of the cross route by generalised least squares ("cross-gls").

Off the bridge the two axles' AP difference at one position holds only the analysis'
error in time; its spectrum (:func:`offbridge_spectrum`) gives each run's error
covariance ``C_e`` at that run's speed and rows, and the cross rows are whitened by
``Σ = C_e + σ² I`` with σ² by restricted maximum likelihood (:func:`_gls_cross`).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ..errors import InputError
from ..profiles import BatchProfiles
from .constants import DX_TARGET_M, NUISANCE_DEGREE
from .design import _Problem, _RunData
from .references import axle_spacing
from .regularise import _gcv, _lam_grid, _reduce, _Reduced, _solve_normal


def centro_eigh(C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.linalg.eigh`` of a symmetric matrix, in two half-size problems where it is
    centrosymmetric (``C = J C J``, J the reversal: every symmetric Toeplitz matrix).

    The cross rows' error covariance at equally spaced scans is such a matrix; in the
    basis of the even and odd vectors ``(e_i ± e_{n−1−i}) / √2`` it splits into two
    blocks, a quarter of the work (0.9 s of a 10-run batch's assessment before). The
    result is the same decomposition to round-off (eigenvalues ascending).

    Returns
    -------
    ev : ndarray (n,)
    V : ndarray (n, n)  orthonormal eigenvectors (columns)
    """
    n = len(C)
    k = n // 2
    if n < 4 or not np.array_equal(C, C[::-1, ::-1]):
        return np.linalg.eigh(C)
    r = np.sqrt(0.5)
    top, bottom = C[:k], C[::-1][:k]  # rows i and n − 1 − i
    even_rows, odd_rows = r * (top + bottom), r * (top - bottom)  # (k, n)
    even = r * (even_rows[:, :k] + even_rows[:, ::-1][:, :k])
    odd = r * (odd_rows[:, :k] - odd_rows[:, ::-1][:, :k])
    if n % 2:  # the middle scan is even
        mid = even_rows[:, k : k + 1]
        even = np.block([[even, mid], [mid.T, C[k : k + 1, k : k + 1]]])
    ev_e, W_e = np.linalg.eigh(even)
    ev_o, W_o = np.linalg.eigh(odd)
    V = np.zeros((n, n))
    ne = len(ev_e)
    V[:k, :ne], V[n - k :, :ne] = r * W_e[:k], r * W_e[:k][::-1]
    if n % 2:
        V[k, :ne] = W_e[k]
    V[:k, ne:], V[n - k :, ne:] = r * W_o, -r * W_o[::-1]
    ev = np.concatenate([ev_e, ev_o])
    order = np.argsort(ev, kind="stable")
    return ev[order], V[:, order]


def _rotate(prob: _Problem, eig) -> list:
    """Each run's rows in the eigenbasis of its error covariance: ``(Vᵀ X, Vᵀ N, Vᵀ y)``
    (dense), the part of the whitening that does not depend on σ²."""
    return [
        (V.T @ rd.X.toarray(), V.T @ rd.N, V.T @ rd.y)
        for rd, (_, V) in zip(prob.runs, eig, strict=True)
    ]


def _whiten(prob: _Problem, eig, sigma2: float, rotated=None) -> tuple[_Problem, float]:
    """Rows of each run whitened by ``Σ = C_e + σ² I`` (``C_e = V diag(ev) Vᵀ``), and
    the part of the restricted log-likelihood that depends on Σ: ``−½ Σ_r log|Σ_r|``.

    ``rotated`` (:func:`_rotate` of the same problem, to reuse over σ²) gives the same
    rows; the whitened ``X`` are then dense arrays (which :func:`_reduce` takes too).
    """
    runs, logdet = [], 0.0
    if rotated is None:
        rotated = _rotate(prob, eig)
        dense = False
    else:
        dense = True
    for (ev, _), (VX, VN, Vy) in zip(eig, rotated, strict=True):
        s = 1.0 / np.sqrt(ev + sigma2)
        X = s[:, None] * VX
        runs.append(_RunData(X if dense else sp.csr_matrix(X), s[:, None] * VN, s * Vy))
        logdet += float(np.sum(np.log(ev + sigma2)))
    return _Problem(tuple(runs), prob.P, prob.Q, prob.zero), -0.5 * logdet


def _gls_cross(prob: _Problem, eig, lam=None):
    """The cross route by generalised least squares with ``Σ = C_e + σ² I``.

    ``C_e`` is the off-bridge error covariance (known, absolute); ``σ²`` the white part
    that only the bridge rows show (vibration, model error), chosen by maximising the
    restricted likelihood over a grid (λ by GCV at each σ²).
    """
    c0 = max(float(np.mean([ev.mean() for ev, _ in eig])), 1e-30)  # C_e(0)
    best = None
    rotated = _rotate(prob, eig)
    for f in np.logspace(-4, 2, 13):
        wp, half_logdet = _whiten(prob, eig, f * c0, rotated)
        red = _reduce(wp)
        free = wp.free
        P, Q = wp.P[np.ix_(free, free)], wp.Q[np.ix_(free, free)]
        lam_f = lam if lam is not None else _gcv(red, free, P, Q, _lam_grid(red, free, P))[0]
        A, b = red.A.sum(0)[np.ix_(free, free)], red.b.sum(0)[free]
        th = _solve_normal(A, b, P, Q, lam_f)
        rss = red.yy.sum() - 2 * th @ b + th @ A @ th
        # REML: the nuisance's own determinant, −½ Σ log|N_wᵀ N_w|.
        nn = sum(np.linalg.slogdet(rd.N.T @ rd.N)[1] for rd in wp.runs if rd.N.shape[1])
        ll = half_logdet - 0.5 * rss - 0.5 * nn
        if best is None or ll > best[0]:
            best = (ll, f * c0, wp, red, lam_f)
    # Rows rescaled by σ (λ by σ²): the same minimiser, with the data in the units of
    # the unweighted problem, which the conic solver needs when C_e is tiny.
    _, sigma2, wp, red, lam_f = best
    sc = float(np.sqrt(sigma2))
    wp = _Problem(
        tuple(_RunData(sp.csr_matrix(sc * rd.X), sc * rd.N, sc * rd.y) for rd in wp.runs),
        wp.P,
        wp.Q,
        wp.zero,
    )
    red = _Reduced(red.A * sigma2, red.b * sigma2, red.yy * sigma2, red.n, red.q)
    return sigma2, wp, red, lam_f * sigma2


def offbridge_spectrum(
    profiles: BatchProfiles, bogie: int = 1, dx: float = DX_TARGET_M, degree=NUISANCE_DEGREE
) -> tuple[np.ndarray, np.ndarray]:
    """Spectrum in time of the two axles' AP difference at the same position, off the bridge.

    Off the bridge ``r_A(x) − r_B(x)`` holds no deflection and no profile: only what the
    analysis gets wrong in time between the two passages (an unmodelled common-mode
    force: with the half-car for a carriage, the carriage body's secondary-suspension
    force; the integration drift; noise). Its covariance, a function of the time lag,
    is assumed to hold on the bridge too; the cross route then weights its rows by its
    inverse (generalised least squares), which predicts that error over the bridge from
    the runs' own off-bridge records.

    Returns
    -------
    f : ndarray  frequencies, Hz
    w : ndarray  variance per frequency bin, m² (Welch PSD × Δf), pooled over runs
    """
    from scipy.signal import welch

    a, b = 2 * (bogie - 1), 2 * (bogie - 1) + 1
    d = axle_spacing(profiles.runs[0], bogie)
    speeds = np.array([r.speed_mps for r in profiles.runs])
    dt0 = dx / speeds.mean()
    series = []
    for r in profiles.runs:
        x0 = max(r.x[a].min(), r.x[b].min())
        x1 = -d - 1.0
        if x1 - x0 < 10 * d:
            continue
        xs = np.arange(x0, x1, dx)
        delta = np.interp(xs, r.x[a], r.ap_time[a]) - np.interp(xs, r.x[b], r.ap_time[b])
        ts = xs / r.speed_mps
        tu = np.arange(ts[0], ts[-1], dt0)
        du = np.interp(tu, ts, delta)
        du = du - np.polyval(np.polyfit(tu, du, degree), tu)
        series.append(du)
    if not series:
        raise InputError("too little off-bridge track for the cross route's error model")
    nseg = min(len(s) for s in series)
    psd, wts = 0.0, 0.0
    for s in series:
        f, P = welch(s, fs=1 / dt0, nperseg=nseg, window="hann", detrend="linear")
        psd, wts = psd + P * len(s), wts + len(s)
    psd = psd / wts
    return f, psd * (f[1] - f[0])
