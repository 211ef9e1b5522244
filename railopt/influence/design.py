"""The rows of the MR-IL least-squares problems: their containers, the scan knots of the
unknowns, the selection of an unknown at a scan, the cubic-spline basis of the bridge part
of J⁰, the smoothness penalties and the per-run nuisance polynomials.

Generic regularised least squares: shared unknowns θ, per-run nuisance β_r, rows
``y ≈ X θ + N β`` per run (:class:`_RunData`), gathered in a :class:`_Problem` with its
penalties; :mod:`railopt.influence.regularise` solves it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..errors import InputError
from .constants import BRIDGE_SEGMENTS, CROSS_MARGIN_M, NUISANCE_DEGREE


@dataclass(frozen=True, eq=False)
class _RunData:
    """One run's rows: ``y ≈ X θ + N β``."""

    X: sp.csr_matrix
    N: np.ndarray
    y: np.ndarray


@dataclass(frozen=True, eq=False)
class _Problem:
    """Shared unknowns θ of size p, with a smoothness penalty P (scaled by λ), a fixed
    prior Q, and entries of θ held to zero (``zero``)."""

    runs: tuple[_RunData, ...]
    P: np.ndarray
    Q: np.ndarray
    zero: np.ndarray  # bool (p,)

    @property
    def p(self) -> int:
        return self.P.shape[0]

    @property
    def free(self) -> np.ndarray:
        return ~self.zero


def _second_difference(m: int) -> sp.csr_matrix:
    """(m−2, m) second-difference operator."""
    if m < 3:
        return sp.csr_matrix((0, m))
    return sp.diags([1.0, -2.0, 1.0], [0, 1, 2], shape=(m - 2, m)).tocsr()


def _smoothness(m: int, pad: bool) -> np.ndarray:
    """DᵀD of second differences; with ``pad`` the line continues as zero beyond its
    ends, so the penalty also asks for zero slope there (a deflection line under a load
    at a rigid support has zero slope: ``J⁰′(0) = 2 ∂G/∂x(0, 0) = 0``)."""
    D = _second_difference(m + 4 if pad else m)
    if pad:
        D = D[:, 2:-2]
    return (D.T @ D).toarray()


def _nuisance(x: np.ndarray, scale: float, degree: int = NUISANCE_DEGREE) -> np.ndarray:
    """Polynomial columns in x (scaled) for one run's drift and offset."""
    s = x / scale
    return np.vander(s, degree + 1, increasing=True)


# --------------------------------------------------------------------------------------
# The blocks of the unknowns


def _knots(h, lo, hi):
    return np.arange(int(np.ceil(lo / h - 1e-9)), int(np.floor(hi / h + 1e-9)) + 1)


def _cross_knots(h, d, L, margin=CROSS_MARGIN_M):
    """Scan knots of the cross MR-IL g on d − margin .. L + margin, or None where the
    axles are never both near the deck (fewer than 5 knots: no cross line exists)."""
    kg = _knots(h, d - margin, L + margin)
    return kg if len(kg) >= 5 else None


def _select(k_rows: np.ndarray, knots: np.ndarray) -> sp.csr_matrix:
    """S with S[i, j] = 1 where scan ``k_rows[i]`` is knot ``knots[j]``."""
    pos = k_rows - knots[0]
    ok = (pos >= 0) & (pos < len(knots))
    rows = np.flatnonzero(ok)
    return sp.csr_matrix((np.ones(len(rows)), (rows, pos[ok])), shape=(len(k_rows), len(knots)))


def _check(refs):
    if not refs:
        raise InputError("the batch has no runs")
    h, c = refs[0].h, refs[0].c
    for r in refs:
        if r.h != h or r.c != c or not np.array_equal(r.k, refs[0].k):
            raise InputError(f"{r.file}: moving-reference grid differs from the batch's")
    return h, c


def _rows(mask, file, what):
    if mask.sum() < 10:
        raise InputError(f"{file}: too few samples over the bridge for the {what} MR-IL")
    return mask


def _bridge_basis(x: np.ndarray, L: float, n_seg: int = BRIDGE_SEGMENTS) -> np.ndarray:
    """Cubic B-splines on ``n_seg`` uniform segments of 0 … L, evaluated at ``x``.

    The first and last two coefficients set the value and the slope at the abutments.
    """
    from scipy.interpolate import BSpline

    t = np.concatenate([[0.0] * 3, np.linspace(0.0, L, n_seg + 1), [L] * 3])
    xc = np.clip(x, 0.0, L)
    return BSpline.design_matrix(xc, t, 3).toarray()


def _split_unknowns(kj, h, L):
    """θ = [bridge part (B-spline on the scans ``kj``), compliance]: the basis ``B``, the
    entries held to zero (value and slope of the bridge part at the abutments) and the
    smoothness penalty on the bridge part."""
    B = _bridge_basis(kj * h, L)
    nb = B.shape[1]
    zero = np.zeros(nb + 1, bool)
    zero[[0, 1, nb - 2, nb - 1]] = True
    P = np.zeros((nb + 1, nb + 1))
    P[:nb, :nb] = _smoothness(nb, pad=False)
    return B, zero, P
