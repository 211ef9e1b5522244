"""Finite-element building blocks: Euler–Bernoulli beams, springs, masses, banded solves.

Vertical displacements are positive downward and beam rotations are the slope of that
displacement, ``θ = dw/dx``. Every structure is assembled into sparse ``M``, ``C``, ``K``
whose DOFs are numbered by their position along the track, so that the matrices are
narrowly banded and a banded Cholesky factor solves them in O(n).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.linalg import cholesky_banded
from scipy.linalg.lapack import dpbtrs

#: Index that stands for "fixed to the ground" (the DOF does not exist).
GROUND = -1


def hermite(xi, le):
    """Cubic Hermite shape functions of a beam element and their x-derivatives.

    Parameters
    ----------
    xi : ndarray
        Local coordinate in [0, 1].
    le : float or ndarray
        Element length, m.

    Returns
    -------
    N, dN, d2N : ndarray (..., 4)
        Values, first (1/m) and second (1/m²) derivatives for the DOFs (w1, θ1, w2, θ2).
    """
    xi = np.asarray(xi, dtype=float)
    le = np.broadcast_to(np.asarray(le, dtype=float), xi.shape)
    x2, x3 = xi * xi, xi * xi * xi
    N = np.stack(
        [1 - 3 * x2 + 2 * x3, le * (xi - 2 * x2 + x3), 3 * x2 - 2 * x3, le * (x3 - x2)], -1
    )
    dN = np.stack(
        [(-6 * xi + 6 * x2) / le, 1 - 4 * xi + 3 * x2, (6 * xi - 6 * x2) / le, 3 * x2 - 2 * xi], -1
    )
    d2N = np.stack(
        [(12 * xi - 6) / le**2, (6 * xi - 4) / le, (6 - 12 * xi) / le**2, (6 * xi - 2) / le], -1
    )
    return N, dN, d2N


def beam_matrices(le, EI, m):
    """Stiffness and consistent mass of Euler–Bernoulli elements, shape (n, 4, 4)."""
    le, EI, m = np.broadcast_arrays(
        np.atleast_1d(np.asarray(le, float)), np.asarray(EI, float), np.asarray(m, float)
    )
    l = le[:, None, None]
    k = np.array([[12, 6, -12, 6], [6, 4, -6, 2], [-12, -6, 12, -6], [6, 2, -6, 4.0]])
    mm = np.array([[156, 22, 54, -13], [22, 4, 13, -3], [54, 13, 156, -22], [-13, -3, -22, 4.0]])
    # Powers of the element length that go with (w, θ) pairs: θ entries carry one l each.
    p = np.array([0, 1, 0, 1])
    lp = l ** (p[:, None] + p[None, :])
    Ke = EI[:, None, None] / l**3 * k * lp
    Me = m[:, None, None] * l / 420 * mm * lp
    return Ke, Me


@dataclass(frozen=True, eq=False)
class BeamLine:
    """A beam of uniform elements along x, on which loads and contacts are placed.

    Attributes
    ----------
    x0 : float
        Position of the first node, m.
    le : float
        Element length, m.
    dofs : ndarray (n_nodes, 2) of int
        Global indices of (w, θ) at each node, :data:`GROUND` if fixed.
    """

    x0: float
    le: float
    dofs: np.ndarray

    @property
    def n_el(self) -> int:
        return len(self.dofs) - 1

    @property
    def x_end(self) -> float:
        return self.x0 + self.n_el * self.le

    def shape(self, x):
        """Shape vectors of points ``x`` on the beam.

        Points off the beam (or on grounded DOFs) get zero weights, i.e. they stand on
        rigid ground.

        Returns
        -------
        idx : ndarray (..., 4) of int
            Global DOF indices (:data:`GROUND` where there is none).
        N, dN, d2N : ndarray (..., 4)
            Weights and their first and second x-derivatives.
        """
        x = np.asarray(x, dtype=float)
        s = (x - self.x0) / self.le
        on = (s >= 0) & (s <= self.n_el)
        e = np.clip(np.floor(s).astype(int), 0, self.n_el - 1)
        xi = np.clip(s - e, 0.0, 1.0)
        N, dN, d2N = hermite(xi, self.le)
        idx = np.concatenate([self.dofs[e], self.dofs[e + 1]], axis=-1)
        off = (~on)[..., None] | (idx == GROUND)
        idx = np.where(off, GROUND, idx)
        return idx, np.where(off, 0.0, N), np.where(off, 0.0, dN), np.where(off, 0.0, d2N)


class Assembler:
    """Collects DOFs, beam elements, springs, dampers and masses into sparse matrices."""

    def __init__(self) -> None:
        self._x: list[np.ndarray] = []
        self.n = 0
        self._entries = {"K": [], "C": [], "M": []}

    def new_dofs(self, x) -> np.ndarray:
        """Create one DOF per position in ``x`` (m, used only to order the DOFs)."""
        x = np.atleast_1d(np.asarray(x, dtype=float))
        idx = np.arange(self.n, self.n + len(x))
        self._x.append(x)
        self.n += len(x)
        return idx

    def _add(self, which: str, idx: np.ndarray, blocks: np.ndarray) -> None:
        p = idx.shape[-1]
        rows = np.repeat(idx[:, :, None], p, axis=2)
        cols = np.repeat(idx[:, None, :], p, axis=1)
        blocks = np.broadcast_to(blocks, rows.shape)
        keep = (rows != GROUND) & (cols != GROUND) & (blocks != 0)
        self._entries[which].append((rows[keep], cols[keep], blocks[keep]))

    def add_beam(self, idx, le, EI, m, alpha=0.0, beta=0.0) -> None:
        """Beam elements with DOFs ``idx`` (n, 4); Rayleigh damping ``alpha M + beta K``."""
        idx = np.asarray(idx)
        Ke, Me = beam_matrices(le, EI, m)
        self._add("K", idx, Ke)
        self._add("M", idx, Me)
        if alpha or beta:
            self._add("C", idx, alpha * Me + beta * Ke)

    def add_beam_damping(self, idx, le, EI, m, alpha, beta) -> None:
        """Only the Rayleigh damping ``alpha M + beta K`` of beam elements (no mass, no K)."""
        Ke, Me = beam_matrices(le, EI, m)
        self._add("C", np.asarray(idx), alpha * Me + beta * Ke)

    def add_link(self, idx_a, w_a, idx_b, w_b, k, c) -> None:
        """Springs ``k`` (N/m) and dampers ``c`` (N s/m) between two sets of points.

        A point is a weighted sum of DOFs (``idx`` (n, p), weights (n, p)); a point with
        no DOFs is the ground. Each link resists ``w_a·q_a − w_b·q_b``.
        """
        idx = np.concatenate([np.atleast_2d(idx_a), np.atleast_2d(idx_b)], axis=1)
        w = np.concatenate([np.atleast_2d(w_a), -np.atleast_2d(w_b)], axis=1)
        # Drop round-off weights (a point at a node): they would only widen the band.
        w = np.where((idx == GROUND) | (np.abs(w) < 1e-12), 0.0, w)
        outer = w[:, :, None] * w[:, None, :]
        n = len(idx)
        k = np.broadcast_to(np.asarray(k, dtype=float), (n,))
        c = np.broadcast_to(np.asarray(c, dtype=float), (n,))
        self._add("K", idx, k[:, None, None] * outer)
        self._add("C", idx, c[:, None, None] * outer)

    def add_mass(self, idx, m) -> None:
        idx = np.atleast_1d(idx)
        m = np.broadcast_to(np.asarray(m, dtype=float), idx.shape)
        self._add("M", idx[:, None], m[:, None, None])

    def finish(self):
        """Sparse ``M, C, K`` (CSR) in x-order, ``perm`` (old → new index) and the sorted
        DOF positions (m)."""
        x = np.concatenate(self._x) if self._x else np.zeros(0)
        order = np.argsort(x, kind="stable")
        perm = np.empty(self.n, dtype=int)
        perm[order] = np.arange(self.n)
        out = []
        for which in ("M", "C", "K"):
            parts = self._entries[which]
            if parts:
                r = np.concatenate([p[0] for p in parts])
                c = np.concatenate([p[1] for p in parts])
                v = np.concatenate([p[2] for p in parts])
            else:
                r = c = np.zeros(0, dtype=int)
                v = np.zeros(0)
            A = sp.coo_matrix((v, (perm[r], perm[c])), shape=(self.n, self.n)).tocsr()
            A.sum_duplicates()
            out.append(A)
        return out[0], out[1], out[2], perm, x[order]


def remap(idx, perm):
    """Apply a DOF permutation to an index array that may hold :data:`GROUND`."""
    idx = np.asarray(idx)
    return np.where(idx == GROUND, GROUND, perm[np.where(idx == GROUND, 0, idx)])


class BandedSPD:
    """Banded Cholesky factor of a sparse symmetric positive definite matrix."""

    def __init__(self, A) -> None:
        A = sp.csr_matrix(A)
        coo = A.tocoo()
        upper = coo.col >= coo.row
        r, c, v = coo.row[upper], coo.col[upper], coo.data[upper]
        self.n = A.shape[0]
        self.kd = int(np.max(c - r)) if len(r) else 0
        ab = np.zeros((self.kd + 1, self.n))
        np.add.at(ab, (self.kd + r - c, c), v)
        self.cb = np.asfortranarray(cholesky_banded(ab, lower=False))

    def solve(self, b):
        """``A⁻¹ b`` for a vector (n,) or matrix (n, k)."""
        b = np.asarray(b, dtype=float)
        x, info = dpbtrs(self.cb, b if b.ndim == 2 else b[:, None])
        if info != 0:  # pragma: no cover - LAPACK argument error
            raise RuntimeError(f"dpbtrs failed (info={info})")
        return x if b.ndim == 2 else x[:, 0]
