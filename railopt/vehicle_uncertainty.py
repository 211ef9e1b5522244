"""What the vehicle's uncertainty does to D: the part of its interval no run bootstrap sees.

A batch is recorded by one unit of a fleet whose globals are a few per cent from the
class reference. Its off-bridge records fix most of them (the fit of
:func:`railopt.calibration.globals.calibrate_fleet_globals`), but two things stay as
uncertain as the prior says (docs/fleet.md):

- scaling every mass, stiffness and damping of the vehicle by one factor leaves its
  accelerations unchanged, while the static axle loads, which turn the deck's deflection
  into a line, scale with it: the level is fixed only by the priors, to about
  ``UNIT_SD / √(number of priors)``;
- the wheelset mass enters the loads and nothing the bogies measure.

So each batch carries ``Σ``, the covariance of ln φ (:data:`PHI_KEYS`), and the
sensitivities ``g = ∂ ln s / ∂ ln φ`` of its line's mid-span and area statistics ``s``:
those of a line proportional to 1 / (static axle load), :func:`load_gradient` (the
finite differences of the line itself, :func:`sensitivities`, check it). With
``q = h / d`` the ratio of the pooled baseline statistic to the batch's (``D = 1 − q``)::

    Var(ln q) = Σ_ij c_i c_j g_iᵀ Cov(φ_i, φ_j) g_j,  c = −1 (batch), w_j / Σw (baselines)

where two batches of one named unit share the globals' errors (their joint fit's
covariance) and any other two are independent. A batch compared with baselines of its own unit keeps
little of it; one from another unit keeps it all.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from .calibration.globals import PHI_KEYS, phi_block
from .properties import Properties, RunProperties

#: Step of the finite differences in ln φ without a covariance (the line is smooth in
#: the properties), and the shortest step along a principal axis of one.
FD_STEP = 0.02
MIN_STEP = 0.002
#: Statistics of a line whose sensitivities are kept (D1: mid-span, D2: area).
STATS = ("mid", "area")


@dataclass(frozen=True, eq=False)
class VehicleUncertainty:
    """One batch's vehicle covariance and the sensitivities of its line to it.

    Attributes
    ----------
    joint : ndarray
        Joint covariance of ln φ of the fit the batch's globals came from
        (:func:`railopt.calibration.globals.phi_block` lays it out); dimensionless.
    unit : str or None
        The named unit whose globals this batch shares with others (None: its own fit).
    member : int or None
        The batch's place in ``joint`` (None: a batch of the unit outside its fit, whose
        levels are taken as the first member's, uncorrelated with the others').
    grad : dict
        ``{"mid": g, "area": g}``, ∂ ln s / ∂ ln φ per key of :data:`PHI_KEYS`.
    """

    joint: np.ndarray
    unit: str | None
    member: int | None
    grad: dict
    keys: tuple = PHI_KEYS

    @property
    def cov(self) -> np.ndarray:
        """Covariance of this batch's ln φ (9, 9)."""
        return phi_block(self.joint, self.member or 0, self.member or 0)

    def cross(self, other: VehicleUncertainty) -> np.ndarray:
        """Cov(ln φ of this batch, ln φ of ``other``): the joint fit's where both are in
        it, the shared globals' where one is not, none between units."""
        if other is self:
            return self.cov
        if self.unit is None or self.unit != other.unit:
            return np.zeros((len(self.keys), len(self.keys)))
        if self.member is not None and other.member is not None:
            return phi_block(self.joint, self.member, other.member)
        out = np.zeros((len(self.keys), len(self.keys)))
        out[:7, :7] = self.cov[:7, :7]
        return out

    def sd_log(self, what: str) -> float:
        """Sd of ln s from this batch's vehicle alone."""
        g = self.grad[what]
        return float(np.sqrt(max(g @ self.cov @ g, 0.0)))

    def to_json(self) -> dict:
        sd = np.sqrt(np.clip(np.diag(self.cov), 0, None))
        return {
            "unit": self.unit,
            "sd_percent": dict(zip(self.keys, map(float, 100 * sd), strict=True)),
            "sensitivity": {
                w: dict(zip(self.keys, map(float, g), strict=True)) for w, g in self.grad.items()
            },
            "line_sd_percent": {w: 100 * self.sd_log(w) for w in STATS},
        }


def perturbed(props: Properties, step: np.ndarray) -> Properties:
    """The properties with ln φ moved by ``step`` (:data:`PHI_KEYS` order): the globals,
    and the levels of every run's m_v and I_v."""
    f = dict(zip(PHI_KEYS, np.exp(np.asarray(step, float)), strict=True))
    glob = {k: v * float(f.get(k, 1.0)) for k, v in props.global_.items()}
    runs = tuple(
        RunProperties(
            r.file, {k: v * float(f.get(k, 1.0)) for k, v in r.local.items()}, r.speed_mps
        )
        for r in props.runs
    )
    return replace(props, global_=glob, runs=runs)


