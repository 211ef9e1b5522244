"""The bridge of the paper's Figure 3 and the assembled track–bridge structure.

The deck is a simply supported Euler–Bernoulli beam of finite elements from x = 0 to
x = span, on rigid supports or on elastic bearings (a spring and damper to the ground at
each end, :class:`BearingParams`). The track runs on over it: on the deck the
sub-ballast springs rest on the deck (through the deck's shape functions) instead of the
ground, and the track there may have properties of its own (``BridgeParams.deck_track``:
another ballast bed on the deck). Behind each abutment the backfill is a further layer
of soil springs (with a participating soil mass) under the sub-ballast, over
``soil.length`` metres, uniform or graded linearly to ``soil.k_far`` at its far end (a
transition zone). Damage is a global loss of flexural rigidity with a random scatter
(5 % standard deviation in the paper) between elements.

Without a track (``track=None``) the structure is the bare beam of Section 5: the
wheels run on the deck itself and on rigid ground before and after it.

The static "fundamental moving-reference influence line" (MR-IL) of Section 5, J⁰(x),
is the deflection at x under a unit load at x: :func:`static_mril` gives it for the rail
(total, what the wheels feel) and for the deck's own flexure (the bridge's own part:
the deck's deflection less the straight line between its two support displacements,
which elastic bearings add and which does not change with the deck's EI).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from .fe import GROUND, Assembler, BeamLine, remap
from .track import TrackFields, TrackParams, TrackStretch, add_track


@dataclass(frozen=True)
class SoilParams:
    """Backfill behind each abutment, per sleeper.

    ``length`` m behind the abutment; spring ``k`` N/m, damper ``c`` N s/m and ``mass``
    kg per sleeper. With ``k_far`` (N/m) the spring varies linearly from ``k`` at the
    abutment to ``k_far`` at ``length`` behind it (a transition zone), the damper in
    proportion (``c k(s) / k``); None keeps ``k`` and ``c`` throughout.
    """

    length: float = 3.0
    k: float = 2 * 150e6
    c: float = 2 * 40e3
    mass: float = 2 * 400.0
    k_far: float | None = None

    def stiffness(self, s):
        """Spring (N/m) and damper (N s/m) per sleeper at distances ``s`` (m) behind the
        abutment: scalars ``k, c`` if uniform, else arrays like ``s``."""
        if self.k_far is None:
            return self.k, self.c
        frac = np.clip(np.asarray(s, dtype=float) / self.length, 0.0, 1.0)
        k = self.k + (self.k_far - self.k) * frac
        return k, self.c * (k / self.k)


@dataclass(frozen=True)
class BearingParams:
    """Elastic bearing under each end of the deck: spring ``k`` N/m, damper ``c`` N s/m."""

    k: float
    c: float = 0.0


@dataclass(frozen=True)
class BridgeParams:
    """Deck of a simply supported bridge.

    ``span`` m; ``EI`` healthy flexural rigidity N m²; ``mass`` kg/m (deck and
    superstructure, the track's own masses excluded); ``damping_ratio`` of the deck's
    Rayleigh damping at its first two modes (those of the deck on rigid supports);
    ``element`` target element length m; ``soil`` the backfill behind each abutment
    (None: none); ``bearing`` the elastic bearings under the deck's ends (None: rigid
    supports); ``deck_track`` the track's properties on the deck, ``0 <= x <= span``
    (None: those of the track off it).
    """

    span: float
    EI: float
    mass: float
    damping_ratio: float = 0.02
    element: float = 0.6
    soil: SoilParams | None = field(default_factory=SoilParams)
    bearing: BearingParams | None = None
    deck_track: TrackParams | None = None

    @property
    def n_elements(self) -> int:
        return max(2, int(round(self.span / self.element)))

    def first_frequency_hz(self) -> float:
        """Closed-form first frequency of the uniform healthy deck on rigid supports, Hz."""
        return np.pi / (2 * self.span**2) * np.sqrt(self.EI / self.mass)


def deck_rigidity(
    bridge: BridgeParams, damage_percent: float, scatter_sd: float, rng: np.random.Generator
) -> np.ndarray:
    """Flexural rigidity of every deck element, N m².

    ``EI (1 − d/100) (1 + sd ε_e)`` with one standard normal ``ε_e`` per element; the
    healthy bridge (``damage_percent`` 0) has no scatter.
    """
    n = bridge.n_elements
    if damage_percent == 0:
        return np.full(n, bridge.EI)
    eps = rng.standard_normal(n)
    return bridge.EI * (1 - damage_percent / 100) * np.clip(1 + scatter_sd * eps, 0.2, None)


@dataclass(frozen=True, eq=False)
class Structure:
    """An assembled track–bridge (or bare-beam) model.

    Attributes
    ----------
    M, C, K : scipy.sparse.csr_matrix
        Mass, damping and stiffness (SI), DOFs numbered along x.
    contact : BeamLine
        The beam the wheels run on (rail, or the bare deck); off it is rigid ground.
    deck : BeamLine or None
        The bridge deck, for its own deflection.
    span : float
        Bridge length, m (the bridge is x in [0, span]).
    deck_EI : ndarray
        Flexural rigidity of each deck element, N m².
    dof_x : ndarray
        Position of every DOF along the track (m), ascending.
    """

    M: sp.csr_matrix
    C: sp.csr_matrix
    K: sp.csr_matrix
    contact: BeamLine
    deck: BeamLine | None
    span: float
    deck_EI: np.ndarray
    dof_x: np.ndarray

    @property
    def n(self) -> int:
        return self.K.shape[0]


def _add_deck(asm: Assembler, bridge: BridgeParams, deck_EI: np.ndarray) -> BeamLine:
    n_el = len(deck_EI)
    le = bridge.span / n_el
    x = le * np.arange(n_el + 1)
    if bridge.bearing is None:
        # Simply supported: no vertical displacement at the supports (no DOF there).
        w = np.concatenate([[GROUND], asm.new_dofs(x[1:-1]), [GROUND]])
    else:
        # Each end on a spring-damper to the ground.
        w = asm.new_dofs(x)
        ends = w[[0, -1]][:, None]
        one = np.ones((2, 1))
        ground = np.full((2, 1), GROUND)
        asm.add_link(ends, one, ground, one, bridge.bearing.k, bridge.bearing.c)
    th = asm.new_dofs(x)
    dofs = np.stack([w, th], axis=1)
    w1 = np.pi**2 / bridge.span**2 * np.sqrt(bridge.EI / bridge.mass)
    w2 = 4 * w1
    z = bridge.damping_ratio
    alpha, beta = 2 * z * w1 * w2 / (w1 + w2), 2 * z / (w1 + w2)
    # Damping from the healthy deck: damage changes stiffness, not the energy dissipated.
    el = np.concatenate([dofs[:-1], dofs[1:]], axis=1)
    asm.add_beam(el, le, deck_EI, bridge.mass)
    if z:
        asm.add_beam_damping(el, np.full(n_el, le), bridge.EI, bridge.mass, alpha, beta)
    return BeamLine(0.0, le, dofs)


def build_structure(
    bridge: BridgeParams | None,
    deck_EI: np.ndarray | None,
    track: TrackParams | None = None,
    fields: TrackFields | None = None,
) -> Structure:
    """Assemble a track on a bridge, a plain track (``bridge=None``) or a bare beam.

    Parameters
    ----------
    bridge : BridgeParams or None
    deck_EI : ndarray or None
        Element rigidities from :func:`deck_rigidity` (N m²).
    track, fields : TrackParams and TrackFields, or None
        The track and its stiffness field (sleeper positions set the model's extent).

    Returns
    -------
    Structure
    """
    asm = Assembler()
    deck = _add_deck(asm, bridge, np.asarray(deck_EI, float)) if bridge is not None else None
    if track is None:
        if deck is None:
            raise ValueError("a structure needs a track or a bridge")
        contact = deck
    else:
        soil_idx = _add_soil(asm, bridge, fields.x_sleepers) if bridge is not None else {}
        stretch = None
        if bridge is not None and bridge.deck_track is not None:
            stretch = TrackStretch(0.0, bridge.span, bridge.deck_track)

        def support(x):
            n = len(x)
            idx = np.full((n, 4), GROUND)
            w = np.zeros((n, 4))
            if deck is not None:
                on = (x >= 0) & (x <= bridge.span)
                i, N, _, _ = deck.shape(x[on])
                idx[on], w[on] = i, N
            for k, xk in enumerate(np.round(x, 9)):
                if xk in soil_idx:
                    idx[k, 0], w[k, 0] = soil_idx[xk], 1.0
            return idx, w

        contact = add_track(asm, track, fields, support, stretch).rail
    M, C, K, perm, dof_x = asm.finish()

    def moved(line: BeamLine | None) -> BeamLine | None:
        if line is None:
            return None
        return BeamLine(line.x0, line.le, remap(line.dofs, perm))

    return Structure(
        M=M,
        C=C,
        K=K,
        contact=moved(contact),
        deck=moved(deck),
        span=bridge.span if bridge is not None else 0.0,
        deck_EI=np.asarray(deck_EI, float) if deck_EI is not None else np.zeros(0),
        dof_x=dof_x,
    )


def _add_soil(asm: Assembler, bridge: BridgeParams, xs: np.ndarray) -> dict:
    """Soil masses and springs under the sleepers ``xs`` (m) behind either abutment.

    Returns
    -------
    dict
        Soil DOF of each such sleeper, by its position rounded to 1e-9 m.
    """
    soil = bridge.soil
    if soil is None or soil.length <= 0:
        return {}
    behind = ((xs < 0) & (xs >= -soil.length)) | (
        (xs > bridge.span) & (xs <= bridge.span + soil.length)
    )
    xsoil = xs[behind]
    sdofs = asm.new_dofs(xsoil)
    asm.add_mass(sdofs, soil.mass)
    one = np.ones((len(xsoil), 1))
    k, c = soil.stiffness(np.where(xsoil < 0, -xsoil, xsoil - bridge.span))
    asm.add_link(sdofs[:, None], one, np.full((len(xsoil), 1), GROUND), one, k, c)
    return dict(zip(np.round(xsoil, 9), sdofs, strict=True))


def _load_vectors(line: BeamLine, x, n: int) -> np.ndarray:
    """Dense (n, len(x)) consistent nodal loads of unit point loads at ``x`` on ``line``."""
    idx, N, _, _ = line.shape(x)
    F = np.zeros((n + 1, len(x)))
    cols = np.repeat(np.arange(len(x))[:, None], 4, axis=1)
    np.add.at(F, (np.where(idx == GROUND, n, idx), cols), N)
    return F[:n]


def _point_values(line: BeamLine, x, Q: np.ndarray) -> np.ndarray:
    """Displacement at points ``x`` of ``line`` for each column ``Q[:, k]`` (k = point)."""
    idx, N, _, _ = line.shape(x)
    Qx = np.vstack([Q, np.zeros((1, Q.shape[1]))])
    safe = np.where(idx == GROUND, Q.shape[0], idx)
    return np.sum(N * Qx[safe, np.arange(len(x))[:, None]], axis=1)


@dataclass(frozen=True, eq=False)
class StaticMrIl:
    """Static fundamental MR-IL over the bridge: deflection at x under a unit load at x.

    ``x`` positions (m, 0 at the bridge start); ``total`` rail (or bare deck) deflection
    under the point, m/N: what the wheels feel; ``deck`` the deck's own flexural
    deflection there, m/N: its deflection less the straight line between its two
    support displacements (zero on rigid supports; on elastic bearings their rigid-body
    part, which does not change with the deck's EI); ``bridge`` the deck's deflection
    there with its support displacements, m/N: the bridge's static deflection, the
    track on it left out (``deck`` on rigid supports).
    """

    x: np.ndarray
    total: np.ndarray
    deck: np.ndarray
    bridge: np.ndarray

    def mid(self, which: str = "total") -> float:
        y = getattr(self, which)
        return float(np.interp(0.5 * (self.x[0] + self.x[-1]), self.x, y))

    def area(self, which: str = "total") -> float:
        y = getattr(self, which)
        return float(np.sum(0.5 * (y[1:] + y[:-1]) * np.diff(self.x)))


def deck_flexure(structure: Structure, x, Q: np.ndarray) -> np.ndarray:
    """The deck's flexural deflection at points ``x`` (m) for each column ``Q[:, k]``.

    The deck's deflection at ``x[k]`` less the straight line between its two support
    displacements (each zero on a rigid support), m per unit of ``Q``.
    """
    return _point_values(structure.deck, np.asarray(x, dtype=float), Q) - _support_line(
        structure, x, Q
    )


def _support_line(structure: Structure, x, Q: np.ndarray):
    """The straight line between the deck's two support displacements at ``x`` (0 on
    rigid supports): the bearings' rigid-body part of the deck's deflection."""
    deck = structure.deck
    ends = deck.dofs[[0, -1], 0]
    if np.all(ends == GROUND):
        return 0.0
    x = np.asarray(x, dtype=float)
    Qx = np.vstack([Q, np.zeros((1, Q.shape[1]))])
    w0, w1 = Qx[np.where(ends == GROUND, Q.shape[0], ends)]
    a = (x - deck.x0) / (deck.x_end - deck.x0)
    return (1 - a) * w0 + a * w1


def static_mril(structure: Structure, n_points: int = 201) -> StaticMrIl:
    """Static fundamental MR-IL of a structure over its bridge (unit-load analysis).

    Parameters
    ----------
    structure : Structure
    n_points : int
        Evenly spaced load positions over ``[0, span]``.

    Returns
    -------
    StaticMrIl
        ``total`` at the rail (what the wheels feel), ``deck`` the deck's flexure
        (:func:`deck_flexure`) and ``bridge`` the deck with its bearings, m/N.
    """
    x = np.linspace(0.0, structure.span, n_points)
    lu = splu(sp.csc_matrix(structure.K))
    F = _load_vectors(structure.contact, x, structure.n)
    Q = lu.solve(F)
    total = _point_values(structure.contact, x, Q)
    if structure.deck is None:
        return StaticMrIl(x, total, total, total)
    bridge = _point_values(structure.deck, x, Q)
    return StaticMrIl(x, total, bridge - _support_line(structure, x, Q), bridge)


def static_deflection(structure: Structure, line: BeamLine, x_load, P, x_out) -> np.ndarray:
    """Static deflection (m) at ``x_out`` on ``line`` under loads ``P`` (N) at ``x_load``."""
    lu = splu(sp.csc_matrix(structure.K))
    F = _load_vectors(line, np.atleast_1d(x_load), structure.n) @ np.atleast_1d(P)
    q = lu.solve(F)
    return _point_values(line, np.atleast_1d(x_out), np.repeat(q[:, None], np.size(x_out), 1))


def eigenfrequencies(structure: Structure, k: int = 3) -> np.ndarray:
    """Lowest ``k`` undamped natural frequencies of the structure, Hz."""
    from scipy.linalg import eigh

    lam = eigh(structure.K.toarray(), structure.M.toarray(), eigvals_only=True)
    return np.sqrt(np.clip(lam[:k], 0, None)) / (2 * np.pi)
