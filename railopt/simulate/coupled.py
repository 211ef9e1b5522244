"""Vehicle–track–bridge interaction solved by Newmark-β (average acceleration).

Subsystems (all vertical displacements positive downward, absolute, gravity included):

- structure ``M_T q̈ + C_T q̇ + K_T q = Σ_j N_j(x_j) P_j`` (``bridge.Structure``);
- vehicle ``y = (u, z)``: the sprung DOFs ``u`` of :mod:`railopt.vehicles` and one
  wheelset displacement ``z_j`` per axle, ``M_V ÿ + C_V ẏ + K_V y = W − E P`` with the
  primary suspension between each wheelset and its bogie and ``W`` the weights;
- contact: the wheels stay on the rail, ``z_j = N_j(x_j)ᵀ q + r(x_j)`` with ``N_j`` the
  Hermite shape vector of the rail at the contact point and ``r`` the unloaded profile.
  ``P_j`` is the wheel–rail contact force (positive pressing the rail down).

The wheelsets are not integrated as DOFs of their own: their displacement, velocity
and acceleration follow from the rail's Newmark state through the contact constraint
(``ż = Nᵀq̇ + v N'ᵀq + v r'``, ``z̈ = Nᵀq̈ + 2v N'ᵀq̇ + v² N''ᵀq + v² r''``), which keeps
the moving constraint stable (a wheel DOF with its own Newmark history, tied to a moving
point, is not). Each step solves the constant, pre-factorised (banded Cholesky)
effective matrix ``K̂ = K + a0 M + a1 C`` once, in trapezoidal form, and the contact
forces from a small Schur complement, one row per axle: only the contact shape vectors
change, and the rows of ``K̂⁻¹`` at the rail DOFs are computed once. Only a window of
track around the vehicle (10 m beyond the end axles, the whole bridge while near it) is
integrated; the rest is held, where the track's response has died out.

A run starts in static equilibrium (vehicle and structure under the vehicle's weight)
with the vehicle already at speed: sprung DOFs and structure at rest, wheel velocities
and all initial accelerations consistent with the contact constraint.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.linalg.lapack import dgesv, dpbtrs
from scipy.sparse.linalg import splu

from ..newmark import Newmark
from ..vehicles import G, LinearVehicle
from .bridge import Structure
from .fe import GROUND, BandedSPD
from .irregularity import Profile


@dataclass(frozen=True, eq=False)
class Window:
    """The structure's DOFs ``lo:hi`` (a stretch of track), factorised for one time step.

    DOFs outside a window are held at their displacement, at rest: the window spans the
    vehicle with ``pad`` metres of track on either side, beyond which the response of the
    track to the moving loads has died out (it decays like e^(−β x), β ≈ 1/m). Local
    arrays have one more "dummy" entry, index ``n``, that grounded contacts point to.
    """

    lo: int
    hi: int
    cb: np.ndarray  # banded Cholesky factor of K̂[lo:hi, lo:hi] (LAPACK upper form)
    H: sp.csr_matrix  # trapezoidal history operator on (q, q̇) of the window, padded
    K_out: sp.csr_matrix  # −2 K[lo:hi, outside]: the pull of the held DOFs
    ZT: np.ndarray  # rows of K̂_ww⁻¹ at the window's contact DOFs, padded
    colmap: np.ndarray  # local DOF → row of ZT (dummy → the zero row)

    @property
    def n(self) -> int:
        return self.hi - self.lo


class StructureSolver:
    """A structure prepared for Newmark-β (average acceleration) with time step ``dt``.

    Parameters
    ----------
    structure : Structure
    dt : float
        Integration time step, s.
    pad : float
        Track kept on either side of the vehicle, m.
    shift : float
        The windows' stations are this far apart, m (a window spans the vehicle, twice
        ``pad`` and ``shift``). A structure shorter than two windows is one window.
    """

    def __init__(self, structure: Structure, dt: float, pad: float = 10.0, shift: float = 10.0):
        self.structure = structure
        self.dt = dt
        self.a = Newmark(dt).a
        self.n = structure.n
        self.pad, self.shift = pad, shift
        a0, a1 = self.a[0], self.a[1]
        self._Kh = (structure.K + a0 * structure.M + a1 * structure.C).tocsr()
        self._A = (a0 * structure.M + a1 * structure.C - structure.K).tocsr()
        self._M2 = (self.a[2] * structure.M).tocsr()
        dofs = structure.contact.dofs
        self._contact = np.unique(dofs[dofs != GROUND])
        self._windows: dict = {}
        self._static = None
        self._mass = None

    def window(self, lo: int, hi: int) -> Window:
        """The (cached) window of DOFs ``lo:hi``."""
        key = (lo, hi)
        if key not in self._windows:
            self._windows[key] = self._make_window(lo, hi)
        return self._windows[key]

    def _make_window(self, lo: int, hi: int) -> Window:
        w = slice(lo, hi)
        nw = hi - lo
        factor = BandedSPD(self._Kh[w, w])
        K_out = -2 * sp.csr_matrix(self.structure.K[w, :])
        K_out.data[(K_out.indices >= lo) & (K_out.indices < hi)] = 0.0
        K_out.eliminate_zeros()
        cdofs = self._contact[(self._contact >= lo) & (self._contact < hi)] - lo
        colmap = np.full(nw + 1, len(cdofs))
        colmap[cdofs] = np.arange(len(cdofs))
        E = np.zeros((nw, len(cdofs)))
        E[cdofs, np.arange(len(cdofs))] = 1.0
        ZT = np.zeros((len(cdofs) + 1, nw + 1))
        ZT[: len(cdofs), :nw] = factor.solve(E).T
        H = sp.hstack([_padded(self._A[w, w]), _padded(self._M2[w, w])]).tocsr()
        return Window(lo, hi, factor.cb, H, K_out, ZT, colmap)

    def windows_for(self, x_rear, x_front):
        """Window DOF ranges ``(lo, hi)`` for vehicle positions (arrays, m)."""
        x = self.structure.dof_x
        length = float(np.max(x_front - x_rear))
        span = length + 2 * self.pad + self.shift
        if x[-1] - x[0] <= 2 * span:
            return np.zeros(len(x_rear), int), np.full(len(x_rear), self.n)
        j = np.floor((x_rear - self.pad - x[0]) / self.shift)
        start = x[0] + self.shift * np.clip(j, 0, None)
        end = start + span
        deck = self.structure.deck
        if deck is not None:
            # Never cut through the bridge: its deck keeps vibrating after the vehicle
            # has passed and carries the loads far along it.
            b0, b1 = deck.x0 - self.pad, deck.x_end + self.pad
            near = (end >= b0) & (start <= b1)
            start = np.where(near, np.minimum(start, b0), start)
            end = np.where(near, np.maximum(end, b1), end)
        lo = np.searchsorted(x, start, "left")
        hi = np.searchsorted(x, end, "right")
        return lo, hi

    @property
    def static_lu(self):
        if self._static is None:
            self._static = splu(sp.csc_matrix(self.structure.K))
        return self._static

    @property
    def mass_lu(self):
        if self._mass is None:
            self._mass = splu(sp.csc_matrix(self.structure.M))
        return self._mass


def _csr_matvec(A: sp.csr_matrix, x: np.ndarray, out: np.ndarray):
    """A function returning ``A @ x`` for the current contents of ``x``, written into
    ``out``: SciPy's own CSR kernel without the per-call dispatch of ``A @ x`` (a few
    microseconds, a tenth of a time step here), or ``A @ x`` if the kernel moved."""
    try:
        from scipy.sparse._sparsetools import csr_matvec
    except ImportError:  # pragma: no cover - private SciPy module renamed
        return lambda: A @ x
    nr, nc = A.shape
    args = (nr, nc, A.indptr, A.indices, A.data, x, out)

    def f():
        out[:] = 0.0
        csr_matvec(*args)
        return out

    return f


def _padded(A):
    """``A`` with one more zero row and column (for the dummy ground index)."""
    A = sp.csr_matrix(A, copy=True)
    A.resize((A.shape[0] + 1, A.shape[1] + 1))
    return A


@dataclass(frozen=True, eq=False)
class RunRecord:
    """Output of one crossing, sampled at the output rate.

    Attributes
    ----------
    time_s : ndarray (N,)
    signals : dict of str to ndarray (N,)
        ``bogieB_acc`` (m/s², gravity removed) and ``bogieB_pitch_rate`` (rad/s).
    wheel_m : ndarray (N, n_axles)
        True wheel displacements (m, positive down, static deflection and profile
        included): the apparent profile under each axle.
    wheel_rate : ndarray (N, n_axles)
        Their time derivatives, m/s.
    contact_N : ndarray (N, n_axles)
        Wheel–rail contact forces, N.
    """

    time_s: np.ndarray
    signals: dict
    wheel_m: np.ndarray
    wheel_rate: np.ndarray
    contact_N: np.ndarray


def _gather(q, idx, w):
    """Σ_k w[j, k] q[idx[j, k]] per axle j."""
    return np.sum(w * q[idx], axis=-1)


def static_state(solver: StructureSolver, vehicle: LinearVehicle, x_axles, profile: Profile):
    """Static equilibrium of the vehicle standing with its axles at ``x_axles`` (m).

    Returns
    -------
    q : ndarray (n,)
        Structure displacements, m.
    u : ndarray (n_s,)
        Sprung DOFs (absolute, under gravity).
    z : ndarray (n_axles,)
        Wheel displacements, m.
    P : ndarray (n_axles,)
        Contact forces, N.
    """
    st = solver.structure
    n, na = st.n, vehicle.n_axles
    idx, w, _, _ = st.contact.shape(np.asarray(x_axles, float))
    F = np.zeros((n + 1, na))
    np.add.at(F, (np.where(idx == GROUND, n, idx), np.arange(na)[:, None]), w)
    Gs = np.vstack([solver.static_lu.solve(F[:n]), np.zeros((1, na))])
    safe = np.where(idx == GROUND, n, idx)
    As = np.einsum("jk,jki->ji", w, Gs[safe])
    kp, S = vehicle.k_p, vehicle.S
    Kinv = np.linalg.inv(vehicle.K)
    Kred = kp * np.eye(na) - kp**2 * S.T @ Kinv @ S
    Pst = vehicle.axle_loads()
    r0 = profile(np.asarray(x_axles, float))
    wdef = np.linalg.solve(np.eye(na) + As @ Kred, As @ (Pst - Kred @ r0))
    z = wdef + r0
    P = Pst - Kred @ z
    q = Gs @ P
    u = Kinv @ (kp * S @ z + vehicle.gravity)
    return q[:n], u, z, P


def _contact_operator(solver: StructureSolver, vehicle: LinearVehicle, speed: float):
    """The vehicle's side of one Newmark step as affine maps (the same for every step).

    Returns ``T_sv, T_rr, T_nl, t_const`` (the contact equations' right-hand side and the
    new sprung state's part without the new contact forces, affine in the sprung state,
    the profile terms and the structure's response at the contacts), ``MGv`` (the
    contact matrix and the sprung state's ΔP term before the structure's compliance)
    and ``Mup`` (the Newmark update of the window state).
    """
    m_w, k_p, c_p, v = vehicle.m_w, vehicle.k_p, vehicle.c_p, speed
    ns, na = vehicle.M.shape[0], vehicle.n_axles
    a0, a1, a2, a3, a4, a5, _, _ = solver.a
    S, Ms, Cs = vehicle.S, vehicle.M, vehicle.C
    kappa = k_p + a1 * c_p
    Ks_inv = np.linalg.inv(vehicle.K + a0 * Ms + a1 * Cs)
    Qs = Ks_inv @ S
    StQs = kappa * S.T @ Qs
    # Sprung state sv = (u, u̇, ü): ha = Ta sv, hv = Tv sv (Newmark history terms).
    I = np.eye(ns)
    Ta = np.hstack([a0 * I, a2 * I, a3 * I])
    Tv = np.hstack([a1 * I, a4 * I, a5 * I])
    Tu = Ks_inv @ (Ms @ Ta + Cs @ Tv)
    KW = Ks_inv @ vehicle.gravity
    cStTv = c_p * S.T @ Tv
    E1 = np.vstack([I, a1 * I, a0 * I])
    E2 = np.vstack([np.zeros((ns, 3 * ns)), Tv, Ta])
    # B·q and D·q of the wheel equation as combinations of N·q, N'·q, N''·q.
    cB = np.array([m_w * a0 + kappa, 2 * m_w * v * a1 + c_p * v, m_w * v**2])
    cD = np.array([kappa, c_p * v, 0.0])
    eye = np.eye(na)
    McH = np.hstack([cB[c] * eye - cD[c] * StQs for c in range(3)])
    CDH = np.hstack([cD[c] * eye for c in range(3)])

    def local_terms(xi):
        """Right-hand side of the contact equations, us and bD: affine in ``xi``.

        ``xi`` = (sv, r, r', r'', NL) with NL[c, j, m] = (N, N', N'')_c · (q, q̇, q̈,
        qs)_m at wheel j, the predicted structure response ``qs`` without the new
        contact forces.
        """
        sv_, r, rp, rpp = xi[: 3 * ns], *xi[3 * ns : 3 * ns + 3 * na].reshape(3, na)
        NL = xi[3 * ns + 3 * na :].reshape(3, na, 4)
        hv0 = a1 * NL[0, :, 0] + a4 * NL[0, :, 1] + a5 * NL[0, :, 2]
        hv1 = a1 * NL[1, :, 0] + a4 * NL[1, :, 1] + a5 * NL[1, :, 2]
        ha0 = a0 * NL[0, :, 0] + a2 * NL[0, :, 1] + a3 * NL[0, :, 2]
        # Wheel kinematics at the new step, linear in the new q (local DOFs):
        # z = N·q + r, ż = (a1 N + v N')·q + cz1, z̈ = (a0 N + 2 v a1 N' + v² N'')·q + cz2.
        cz1 = v * rp - hv0
        cz2 = v**2 * rpp - ha0 - 2 * v * hv1
        # Wheel equation P = m_w g − m_w z̈ − k_p (z − Sᵀu) − c_p (ż − Sᵀu̇) = p0 − B·q + κ Sᵀu.
        p0 = m_w * G - m_w * cz2 - k_p * r - c_p * cz1 - cStTv @ sv_
        us = Tu @ sv_ + KW + Qs @ (k_p * r + c_p * cz1)
        bB = cB @ NL[:, :, 3]
        bD = cD @ NL[:, :, 3]
        # With the new contact forces ΔP: u' = us + Qs (bD + D·ΔP) and the new sprung
        # state sv' = E1 u' − E2 sv, whose part without ΔP is affine in xi too.
        sv_free = E1 @ (us + Qs @ bD) - E2 @ sv_
        return np.concatenate([p0 - bB + kappa * (S.T @ us) + StQs @ bD, sv_free])

    n_xi = 3 * ns + 3 * na + 12 * na
    t_const = local_terms(np.zeros(n_xi))
    T_loc = np.column_stack([local_terms(e) - t_const for e in np.eye(n_xi)])
    # Split by the parts of xi: the sprung state, the profile terms (known for every step
    # beforehand) and NL, its columns reordered from (c, j, m) to (m, j, c).
    T_sv = T_loc[:, : 3 * ns]
    T_rr = T_loc[:, 3 * ns : 3 * ns + 3 * na]
    T_nl = (
        T_loc[:, 3 * ns + 3 * na :]
        .reshape(-1, 3, na, 4)
        .transpose(0, 3, 2, 1)
        .reshape(len(t_const), 12 * na)
    )
    # The (c, i) blocks of McH and CDH in (i, c) order, as the A of the loop below has them.
    perm = np.array([c * na + i for i in range(na) for c in range(3)])
    # Rows: the contact equations' matrix (eye + McH A) and sv' = sv_free + G_sv A ΔP.
    MGv = np.vstack([McH[:, perm], E1 @ Qs @ CDH[:, perm]])
    # Newmark update of (q, q̇, q̈) from the rows (q, q̇, q̈, qs, Δq) of the window state.
    Mup = np.array([[1.0, 0, 0, 0, 1.0], [0, -1.0, 0, 0, a1], [0, -a2, -1.0, 0, a0]])

    return T_sv, T_rr, T_nl, t_const, MGv, Mup


def _initial_state(solver, vehicle, profile, v: float, x0, shapes, rp0, rpp0):
    """Static equilibrium at speed: the structure's ``q`` (with the ground DOF), the
    sprung state ``(u, u̇, ü)``, ``q̈``, the wheels' ``z``, ``ż`` and contact forces.

    ``shapes``: the contact DOFs and shape functions ``(N, N', N'')`` at ``x0``.
    """
    idx0, w0, dw0, d2w0 = shapes
    n, ns, na = solver.structure.n, vehicle.M.shape[0], vehicle.n_axles
    m_w, c_p, S, Ms = vehicle.m_w, vehicle.c_p, vehicle.S, vehicle.M
    q0, u0, z0, P0 = static_state(solver, vehicle, x0, profile)
    q = np.append(q0, 0.0)
    zd0 = v * (_gather(q, idx0, dw0) + rp0)
    udd0 = np.linalg.solve(Ms, c_p * S @ zd0)
    c = v**2 * (_gather(q, idx0, d2w0) + rpp0)
    F = np.zeros((n + 1, na))
    np.add.at(F, (idx0, np.arange(na)[:, None]), w0)
    Hm = np.vstack([solver.mass_lu.solve(F[:n]), np.zeros((1, na))])
    H0 = np.einsum("jk,jki->ji", w0, Hm[idx0])
    dP = np.linalg.solve(m_w * H0 + np.eye(na), -c_p * zd0 - m_w * c)
    qdd = Hm @ dP
    sv = np.concatenate([u0, np.zeros(ns), udd0])

    return q, sv, qdd, z0, zd0, P0 + dP


@dataclass(frozen=True, eq=False)
class _Contacts:
    """The wheels' contact kinematics over a run's integration steps (``na`` axles)."""

    X: np.ndarray  # (steps, na) positions, m
    IDX: np.ndarray  # (steps, na, 4) rail DOFs of the contact elements (n: grounded)
    W: np.ndarray  # (steps, na, 4) Hermite shape values N_j(x_j)
    dW: np.ndarray  # their slope N'_j
    NS: np.ndarray  # (steps, 3, na, 4) N, N', N''
    R: np.ndarray  # (steps, na) unloaded profile r(x_j), m
    Rp: np.ndarray  # its slope r'
    Rpp: np.ndarray  # its curvature r''


def _contacts(st: Structure, vehicle: LinearVehicle, profile: Profile, X) -> _Contacts:
    IDX, W, dW, d2W = st.contact.shape(X)
    IDX = np.where(IDX == GROUND, st.n, IDX)
    NS = np.stack([W, dW, d2W], axis=1)
    return _Contacts(X, IDX, W, dW, NS, profile(X), profile(X, 1), profile(X, 2))


@dataclass
class _MarchState:
    """The structure's Newmark state (whole structure, one dummy DOF at the end), the
    sprung state and the last contact loads, carried from one window to the next."""

    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    sv: np.ndarray
    f_prev: np.ndarray


@dataclass(frozen=True, eq=False)
class _Operators:
    """What every step of a run applies (:func:`_contact_operator`, the profile's part
    ``O_rr`` of the contact equations and the Newmark update ``Mup``)."""

    T_sv: np.ndarray
    T_nl: np.ndarray
    MGv: np.ndarray
    Mup: np.ndarray
    O_rr: np.ndarray
    substeps: int


def _segment(win: Window, c: _Contacts, ops: _Operators, k0: int, k1: int, st: _MarchState,
             out_sv, out_P, out_G) -> None:  # fmt: skip
    """Steps ``k0 … k1 − 1`` on one window of track: the state advanced in place and the
    output samples among them written to ``out_*``."""
    na, nw = c.X.shape[1], win.n
    # Local DOF indices of the contacts for steps k0 − 1 … k1 − 1.
    IDXl = c.IDX[k0 - 1 : k1] - win.lo
    outside = (IDXl < 0) | (IDXl >= nw)
    if np.any(outside & (c.IDX[k0 - 1 : k1] != len(st.q) - 1)):  # pragma: no cover
        raise RuntimeError("a wheel left the structure window")
    IDXl[outside] = nw
    CIDXl = win.colmap[IDXl]
    changed = np.any(CIDXl[1:] != CIDXl[:-1], axis=2)
    any_changed = np.any(changed, axis=1)
    IDXf = IDXl.reshape(len(IDXl), 4 * na)
    # Shape vectors of the steps k0 … k1 − 1 as block matrices over the wheels:
    # WB[(j, k), (j, c)] = (N, N', N'')_c[j, k], NB[(j, k), j] = N[j, k].
    seg = c.NS[k0:k1]
    WB = np.zeros((k1 - k0, na, 4, na, 3))
    for j in range(na):
        WB[:, j, :, j, :] = seg[:, :, j, :].transpose(0, 2, 1)
    WB = WB.reshape(k1 - k0, 4 * na, 3 * na)
    NB = np.ascontiguousarray(WB[:, :, 0::3])
    # o = T_sv sv + TW (q, q̇, q̈, qs) at the contact DOFs + O_rr, and the contact
    # matrix and the sprung state's ΔP term from MG K̂⁻¹[contacts, contacts] NB.
    TW = np.matmul(ops.T_nl.reshape(1, -1, 3 * na), WB.transpose(0, 2, 1))
    TW = TW.reshape(k1 - k0, -1, 4, 4 * na).reshape(k1 - k0, -1, 16 * na)
    MG = np.matmul(ops.MGv, WB.transpose(0, 2, 1))
    lo, hi = win.lo, win.hi
    Y = np.zeros((5, nw + 1))  # q, q̇, q̈, the prediction qs, and Δq
    Y[0, :nw], Y[1, :nw], Y[2, :nw] = st.q[lo:hi], st.qd[lo:hi], st.qdd[lo:hi]
    qs, dq = Y[3], Y[4]
    c_out = win.K_out @ st.q[:-1]
    Xs = Y[:2].reshape(-1)
    rows = np.ascontiguousarray(win.ZT[CIDXl[0].ravel()])
    Zs = rows[:, IDXf[0]]
    Zf = st.f_prev @ rows  # K̂⁻¹ of the last contact loads
    hx = np.empty(nw + 1)
    matvec = _csr_matvec(win.H, Xs, hx)
    eye, sv, f_prev = np.eye(na), st.sv, st.f_prev
    for m, k in enumerate(range(k0, k1), start=1):
        s_ = k - k0
        idx = IDXf[m]
        x, info = dpbtrs(win.cb, matvec()[:nw] + c_out, overwrite_b=True)
        qs[:nw] = x
        qs += Zf
        if any_changed[m - 1]:
            for j in np.flatnonzero(changed[m - 1]):
                rows[4 * j : 4 * j + 4] = win.ZT[CIDXl[m, j]]
            Zs = rows[:, idx]
        o = ops.T_sv @ sv + TW[s_] @ Y[:4, idx].ravel() + ops.O_rr[k]
        B = MG[s_] @ Zs @ NB[s_]
        _, _, P, info = dgesv(eye + B[:na], o[:na])
        f_prev = NB[s_] @ P
        Zf = f_prev @ rows
        # New state: q' = qs + K̂⁻¹ N P, then Newmark acceleration and velocity.
        np.subtract(qs, Y[0], out=dq)
        dq += Zf
        Y[:3] = ops.Mup @ Y
        sv = o[na:] + B[na:] @ P
        if k % ops.substeps == 0:
            i = k // ops.substeps
            out_sv[i], out_P[i] = sv, P
            out_G[i] = Y[:2, idx]
    # Back to the whole structure; DOFs that the next window leaves out stay put.
    st.q[lo:hi], st.qd[lo:hi], st.qdd[lo:hi] = Y[0, :nw], Y[1, :nw], Y[2, :nw]
    st.qd[:lo] = st.qd[hi:] = 0.0
    st.qdd[:lo] = st.qdd[hi:] = 0.0
    st.sv, st.f_prev = sv, f_prev


def simulate_run(
    solver: StructureSolver,
    vehicle: LinearVehicle,
    profile: Profile,
    speed: float,
    x1_start: float,
    n_out: int,
    substeps: int = 1,
) -> RunRecord:
    """One crossing at constant speed.

    Parameters
    ----------
    solver : StructureSolver
        Factorised structure; its time step is the integration step.
    vehicle : LinearVehicle
        The vehicle with its actual properties.
    profile : Profile
        Unloaded profile r(x), m, positive down.
    speed : float
        m/s.
    x1_start : float
        Position of axle 1 at t = 0, m.
    n_out : int
        Number of output samples; the output step is ``substeps × solver.dt``.
    substeps : int
        Integration steps per output sample.

    Returns
    -------
    RunRecord
    """
    ns, na, v = vehicle.M.shape[0], vehicle.n_axles, float(speed)
    n_steps = (n_out - 1) * substeps
    t = solver.dt * np.arange(n_steps + 1)
    c = _contacts(solver.structure, vehicle, profile,
                  x1_start + v * t[:, None] - vehicle.axle_offsets_m[None, :])  # fmt: skip
    T_sv, T_rr, T_nl, t_const, MGv, Mup = _contact_operator(solver, vehicle, v)
    O_rr = np.concatenate([c.R, c.Rp, c.Rpp], axis=1) @ T_rr.T + t_const  # (steps, n_o)
    ops = _Operators(T_sv, T_nl, MGv, Mup, O_rr, substeps)
    # Initial state: static equilibrium, at speed.
    IDX0 = c.IDX[0]
    q, sv, qdd, z0, zd0, P0 = _initial_state(
        solver, vehicle, profile, v, c.X[0], (IDX0, c.W[0], c.dW[0], c.NS[0, 2]), c.Rp[0], c.Rpp[0]
    )
    # The structure's history in trapezoidal form (equivalent to average-acceleration
    # Newmark when every step is in equilibrium): K̂ q' = H (q, q̇) + f + f', with f the
    # contact loads of the previous step: one sparse product and one banded solve per
    # step, over the window of track around the vehicle.
    state = _MarchState(
        q, np.zeros(solver.structure.n + 1), qdd, sv, (c.W[0] * P0[:, None]).ravel()
    )
    # Per output sample: the sprung state, the contact forces and (q, q̇) at the contact
    # DOFs (the wheel kinematics are formed after the loop).
    out_sv = np.empty((n_out, 3 * ns))
    out_sv[0] = sv
    out_P = np.empty((n_out, na))
    out_P[0] = P0
    out_G = np.zeros((n_out, 2, 4 * na))
    lo_k, hi_k = solver.windows_for(c.X[:, -1], c.X[:, 0])
    cuts = np.flatnonzero((np.diff(lo_k[1:]) != 0) | (np.diff(hi_k[1:]) != 0)) + 2
    bounds = [1, *cuts.tolist(), n_steps + 1]
    for k0, k1 in zip(bounds[:-1], bounds[1:], strict=False):
        if k1 > k0:
            win = solver.window(int(lo_k[k0]), int(hi_k[k0]))
            _segment(win, c, ops, k0, k1, state, out_sv, out_P, out_G)
    return _record(vehicle, c, v, t[::substeps][:n_out], substeps, out_sv, out_P, out_G, z0, zd0)


def _record(vehicle, c: _Contacts, v, t_out, substeps, out_sv, out_P, out_G, z0, zd0):
    """The run's record from the output samples of the march."""
    ns, na, n_out = vehicle.M.shape[0], vehicle.n_axles, len(t_out)
    acc = 2 * ns + np.array(vehicle.acc_dofs)
    rate = ns + np.array(vehicle.rate_dofs)
    ko = substeps * np.arange(1, n_out)
    Gq, Gqd = out_G[1:, 0].reshape(-1, na, 4), out_G[1:, 1].reshape(-1, na, 4)
    out_z = np.empty((n_out, na))
    out_zd = np.empty((n_out, na))
    out_z[0], out_zd[0] = z0, zd0
    out_z[1:] = np.sum(c.W[ko] * Gq, 2) + c.R[ko]
    out_zd[1:] = np.sum(c.W[ko] * Gqd + v * c.dW[ko] * Gq, 2) + v * c.Rp[ko]
    signals = {}
    for b in range(len(acc)):
        signals[f"bogie{b + 1}_acc"] = out_sv[:, acc[b]]
        signals[f"bogie{b + 1}_pitch_rate"] = out_sv[:, rate[b]]
    return RunRecord(t_out, signals, out_z, out_zd, out_P)