def load_gradient(props: Properties) -> dict:
    """∂ ln s / ∂ ln φ of a line that scales as the inverse of the mean static axle load
    P = m̄_v / 4 + m_b / 2 + m_w (per axle, the runs' mean body mass): −(share of each
    mass in P), the same for every statistic. Along the uniform scaling of the vehicle
    this is what the line does (tests/test_fleet.py), and on the blind tests the errors
    of D follow the batches' load levels with a correlation of 0.95-0.99 (docs/); the
    line's differenced sensitivities (:func:`sensitivities`) to the ratios the fit fixes
    are large and erratic on short spans, where D's errors are not."""
    g = props.global_
    m_v = float(np.mean([r.local["m_v"] for r in props.runs]))
    parts = {"m_v": m_v / 4, "m_b": g["m_b"] / 2, "m_w": g["m_w"]}
    total = sum(parts.values())
    grad = np.array([-parts.get(k, 0.0) / total for k in PHI_KEYS])
    return {w: grad for w in STATS}


def directions(cov: np.ndarray | None) -> list[np.ndarray]:
    """The steps in ln φ along which the line is differenced: the principal axes of the
    batch's covariance, each one sd long (at least :data:`MIN_STEP`): the properties move
    together as the fit lets them (k_s with m_v, ...), where a move of one alone would
    leave the vehicle the fit found and test the line far from it. Without a covariance,
    :data:`FD_STEP` along each key."""
    n = len(PHI_KEYS)
    if cov is None:
        return [FD_STEP * e for e in np.eye(n)]
    lam, vec = np.linalg.eigh(0.5 * (cov + cov.T))
    return [max(np.sqrt(max(lv, 0.0)), MIN_STEP) * vec[:, i] for i, lv in enumerate(lam)]


def sensitivities(
    batch,
    props: Properties,
    il,
    model: str = "carriage",
    route: str = "cross",
    cov: np.ndarray | None = None,
):
    """∂ ln s / ∂ ln φ of the batch's line for s in :data:`STATS`.

    Differenced along :func:`directions` (one line each) and put back on the keys: with
    steps δ_i (orthogonal) and changes Δ_i of ln s, ``g = Σ_i Δ_i δ_i / |δ_i|²``.

    Parameters
    ----------
    batch : Batch
    props : Properties  the properties the line was computed with
    il : InfluenceLine  the batch's line (its λ is kept, so only the vehicle moves)
    model : str  analysis model
    route : str  the profile-free route whose line is differenced
    cov : ndarray (9, 9), optional  the batch's covariance of ln φ
    """
    from .influence import mr_il
    from .profiles import profile_batch

    L = float(batch.site.bridge_length_m)
    # λ and the track's compliance held: only the vehicle moves.
    keep = (route, "raw", "track_compliance", "track_compliance_r2", "dynamic_loads")
    fixed = {k: il.lam[k] for k in keep if k in il.lam}

    def stats(p):
        line = mr_il(
            profile_batch(batch, p, model),
            L,
            routes=(route,),
            n_boot=0,
            lam=fixed,
            site_id=batch.site.id,
        ).lines[route]
        return np.array([getattr(line, w) for w in STATS])

    s0 = stats(props)
    grads = np.zeros((len(STATS), len(PHI_KEYS)))
    for step in directions(cov):
        change = np.log(stats(perturbed(props, step)) / s0)
        grads += change[:, None] * step[None, :] / float(step @ step)
    return {w: grads[i] for i, w in enumerate(STATS)}


def ratio_variance(
    batch: VehicleUncertainty | None,
    baselines: Sequence[VehicleUncertainty | None],
    weights: Sequence[float],
    what: str,
) -> float | None:
    """Var of ln(h / d) from the vehicles (module doc); None when a batch has none."""
    if batch is None or any(b is None for b in baselines):
        return None
    w = np.asarray(weights, float)
    terms = [(-1.0, batch)] + [(float(c), b) for c, b in zip(w / w.sum(), baselines, strict=True)]
    var = 0.0
    for ci, ui in terms:
        for cj, uj in terms:
            var += ci * cj * float(ui.grad[what] @ ui.cross(uj) @ uj.grad[what])
    return max(var, 0.0)


__all__ = [
    "VehicleUncertainty",
    "load_gradient",
    "perturbed",
    "ratio_variance",
    "sensitivities",
]
