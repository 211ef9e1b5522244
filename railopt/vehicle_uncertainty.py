"""What the vehicle's uncertainty does to D: the part of its interval no run bootstrap sees.

A batch is recorded by one unit of a fleet whose globals are a few per cent from the
class reference. Its off-bridge records fix most of them (the fit of
:func:`railopt.calibration.globals.calibrate_fleet_globals`), but two things stay as
uncertain as the prior says (docs/fleet.md):

- scaling every mass, stiffness and damping of the vehicle by one factor leaves its
  accelerations unchanged, while the static axle loads, which turn the deck's deflection
  into a line, scale with it: the level is fixed only by the priors, to about
  ``UNIT_SD / √(number of priors)``;
- the wheelset mass enters the loads and nothing the bogies measure (but the track the
  batches share measures it between them: :mod:`railopt.wheelsets`).

So each batch carries ``Σ``, the covariance of ln φ (:data:`PHI_KEYS`), and the
sensitivities ``g = ∂ ln s / ∂ ln φ`` of its line's mid-span and area statistics ``s``:
those of a line proportional to 1 / (static axle load), :func:`load_gradient` (the
line's own finite differences check it: tests/test_fleet.py). With
``q = h / d`` the ratio of the pooled baseline statistic to the batch's (``D = 1 − q``)::

    Var(ln q) = Σ_ij c_i c_j g_iᵀ Cov(φ_i, φ_j) g_j,  c = −1 (batch), w_j / Σw (baselines)

where two batches of one named unit share the globals' errors (their joint fit's
covariance) and any other two are independent. A batch compared with baselines of its own unit keeps
little of it; one from another unit keeps it all.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from .calibration.globals import PHI_KEYS, phi_block
from .errors import RailoptError
from .properties import Properties, RunProperties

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
    #: ``{key: ln θ}`` of the batch's globals (:data:`railopt.unit_match.UNIT_KEYS`) and
    #: its mean static axle load in parts (``m_v / 4``, ``m_b / 2``, ``m_w``, kg), for
    #: :func:`railopt.unit_match.match_levels`; empty in analyses stored before them.
    log_globals: dict = field(default_factory=dict)
    load_parts: dict = field(default_factory=dict)
    #: Where ``grad`` came from: ``"load"`` (:func:`load_gradient`) or ``"line"`` (the
    #: line's own sigma-point differences, :func:`line_gradient`).
    sensitivity: str = "load"
    #: What its off-bridge axle differences say of its wheelsets' mass
    #: (:class:`railopt.wheelsets.WheelsetEvidence`), or None.
    wheelset: object | None = None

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
            "sensitivity_from": self.sensitivity,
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
    of D follow the batches' load levels with a correlation of 0.95-0.99 (docs/). The
    line's differences along each property alone were tried: large and erratic on short
    spans (intervals ±20 points on a 6 m culvert whose errors stayed under 1), with the
    refined properties; where the refinement is not applied the line's own sigma points
    are taken instead (:func:`line_gradient`, :func:`railopt.assess.analyse_batch`)."""
    parts = load_parts(props)
    total = sum(parts.values())
    grad = np.array([-parts.get(k, 0.0) / total for k in PHI_KEYS])
    return {w: grad for w in STATS}


def line_gradient(stats_at, cov: np.ndarray, floor: float = 1e-12) -> dict:
    """∂ ln s / ∂ ln φ of a line's statistics from sigma points of the posterior.

    Along each principal axis v_k of ``cov`` (variance λ_k) the statistics are taken at
    ln φ ± √λ_k v_k, ``d_k = (ln |s₊| − ln |s₋|) / 2``, and ``g = Σ_k d_k v_k / √λ_k``:
    then ``gᵀ cov g = Σ_k d_k²``, the variance the posterior gives the statistic to first
    order, with steps of the posterior's own size (along every axis of a noisy 8 m
    culvert's posterior the line moved linearly out to ±1 sd: docs/coverage.md). Axes
    with λ_k at most ``floor`` are skipped.

    Parameters
    ----------
    stats_at : callable
        ``stats_at(step)`` → ``{"mid": s, "area": s}`` at ln φ moved by ``step``
        (:data:`PHI_KEYS` order; the line's units).
    cov : ndarray (9, 9)
        Posterior covariance of ln φ.
    """
    lam, vec = np.linalg.eigh(np.asarray(cov, float))
    grad = {w: np.zeros(len(lam)) for w in STATS}
    for k in np.flatnonzero(lam > floor):
        step = np.sqrt(lam[k]) * vec[:, k]
        plus, minus = stats_at(step), stats_at(-step)
        for w in STATS:
            d = 0.5 * (np.log(abs(plus[w])) - np.log(abs(minus[w])))
            grad[w] += d * vec[:, k] / np.sqrt(lam[k])
    return grad


def load_parts(props: Properties) -> dict:
    """The mean static axle load in its mass parts, kg: ``m_v / 4`` (the runs' mean
    body mass), ``m_b / 2`` and ``m_w``."""
    g = props.global_
    m_v = float(np.mean([r.local["m_v"] for r in props.runs]))
    return {"m_v": m_v / 4, "m_b": g["m_b"] / 2, "m_w": g["m_w"]}


