"""Ballasted track of the paper's Figure 2: a rail on discrete three-layer supports.

Both rails are lumped into one Euler–Bernoulli beam. At every sleeper the rail rests on
a pad (spring and damper) on the sleeper mass, which rests on the ballast (spring and
damper) on a ballast mass, which rests on the sub-ballast (spring and damper) on the
ground — or on the bridge deck, or on the soil behind an abutment (``bridge.py``).

Default values are those of the three-layer model of Zhai, Wang & Lin (2004),
"Modelling and experiment of railway ballast vibrations", J. Sound Vib. 270, 673–683,
for one rail, doubled for the two rails (rail EI 6.4 MN m² and 60 kg/m per rail, pad
~80 MN/m per rail seat), as also used by Cantero et al. (2016), "Train–track–bridge
modelling and review of parameters", Struct. Infrastruct. Eng. 12(9), 1051–1064.

Ballast and sub-ballast stiffness vary along the track as a Gaussian process (smooth,
small changes; squared-exponential covariance), one realisation per track profile.

A :class:`TrackStretch` gives other properties over a stretch of the track (the ballast
bed on a bridge deck): its sleepers and rail elements take the stretch's values, and its
ballast and sub-ballast stiffness the same Gaussian-process factor as elsewhere.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .fe import GROUND, Assembler, BeamLine


@dataclass(frozen=True)
class TrackParams:
    """Track properties for both rails together (SI units, per sleeper where relevant).

    ``rail_EI`` N m², ``rail_mass`` kg/m, ``sleeper_spacing`` m, ``elements_per_bay``
    rail elements between two sleepers; pad, ballast and sub-ballast springs N/m and
    dampers N s/m per sleeper; ``sleeper_mass`` and ``ballast_mass`` kg per sleeper;
    ``gp_sd`` relative standard deviation and ``gp_length`` correlation length (m) of the
    Gaussian-process variation of ballast and sub-ballast stiffness.
    """

    rail_EI: float = 2 * 6.4e6
    rail_mass: float = 2 * 60.0
    sleeper_spacing: float = 0.6
    elements_per_bay: int = 2
    pad_k: float = 2 * 80e6
    pad_c: float = 2 * 30e3
    sleeper_mass: float = 2 * 150.0
    ballast_k: float = 2 * 120e6
    ballast_c: float = 2 * 58.8e3
    ballast_mass: float = 2 * 500.0
    subballast_k: float = 2 * 65e6
    subballast_c: float = 2 * 31.2e3
    gp_sd: float = 0.05
    gp_length: float = 10.0


def sleeper_positions(x_min: float, x_max: float, spacing: float, offset: float = 0.0):
    """Sleeper positions ``offset + k spacing`` (m) within [x_min, x_max].

    With the default offset a sleeper stands over the bridge start (x = 0), so that on a
    span that is a whole number of spacings the sleepers sit over deck nodes (a narrower
    band in the structure's matrices).
    """
    k0 = int(np.ceil((x_min - offset) / spacing - 1e-9))
    k1 = int(np.floor((x_max - offset) / spacing + 1e-9))
    return offset + np.arange(k0, k1 + 1) * spacing


def gaussian_process(x, sd: float, length: float, rng: np.random.Generator) -> np.ndarray:
    """A zero-mean stationary Gaussian process at evenly spaced positions ``x`` (m).

    Squared-exponential covariance ``sd² exp(−Δx² / (2 length²))``, sampled by filtering
    white noise with the square root of its spectrum on a periodic grid padded by five
    correlation lengths at each end (so that the wrap-around is negligible).
    """
    x = np.asarray(x, dtype=float)
    if sd == 0 or len(x) == 0:
        return np.zeros_like(x)
    if len(x) == 1:
        return sd * rng.standard_normal(1)
    dx = x[1] - x[0]
    pad = int(np.ceil(5 * length / dx))
    m = len(x) + 2 * pad
    k = 2 * np.pi * np.fft.rfftfreq(m, dx)
    # Spectrum of the kernel (per unit of k) on the grid: the sum of its samples is 1.
    S = np.exp(-0.5 * (k * length) ** 2)
    S = np.concatenate([S, S[1 : (m + 1) // 2][::-1]])
    S *= m / S.sum()
    white = rng.standard_normal(m)
    g = np.fft.ifft(np.fft.fft(white) * np.sqrt(S)).real
    return sd * g[pad : pad + len(x)]


@dataclass(frozen=True, eq=False)
class TrackFields:
    """Stiffness of the ballast and sub-ballast at each sleeper (N/m)."""

    x_sleepers: np.ndarray
    ballast_k: np.ndarray
    subballast_k: np.ndarray


def track_fields(
    track: TrackParams, x_min, x_max, rng: np.random.Generator, offset: float = 0.0
) -> TrackFields:
    """Draw the Gaussian-process stiffness of one track realisation over [x_min, x_max]."""
    xs = sleeper_positions(x_min, x_max, track.sleeper_spacing, offset)
    # Keep every stiffness positive even for a large sd (a multiplicative floor at 20 %).
    fb = np.clip(1 + gaussian_process(xs, track.gp_sd, track.gp_length, rng), 0.2, None)
    fs = np.clip(1 + gaussian_process(xs, track.gp_sd, track.gp_length, rng), 0.2, None)
    return TrackFields(xs, track.ballast_k * fb, track.subballast_k * fs)


#: TrackParams fields that cannot differ along the track: the sleeper grid, the rail mesh
#: and the stiffness field run through a :class:`TrackStretch`.
UNIFORM_FIELDS = ("sleeper_spacing", "elements_per_bay", "gp_sd", "gp_length")


@dataclass(frozen=True)
class TrackStretch:
    """Other track properties over ``x0 <= x <= x1`` (m), e.g. the track on a deck.

    ``params`` holds the stretch's :class:`TrackParams`; its :data:`UNIFORM_FIELDS`
    must equal the track's. A sleeper belongs to the stretch if its position does, a
    rail element if its midpoint does.
    """

    x0: float
    x1: float
    params: TrackParams

    def check(self, track: TrackParams) -> None:
        """Raise ``ValueError`` if a field that must be uniform differs from ``track``'s."""
        for name in UNIFORM_FIELDS:
            if getattr(self.params, name) != getattr(track, name):
                raise ValueError(f"track {name} cannot differ over a stretch of the track")

    def values(self, track: TrackParams, name: str, x, base=None):
        """Field ``name`` at positions ``x`` (m): the stretch's value on it, else the track's.

        With ``base`` (an array of the field at ``x``, e.g. a Gaussian-process field),
        the stretch scales ``base`` by the ratio of its value to the track's instead.
        """
        x = np.asarray(x, dtype=float)
        on = (x >= self.x0) & (x <= self.x1)
        new, old = getattr(self.params, name), getattr(track, name)
        if base is None:
            return np.where(on, new, old)
        return np.where(on, base * (new / old), base)


@dataclass(frozen=True, eq=False)
class TrackDofs:
    """Where the track's DOFs are (pre-permutation indices)."""

    rail: BeamLine
    sleeper: np.ndarray
    ballast: np.ndarray


def add_track(
    asm: Assembler,
    track: TrackParams,
    fields: TrackFields,
    support,
    stretch: TrackStretch | None = None,
) -> TrackDofs:
    """Add the rail and its supports to an assembler.

    Parameters
    ----------
    asm : Assembler
    track : TrackParams
    fields : TrackFields
        Sleeper positions and their ballast / sub-ballast stiffness (N/m).
    support : callable
        ``support(x_sleepers) -> (idx (n, p), w (n, p))``: the point each ballast mass's
        sub-ballast spring rests on (ground where ``idx`` is ``GROUND``).
    stretch : TrackStretch, optional
        Other track properties over a stretch (the deck); none: ``track`` throughout.

    Returns
    -------
    TrackDofs
    """
    xs = fields.x_sleepers
    s = track.sleeper_spacing
    nsub = int(track.elements_per_bay)
    le = s / nsub
    n_nodes = (len(xs) - 1) * nsub + 1
    x_nodes = xs[0] + le * np.arange(n_nodes)
    if stretch is None:

        def at(name, x, base=None):
            return getattr(track, name) if base is None else base
    else:
        stretch.check(track)

        def at(name, x, base=None):
            return stretch.values(track, name, x, base)

    w = asm.new_dofs(x_nodes)
    th = asm.new_dofs(x_nodes)
    dofs = np.stack([w, th], axis=1)
    x_el = x_nodes[:-1] + 0.5 * le
    rail_EI, rail_mass = at("rail_EI", x_el), at("rail_mass", x_el)
    asm.add_beam(np.concatenate([dofs[:-1], dofs[1:]], axis=1), le, rail_EI, rail_mass)
    sleeper = asm.new_dofs(xs)
    ballast = asm.new_dofs(xs)
    asm.add_mass(sleeper, at("sleeper_mass", xs))
    asm.add_mass(ballast, at("ballast_mass", xs))
    one = np.ones((len(xs), 1))
    rail_at_sleeper = w[::nsub][:, None]
    asm.add_link(rail_at_sleeper, one, sleeper[:, None], one, at("pad_k", xs), at("pad_c", xs))
    k_b, c_b = at("ballast_k", xs, fields.ballast_k), at("ballast_c", xs)
    asm.add_link(sleeper[:, None], one, ballast[:, None], one, k_b, c_b)
    sup_idx, sup_w = support(xs)
    k_s, c_s = at("subballast_k", xs, fields.subballast_k), at("subballast_c", xs)
    asm.add_link(ballast[:, None], one, sup_idx, sup_w, k_s, c_s)
    return TrackDofs(BeamLine(float(x_nodes[0]), le, dofs), sleeper, ballast)


def ground_support(x):
    """Sub-ballast on rigid ground everywhere."""
    n = len(x)
    return np.full((n, 1), GROUND), np.zeros((n, 1))
