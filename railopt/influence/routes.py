"""Route builders: the rows of each MR-IL route as one regularised least-squares problem.

From the APs of the two axles of a bogie (Eq 13, :mod:`railopt.influence`), every route is
regularised linear least squares (a smoothness penalty, a per-run quadratic nuisance for
the drift the AP keeps, the bridge's part held to zero off the bridge):

``"raw"`` – the paper's Matrix Method (Eqs 16–17): ``W_A r_A(x) − W_B r_B(x − d) =
W_A² J⁰(x) − W_B² J⁰(x − d)`` (+ ``W_A p(x) − W_B p(x − d)``, which the paper neglects).
J⁰ is written as a bridge part held to zero at the abutments plus a track-compliance
term, constant over the bridge (the local deflection of rail, pad and ballast under the
wheel, which does not scale with the bridge's EI). The paper's indicators use the sum.

``"cross"`` – profile-free: both axles pass the same x, so ``r_A(x) − r_B(x)`` cancels the
profile exactly (and the local track compliance, which is the same for both wheels)::

    r_A(x) − r_B(x) = W_B g(x) − W_A g(x + d) + (W_A − W_B) J⁰(x),   g(x) = J¹(x, x − d)

using Betti's theorem ``J¹(x, x + d) = J¹(x + d, x) = g(x + d)``. ``g``, the cross MR-IL,
is the bridge's deflection at x under a load at x − d: it scales with 1/EI as J⁰ does.

``"profile"`` – the profile over the bridge as one more unknown shared by every run and
both axles, with a Gaussian prior whose two statistics (RMS and RMS of the second
difference) are measured on the batch-mean AP off the bridge; J⁰, the compliance and g
are fitted to the APs themselves, so the profile is told apart from the deflection only
by the spread of the runs' axle loads.

``"weights"`` (:func:`_build_weights`) – Eq 16 rows with the profile removed by the
batch mean, J⁰ told apart by the spread of the runs' axle loads; ``"cross-gls"`` – the
cross rows whitened by the off-bridge error model (:mod:`railopt.influence.gls`).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ..errors import InputError
from .constants import CROSS_MARGIN_M, MIN_LOAD_SPREAD, NUISANCE_DEGREE
from .design import (
    _bridge_basis,
    _check,
    _cross_knots,
    _knots,
    _nuisance,
    _Problem,
    _rows,
    _RunData,
    _second_difference,
    _select,
    _smoothness,
    _split_unknowns,
)
from .gls import centro_eigh


def _build_raw(refs, L, wbar, unit, split=True, degree=NUISANCE_DEGREE):
    """Eq 16–17 rows.

    ``split=True``: θ = [bridge part as B-spline coefficients, compliance]; the bridge
    part is held to zero (value and slope) at the abutments and the compliance is
    constant on 0 … L, so J⁰ = B θ_b + c. ``split=False``: θ = J⁰ free on the scans
    0 … L (the paper's K − c ordinates, smoothness penalty only).

    Returns the problem, the scan indices ``kj`` of 0 … L and the matrix ``B`` that maps
    θ to the bridge part on them (``J⁰ = B θ + χ c``).
    """
    h, c = _check(refs)
    kj = _knots(h, 0.0, L)
    nj = len(kj)
    if split:
        B, zero, P = _split_unknowns(kj, h, L)
    else:
        B = np.eye(nj)
        zero = np.zeros(nj + 1, bool)
        zero[nj] = True
        P = np.zeros((nj + 1, nj + 1))
        P[:nj, :nj] = _smoothness(nj, pad=False)
    runs = []
    for r in refs:
        k = r.k
        ib = np.arange(len(k)) - c  # index of scan k − c
        ok = ib >= 0
        rb_shift = np.full(len(k), np.nan)
        rb_shift[ok] = r.r_b[ib[ok]]
        y = (r.w_a * r.r_a - r.w_b * rb_shift) / (wbar * unit)
        xs = k * h
        m = np.isfinite(y)
        _rows(m & (xs >= 0) & (xs <= L + r.spacing_m), r.file, "raw")
        kr = k[m]
        SA = _select(kr, kj)  # J⁰ at x_k
        SB = _select(kr - c, kj)  # J⁰ at x_k − d
        XJ = (r.w_a / wbar) ** 2 * SA - (r.w_b / wbar) ** 2 * SB
        chi = np.asarray(XJ.sum(axis=1)).ravel()  # the compliance: J⁰ = b + c on 0..L
        X = sp.hstack([sp.csr_matrix(XJ @ B), sp.csr_matrix(chi[:, None])]).tocsr()
        N = _nuisance(kr * h, L, degree)
        runs.append(_RunData(X, N, y[m]))
    return _Problem(tuple(runs), P, np.zeros_like(P), zero), kj, B


def _build_weights(refs, L, wbar, unit, degree=NUISANCE_DEGREE):
    """Eq 16 rows with the profile as one unknown shared by the runs, told apart from the
    deflection by the spread of the runs' axle loads.

    ``(W_A r_A(x) − W_B r_B(x − d)) / W_A = [p(x) − ρ p(x − d)] + W_A J⁰(x) − (W_B²/W_A)
    J⁰(x − d)`` with ρ = W_B/W_A fixed by the vehicle's geometry: the bracket is the same
    for every run, so subtracting the batch mean at each scan removes it exactly and
    leaves J⁰ scaled by each run's load less the mean load. Being a same-time difference
    of two axles of one bogie, it is blind to any error common to both (the unmodelled
    body of a half-car analysis). θ and B as :func:`_build_raw` with ``split=True``.
    """
    h, c = _check(refs)
    kj = _knots(h, 0.0, L)
    B, zero, P = _split_unknowns(kj, h, L)
    a = np.array([r.w_a / wbar for r in refs])
    bw = np.array([r.w_b**2 / (r.w_a * wbar) for r in refs])
    if len(refs) < 3 or np.std(a) < MIN_LOAD_SPREAD * np.mean(a):
        raise InputError(
            f"the runs' axle loads vary by less than {100 * MIN_LOAD_SPREAD:g} %: "
            "the weights route cannot tell the profile from the deflection"
        )
    ys = []
    for r in refs:
        ib = np.arange(len(r.k)) - c
        rb_shift = np.full(len(r.k), np.nan)
        rb_shift[ib >= 0] = r.r_b[ib[ib >= 0]]
        ys.append((r.w_a * r.r_a - r.w_b * rb_shift) / (r.w_a * unit))
    ys = np.array(ys)
    m = np.all(np.isfinite(ys), axis=0)
    _rows(m & (refs[0].k * h >= 0) & (refs[0].k * h <= L + refs[0].spacing_m), "batch", "weights")
    kr = refs[0].k[m]
    yc = ys[:, m] - ys[:, m].mean(0)
    SA, SB = _select(kr, kj), _select(kr - c, kj)
    runs = []
    for i in range(len(refs)):
        XJ = (a[i] - a.mean()) * SA - (bw[i] - bw.mean()) * SB
        chi = np.asarray(XJ.sum(axis=1)).ravel()
        X = sp.hstack([sp.csr_matrix(XJ @ B), sp.csr_matrix(chi[:, None])]).tocsr()
        runs.append(_RunData(X, _nuisance(kr * h, L, degree), yc[i]))
    return _Problem(tuple(runs), P, np.zeros_like(P), zero), kj, B


def _build_cross(
    refs,
    L,
    wbar,
    unit,
    j0_known=None,
    kj=None,
    margin=CROSS_MARGIN_M,
    degree=NUISANCE_DEGREE,
    spectrum=None,
    compliance=None,
    dynamic_j0=False,
):
    """Profile-free rows ``r_A(x) − r_B(x)``; θ = g on d − m .. L + m (ends zero).

    With a track ``compliance`` (m/N, :func:`track_compliance`) and references that carry
    the dynamic loads, the axles' loads are their static loads plus their dynamic parts
    at each position, and the compliance times the two axles' dynamic-load difference is
    taken off the rows (:mod:`railopt.influence`, "Dynamic loads"); ``dynamic_j0`` adds the deck's
    deflection under the two axles' dynamic-load difference.

    With ``spectrum`` (from :func:`offbridge_spectrum`) it also returns, per run, the
    eigen-decomposition of the covariance of the off-bridge difference at that run's
    speed and rows (for :func:`_gls_cross`).
    """
    h, c = _check(refs)
    d = refs[0].spacing_m
    kg = _cross_knots(h, d, L, margin)
    if kg is None:
        raise InputError("the axle spacing leaves no cross MR-IL on this span")
    p = len(kg)
    dyn = compliance is not None and all(r.has_dynamic_loads for r in refs)
    zero = np.zeros(p, bool)
    zero[[0, p - 1]] = True
    runs, eig = [], []
    for r in refs:
        y = (r.r_a - r.r_b) / unit
        if dyn:
            y = y - compliance * (r.dq_a - r.dq_b) / unit
        if j0_known is not None and r.w_a != r.w_b:
            # (W_A − W_B) J⁰(x): static loads of a bogie's axles are equal for the
            # project's vehicles; otherwise the raw route's J⁰ stands in for it.
            y = y - (r.w_a - r.w_b) * np.interp(r.k * h, kj * h, j0_known, 0, 0) / unit
        m = np.isfinite(y)
        if dyn:
            m &= np.isfinite(r.dq_a + r.dq_b + r.dq_a_lead + r.dq_b_trail)
        _rows(m & (r.k * h >= 0) & (r.k * h <= L), r.file, "cross")
        kr = r.k[m]
        s_here, s_ahead = _select(kr, kg), _select(kr + c, kg)
        if dyn:
            q_b = sp.diags((r.w_b + r.dq_b_trail[m]) / wbar)
            q_a = sp.diags((r.w_a + r.dq_a_lead[m]) / wbar)
            X = q_b @ s_here - q_a @ s_ahead
            if dynamic_j0:
                # (ΔQ_A − ΔQ_B)(x) J⁰(x), with J⁰(x) ≈ (g(x) + g(x + d)) / 2 (a beam's
                # influence line is smooth at the load: ~17 % low at mid-span for d = L/6).
                diff = (r.dq_a[m] - r.dq_b[m]) / wbar
                X = X + sp.diags(0.5 * diff) @ (s_here + s_ahead)
        else:
            X = (r.w_b / wbar) * s_here - (r.w_a / wbar) * s_ahead
        N = _nuisance(kr * h, L, degree)
        yr = y[m]
        if spectrum is not None:
            f, w = spectrum
            lags = np.arange(kr[-1] - kr[0] + 1) * h / r.speed_mps  # s
            C = (w[None, :] * np.cos(2 * np.pi * lags[:, None] * f[None, :])).sum(1) / unit**2
            ev, V = centro_eigh(C[np.abs(kr[:, None] - kr[None, :])])
            eig.append((np.clip(ev, 0.0, None), V))
        runs.append(_RunData(X.tocsr(), N, yr))
    D = _second_difference(p)
    prob = _Problem(tuple(runs), (D.T @ D).toarray(), np.zeros((p, p)), zero)
    return (prob, kg, eig) if spectrum is not None else (prob, kg)


# --------------------------------------------------------------------------------------
# The profile route


def _profile_prior(refs, h, L):
    """RMS of the profile and of its second difference, from the batch-mean AP off the
    bridge (both axles, all runs), m."""
    stack = np.array([[r.r_a, r.r_b] for r in refs])
    with np.errstate(all="ignore"):
        mean = np.nanmean(stack, axis=(0, 1))
    xs = refs[0].k * h
    off = np.isfinite(mean) & (xs < -refs[0].spacing_m)
    seg = mean[off]
    seg = seg - np.polyval(np.polyfit(xs[off], seg, NUISANCE_DEGREE), xs[off])
    if len(seg) < 10:
        raise InputError("too little off-bridge track for the profile prior")
    return float(np.std(seg)), float(np.std(np.diff(seg, 2)))


def _build_profile(refs, L, wbar, unit, margin=CROSS_MARGIN_M, degree=NUISANCE_DEGREE):
    """APs of both axles; θ = [bridge part (B-spline), compliance, g, profile p]."""
    h, c = _check(refs)
    d = refs[0].spacing_m
    kj = _knots(h, 0.0, L)
    kg = _knots(h, d - margin, L + margin)
    kp = refs[0].k
    Bj = _bridge_basis(kj * h, L)
    nj, ng, npf = Bj.shape[1], len(kg), len(kp)
    sj, sc = slice(0, nj), slice(nj, nj + 1)
    sg, spf = slice(nj + 1, nj + 1 + ng), slice(nj + 1 + ng, nj + 1 + ng + npf)
    p = spf.stop
    zero = np.zeros(p, bool)
    zero[[0, 1, nj - 2, nj - 1, sg.start, sg.stop - 1]] = True
    runs = []
    for r in refs:
        rows_X, rows_y, rows_N = [], [], []
        for axle in (0, 1):
            rr = (r.r_a if axle == 0 else r.r_b) / unit
            m = np.isfinite(rr)
            kr = r.k[m]
            SJ = _select(kr, kj)
            wj = (r.w_a if axle == 0 else r.w_b) / wbar
            wg = (r.w_b if axle == 0 else r.w_a) / wbar
            SG = _select(kr, kg) if axle == 0 else _select(kr + c, kg)
            chi = np.asarray(SJ.sum(axis=1)).ravel()
            X = sp.hstack(
                [
                    sp.csr_matrix(wj * (SJ @ Bj)),
                    sp.csr_matrix(wj * chi[:, None]),
                    wg * SG,
                    _select(kr, kp),
                ]
            ).tocsr()
            Nn = _nuisance(kr * h, L, degree)
            Nfull = np.zeros((len(kr), 2 * Nn.shape[1]))
            Nfull[:, axle * Nn.shape[1] : (axle + 1) * Nn.shape[1]] = Nn
            rows_X.append(X)
            rows_y.append(rr[m])
            rows_N.append(Nfull)
        runs.append(_RunData(sp.vstack(rows_X).tocsr(), np.vstack(rows_N), np.concatenate(rows_y)))
    # Penalties: smoothness of the bridge part and of g (scaled by λ); the profile's
    # Gaussian prior is fixed by its off-bridge statistics relative to the data noise.
    P = np.zeros((p, p))
    P[sj, sj] = _smoothness(nj, pad=False)
    P[sg, sg] = _smoothness(ng, pad=False)
    rms, rms_d2 = _profile_prior(refs, h, L)
    sigma_e = _noise_rms(refs, unit)
    Dp = _second_difference(npf).toarray()
    Q = np.zeros((p, p))
    Q[spf, spf] = (sigma_e / (rms_d2 / unit)) ** 2 * (Dp.T @ Dp) + (
        sigma_e / (rms / unit)
    ) ** 2 * np.eye(npf)
    return _Problem(tuple(runs), P, Q, zero), kj, Bj, (sj, sc, sg, spf)


def _noise_rms(refs, unit) -> float:
    """RMS scatter of the runs' APs about the batch mean off the bridge (scaled units)."""
    stack = np.array([[r.r_a, r.r_b] for r in refs]) / unit
    xs = refs[0].k * refs[0].h
    off = xs < -refs[0].spacing_m
    with np.errstate(all="ignore"):
        dev = stack[..., off] - np.nanmean(stack[..., off], axis=0, keepdims=True)
    s = float(np.sqrt(np.nanmean(dev**2)))
    return max(s, 1e-6)