def for_batch(joint, unit, member, props: Properties, matchable=True) -> VehicleUncertainty:
    """A batch's :class:`VehicleUncertainty` from its fit's covariance and properties
    (without its log-globals unless ``matchable``: then never put at one load level with
    another batch, :func:`railopt.unit_match.match_levels`)."""
    from .unit_match import log_globals

    logs = log_globals(props.global_) if matchable else {}
    return VehicleUncertainty(
        joint, unit, member, load_gradient(props), log_globals=logs, load_parts=load_parts(props)
    )


def ratio_variance(
    batch: VehicleUncertainty | None,
    baselines: Sequence[VehicleUncertainty | None],
    weights: Sequence[float],
    what: str,
    without: Sequence[str] = (),
) -> float | None:
    """Var of ln(h / d) from the vehicles (module doc), the keys ``without`` left out
    (measured otherwise: :mod:`railopt.wheelsets`); None when a batch has none."""
    if batch is None or any(b is None for b in baselines):
        return None
    w = np.asarray(weights, float)
    terms = [(-1.0, batch)] + [(float(c), b) for c, b in zip(w / w.sum(), baselines, strict=True)]
    return _variance(terms, what, without)


def pooled_variance(
    baselines: Sequence[VehicleUncertainty | None],
    weights: Sequence[float],
    what: str,
    batch: VehicleUncertainty | None = None,
) -> float | None:
    """The part of :func:`ratio_variance` that every later batch of the site shares: Var
    of ln h, the pooled baselines' statistic, from their vehicles, less what ``batch``
    cancels of it (its covariance with them: a batch of a baseline's own unit shares its
    globals' errors, so its D does not carry them). At least 0."""
    if not baselines or any(b is None for b in baselines):
        return None
    w = np.asarray(weights, float)
    terms = [(float(c), b) for c, b in zip(w / w.sum(), baselines, strict=True)]
    var = _variance(terms, what)
    if batch is not None:
        g = batch.grad[what]
        var -= sum(c * float(g @ batch.cross(b) @ b.grad[what]) for c, b in terms)
    return max(var, 0.0)


def _variance(terms, what: str, without: Sequence[str] = ()) -> float:
    """Var of Σ cᵢ ln sᵢ over ``terms`` (cᵢ, VehicleUncertainty), ``without`` keys."""
    var = 0.0
    for ci, ui in terms:
        keep = np.array([k not in without for k in ui.keys], float)
        for cj, uj in terms:
            gi, gj = ui.grad[what] * keep, uj.grad[what] * keep
            var += ci * cj * float(gi @ ui.cross(uj) @ gj)
    return max(var, 0.0)


def line_sensitivities(batch, props, il, vehicle: VehicleUncertainty) -> VehicleUncertainty:
    """The vehicle's uncertainty with the line's own sensitivities (sigma points of its
    posterior, :func:`line_gradient`) in place of the static loads' model, for a batch
    whose vehicle ratios the within-bogie refinement did not pin (not applied, or only its
    prior's update: ``RefineResult.shown`` False).

    Why: the loads' model holds where the refinement has pinned the within-bogie physics;
    where it could not (sensor noise swamping the axles' off-bridge difference), what the
    posterior leaves of the ratios (k_s / m_v, k_p / m_b, ...) moves the line as well, on
    a short stiff span by several times the loads' share (docs/coverage.md, "Ratios not
    pinned"). The cross line of the batch (its λ, no bootstrap) is evaluated at the
    sigma points; without a cross line, a finite posterior or a line at every sigma
    point, the loads' model stays.
    """
    if "cross" not in il.lines or not np.all(np.isfinite(vehicle.cov)):
        return vehicle
    try:
        grad = line_gradient(cross_stats_at(batch, props, il), vehicle.cov)
    except (RailoptError, ValueError, np.linalg.LinAlgError):  # a sigma point the data refuse
        return vehicle
    if not all(np.all(np.isfinite(g)) for g in grad.values()):
        return vehicle
    return replace(vehicle, grad=grad, sensitivity="line")


def cross_stats_at(batch, props, il):
    """``stats_at(step)`` → ``{"mid", "area"}`` of the batch's cross line (m/N, m²/N) with
    ln φ of ``props`` moved by ``step`` (:data:`PHI_KEYS`): the carriage's inverse again,
    the line at ``il``'s λ and dynamic loads, no bootstrap."""
    from .influence import mr_il
    from .profiles import profile_batch

    lam = {k: v for k, v in il.lam.items() if k in ("raw", "cross") and np.isscalar(v)}
    dynamic = bool(il.lam.get("dynamic_loads", 0.0))
    L = batch.site.bridge_length_m

    def stats_at(step):
        ap = profile_batch(batch, perturbed(props, step), "carriage")
        line = mr_il(
            ap, L, routes=("cross",), lam=lam, n_boot=0, solver="numpy", dynamic_loads=dynamic
        ).lines["cross"]
        return {"mid": line.mid, "area": line.area}

    return stats_at


__all__ = [
    "VehicleUncertainty",
    "cross_stats_at",
    "for_batch",
    "line_gradient",
    "line_sensitivities",
    "load_parts",
    "load_gradient",
    "perturbed",
    "pooled_variance",
    "ratio_variance",
]
