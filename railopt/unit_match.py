"""One unit, unnamed: batches whose vehicles differ by one factor share their load level.

The off-bridge records fix a vehicle up to one factor: scaling every mass, stiffness
and damping alike leaves the bogie accelerations unchanged while the static axle loads,
which turn the deck's deflection into a line, scale with it (docs/fleet.md). Each batch's
fit therefore carries a level error of a couple of per cent from the priors, and D of a
batch against a baseline carries the ratio of the two.

When both were recorded by one unit, the level errors are the whole difference between
their fitted globals: ``ln θ_a − ln θ_b`` is one number ``u`` for every property, up to
the fits' own scatter. Two units of a class differ property by property (a few per cent
each, independently). So the residual ``ρ = RMS(ln θ_a − ln θ_b − u)`` over
:data:`UNIT_KEYS` tells one unit from two, and where it says one, the batches are put
at one level. The static axle load ``P = m_v / 4 + m_b / 2 + m_w`` is made of the body
mass, which the body's frequencies tie to the secondary stiffness (``m_v / k_s`` is what
the records fix), the bogie mass, and the wheelsets (the prior's in every batch, so
alike). Each part is moved by its key's gap to the group's run-weighted mean
(:data:`LOAD_KEYS`): ``P' = Σ part · exp(mean ln θ_key − ln θ_key) + m_w``, and the line,
which scales as ``1 / P``, by ``P / P'``. What is left of the level is one key's scatter,
``ρ √(n / (n − 1))`` (n keys), times the moved share of ``P``.

Of a site's baselines, those of the batch's own unit are used when there are any
(:func:`railopt.damage.damage`), as those on its own track are. Batches that name their
units (``vehicle.unit_id``) are left to the names: their globals
come from one joint fit per unit (:func:`railopt.assess.fleet_globals`). And batches that
name none but are one unit by their fits (:func:`infer_units`) are, in a half-car analysis,
given what a named unit's get, one joint fit, in a second pass of
:func:`railopt.assess.assess`: with one shared fit the errors of the vehicle's ratios cancel
as well, which a half-car standing for the carriage's bogie needs (sample-bridge: 8.30 /
8.53 against 9.27 / 9.05; each batch its own fit 6.35 / 5.53).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

#: Global properties compared between two batches (the geometry is exact; m_w is the
#: prior's in every batch).
UNIT_KEYS = ("k_p", "c_p", "k_s", "c_s", "m_b", "I_b")
#: The global whose level each part of the static axle load follows.
LOAD_KEYS = {"m_v": "k_s", "m_b": "m_b"}
#: Largest ρ (ln units) for two batches to be taken as one unit: one unit's two batches
#: 0.0022, two units 0.058-0.087 (docs/fleet.md, "One unit, unnamed").
SAME_UNIT_RMS = 0.01


@dataclass(frozen=True)
class UnitMatch:
    """Batches taken as one unit and put at one load level.

    Attributes
    ----------
    factors : tuple of float
        Multiplier of each line's statistics, the batch first, then the baselines.
    rms : float
        Largest ρ between the batch and a baseline (ln units).
    var_log : float
        Var of ln(1 − D) left by the uncertainty of the levels' difference.
    """

    factors: tuple
    rms: float
    var_log: float


def level_gap(a: dict, b: dict) -> tuple[float, float]:
    """Common log-ratio ``u`` of two sets of log-globals and the RMS ``ρ`` of the rest.

    Parameters
    ----------
    a, b : dict
        ``{key: ln θ}`` for the keys of :data:`UNIT_KEYS` (θ in SI units).

    Returns
    -------
    u, rho : float
        Mean of ``a − b`` over the shared keys and RMS of its deviations (ln units); NaN
        with fewer than four shared keys.
    """
    keys = [k for k in UNIT_KEYS if k in a and k in b]
    if len(keys) < 4:
        return float("nan"), float("nan")
    d = np.array([a[k] - b[k] for k in keys])
    u = float(d.mean())
    return u, float(np.sqrt(np.mean((d - u) ** 2)))


def _factor(vu, common: dict) -> float:
    """``P / P'`` of a line whose load parts move to the group's ``common`` log-globals."""
    p = sum(vu.load_parts.values())
    moved = sum(
        part * np.exp(common[LOAD_KEYS[k]] - vu.log_globals[LOAD_KEYS[k]])
        for k, part in vu.load_parts.items()
        if k in LOAD_KEYS
    )
    return p / (moved + vu.load_parts.get("m_w", 0.0))


def one_unit(a, b) -> bool:
    """True when two batches' vehicles (VehicleUncertainty) name no unit and their fitted
    globals differ by one factor only (ρ ≤ :data:`SAME_UNIT_RMS`)."""
    if any(v is None or not getattr(v, "log_globals", None) or v.unit for v in (a, b)):
        return False
    return bool(level_gap(a.log_globals, b.log_globals)[1] <= SAME_UNIT_RMS)


def match_levels(batch, baselines: Sequence, weights: Sequence[float]) -> UnitMatch | None:
    """Put a batch and its baselines at one load level when they are one unit.

    Parameters
    ----------
    batch : VehicleUncertainty or None
        The batch's (:mod:`railopt.vehicle_uncertainty`): its log-globals and load parts.
    baselines : sequence of VehicleUncertainty or None
    weights : sequence of float
        The runs of the batch, then of each baseline.

    Returns
    -------
    UnitMatch or None
        None unless every one of them carries its log-globals, none names a unit, and the
        batch is one unit with every baseline (ρ ≤ :data:`SAME_UNIT_RMS`).
    """
    group = [batch, *baselines]
    if not baselines or not all(one_unit(batch, b) for b in baselines):
        return None
    rho = max(level_gap(batch.log_globals, b.log_globals)[1] for b in baselines)
    w = np.asarray(weights, float)
    keys = set(LOAD_KEYS.values())
    if any(not keys <= v.log_globals.keys() for v in group):
        return None
    common = {k: float(w @ [v.log_globals[k] for v in group] / w.sum()) for k in keys}
    factors = tuple(_factor(v, common) for v in group)
    n = min(len([k for k in UNIT_KEYS if k in v.log_globals]) for v in group)
    load = sum(batch.load_parts.values())
    share = (load - batch.load_parts.get("m_w", 0.0)) / load
    return UnitMatch(factors, rho, float((share * rho) ** 2 * n / (n - 1)))


def log_globals(global_: dict) -> dict:
    """``{key: ln θ}`` of the keys of :data:`UNIT_KEYS` in a set of globals (SI units)."""
    return {k: float(np.log(global_[k])) for k in UNIT_KEYS if k in global_ and global_[k] > 0}


def infer_units(members: Sequence[tuple[str, dict]]) -> list[tuple[str, ...]]:
    """Groups of unnamed batches that are one unit by their fitted globals.

    A batch joins the first group with every member of which it is one unit (its fitted
    globals differ from theirs by one factor, the rest at most :data:`SAME_UNIT_RMS` RMS:
    :func:`level_gap`); groups of one are left out.

    Parameters
    ----------
    members : sequence of (name, globals)
        Each batch's name and fitted global properties (SI units), in the order to group
        them (healthy baselines first).
    """
    groups: list[list[tuple[str, dict]]] = []
    for name, glob in members:
        logs = log_globals(glob)
        for g in groups:
            if all(level_gap(logs, other)[1] <= SAME_UNIT_RMS for _, other in g):
                g.append((name, logs))
                break
        else:
            groups.append([(name, logs)])
    return [tuple(n for n, _ in g) for g in groups if len(g) > 1]


__all__ = [
    "LOAD_KEYS",
    "SAME_UNIT_RMS",
    "UNIT_KEYS",
    "UnitMatch",
    "infer_units",
    "level_gap",
    "log_globals",
    "match_levels",
    "one_unit",
]
