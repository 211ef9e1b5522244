"""The wheelsets' mass from the track the batches share.

The wheelset mass ``m_w`` enters nothing the bogies measure, yet it is a sixth of the
static axle load that turns the deck's deflection into a line: a batch from a unit whose
wheelsets are 10 % heavier than its baseline's reads D about 1.6 points low. Off the
bridge the two axles of a bogie pass every point of the track, so their APs differ by the
track's deflection under the difference of their dynamic loads alone, ``r_A − r_B =
c (ΔQ_A − ΔQ_B)`` (:func:`railopt.influence.track_compliance`), and the track is the
site's, the same for every batch on it (:func:`railopt.damage.same_track`).

Why: the wheelsets' inertia. The refinement (:mod:`railopt.refine`) frees the primary
suspension's stiffness, whose compliance error is in series with the track's and adds to
``y`` a term of the same flat shape as ``c`` times the primary force: that part of the fit
is taken by ``k_p``. What only the compliance can explain is the inertia part of the loads,
``−m_w r̈``, whose true size is ``c m_w,true`` while the analysis writes ``c m_w``; so the
refined ``c`` reads the track's times ``m_w,true / m_w``. Measured (docs/coverage.md,
"Wheelsets from the track"): with every other global true, ``c`` without the refinement
does not move with the analysis's m_w, with it it does, by most of the ratio; one unit
with 15 % heavier wheelsets, every draw alike, raises ``c`` by 8 %. The evidence is
therefore only as strong as that inertia part: a batch whose wheelsets make a share ``s``
of the load difference's energy (:meth:`WheelsetEvidence.inertia_share`; it falls steeply
with speed: a hundredth of a per cent at 8-12 m/s on the 6 m culvert, a third of one at
25-35 m/s) measures ``ln c`` to ``WHEELSET_MODEL_KAPPA / √s``, what the model errors of the
track and vehicle leave on that part.

Used only between a batch and baselines on its own track (:func:`railopt.damage.damage`
keeps those where there are any; pooled baselines of other tracks keep the prior). Where a
batch's compliance differs from a baseline's by more than the model allows
(:data:`MAX_PRIOR_Z` sds: the track itself changed, frozen ballast, a renewal), nothing is
moved and the prior stays, said in the indicators' note.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .calibration.globals import PHI_KEYS
from .influence.constants import MIN_COMPLIANCE_R2
from .influence.filters import band_limited_rows
from .influence.references import offbridge_references, offbridge_rows

#: Sd of ln c about ln(m_w,true / m_w) between batches on one track that no run scatter
#: explains, times the root of the batch's inertia share (the largest of the samples',
#: the clean scenarios' and their fresh draws' fits, rounded up): docs/seeds.md, "The
#: wheelsets' evidence over the draws", and docs/coverage.md, "Wheelsets from the track".
WHEELSET_MODEL_KAPPA = 0.009
#: Largest difference of a baseline's ln c from the batch's, in the sds the model gives
#: it (priors and evidence), before the track, not the wheelsets, is blamed.
MAX_PRIOR_Z = 3.5
_MW = PHI_KEYS.index("m_w")


@dataclass(frozen=True, eq=False)
class WheelsetEvidence:
    """One batch's off-bridge axle differences, in the sums its compliance is fitted from.

    Attributes
    ----------
    sums : ndarray (n_runs, 4)
        Per run, over its bogies' off-bridge rows (band-limited, drift projected out):
        ``y·y, y·q, q·q, q_w·q_w`` with ``y = r_A − r_B`` (m), ``q = ΔQ_A − ΔQ_B`` (N)
        and ``q_w`` the wheelsets' inertia part of ``q``.
    """

    sums: np.ndarray

    def compliance(self, runs=None) -> float:
        """Least-squares ``c`` of ``y ≈ c q`` over ``runs`` (all), m/N."""
        _, yq, qq, _ = self.sums.sum(0) if runs is None else self.sums[runs].sum(0)
        return float(yq / qq)

    def r2(self) -> float:
        """Share of ``y`` the compliance explains."""
        yy, yq, qq, _ = self.sums.sum(0)
        return float(yq**2 / (qq * yy)) if yy > 0 and qq > 0 else 0.0

    def inertia_share(self) -> float:
        """Share of ``q·q`` that the wheelsets' inertia ``q_w·q_w`` makes."""
        _, _, qq, ww = self.sums.sum(0)
        return float(ww / qq) if qq > 0 else 0.0

    def model_variance(self) -> float:
        """Variance of ln c the model errors leave on the inertia part (module doc)."""
        return WHEELSET_MODEL_KAPPA**2 / self.inertia_share()

    def leave_one_out(self) -> np.ndarray:
        """The compliance of all runs but one, for each run, m/N."""
        n = len(self.sums)
        return np.array([self.compliance(np.delete(np.arange(n), i)) for i in range(n)])

    def log_variance(self) -> float:
        """Jackknife variance of ln c over the runs (0 with fewer than 3)."""
        n = len(self.sums)
        if n < 3:
            return 0.0
        loo = np.log(self.leave_one_out())
        return float((n - 1) / n * np.sum((loo - loo.mean()) ** 2))


def wheelset_evidence(profiles, bridge_length_m: float, m_w: float, band_hz: float | None):
    """A batch's :class:`WheelsetEvidence` from its profiles (with the dynamic loads of
    an analysis the refinement pinned), or None without off-bridge rows, with fewer than
    three runs, a compliance (of all runs, or of all but one) that is not positive or one
    that explains less than MIN_COMPLIANCE_R2 of the axles' difference.

    Parameters
    ----------
    profiles : BatchProfiles
    bridge_length_m : float
    m_w : float
        The analysis's wheelset mass, kg.
    band_hz : float or None
        The vehicle's band (:func:`railopt.calibration.globals.vehicle_band_hz`), the
        refinement's.
    """
    kept, files = [], []
    for r in offbridge_references(profiles, bridge_length_m):
        rows = offbridge_rows(r, bridge_length_m) if r.has_dynamic_loads else None
        if rows is None:
            continue
        m, Qn = rows
        wavelength = None if band_hz is None else r.speed_mps / band_hz
        # The inertia part −m_w r̈ per unit m_w on the scan grid (r̈ = v² r″; nothing
        # where a neighbour has no data).
        acc = [np.gradient(np.gradient(a, r.h), r.h) for a in (r.r_a, r.r_b)]
        q_w = np.nan_to_num(-(r.speed_mps**2) * (acc[0] - acc[1]))
        y_q_w = np.vstack([r.r_a - r.r_b, r.dq_a - r.dq_b, q_w])[:, m]
        kept.append((y_q_w, r.x[m], wavelength, Qn))
        files.append(r.file)
    per_run: dict[str, np.ndarray] = {}
    filtered = band_limited_rows([k[:3] for k in kept])
    for values, (*_, Qn), f in zip(filtered, kept, files, strict=True):
        y, q, q_w = (v - Qn @ (Qn.T @ v) for v in values)
        q_w *= m_w
        per_run[f] = per_run.get(f, 0.0) + np.array([y @ y, y @ q, q @ q, q_w @ q_w])
    if len(per_run) < 3:
        return None
    ev = WheelsetEvidence(np.array(list(per_run.values())))
    # Its log and jackknife need every leave-one-out compliance positive (else no evidence:
    # a NaN would pass silently into D).
    ok = ev.compliance() > 0 and ev.leave_one_out().min() > 0 and np.isfinite(ev.log_variance())
    ok = ok and ev.r2() >= MIN_COMPLIANCE_R2  # the loads explain the difference
    ok = ok and ev.inertia_share() > 0  # the evidence is the inertia's (module doc)
    return ev if ok else None


@dataclass(frozen=True)
class WheelsetLevels:
    """The wheelsets of a batch and its baselines, measured against each other.

    Attributes
    ----------
    mu : ndarray
        Posterior ln(m_w / analysis m_w) of each line, the batch first.
    cov : ndarray
        Its posterior covariance.
    factors : tuple of float
        ``P / P'`` of each line's statistics (1 where not applied).
    shares : tuple of float
        ``∂ ln P' / ∂μ = m_w κ / P'`` of each line.
    applied : bool
    note : str
        Why not, where not applied.
    evidence_sd : tuple of float
        Sd of each line's measured ln c (its runs' jackknife and the model's
        ``WHEELSET_MODEL_KAPPA / √s``): how much its track says.
    """

    mu: np.ndarray
    cov: np.ndarray
    factors: tuple
    shares: tuple
    applied: bool
    note: str = ""
    evidence_sd: tuple = ()

    def var_log(self, weights: Sequence[float]) -> float:
        """Var of ln(h / d) from the wheelsets' posterior, h the baselines pooled with
        ``weights`` (their runs), d the batch."""
        w = np.asarray(weights, float)
        v = -np.r_[-1.0, w / w.sum()] * np.asarray(self.shares)
        return float(max(v @ self.cov @ v, 0.0))


def _prior(vehicles) -> np.ndarray:
    """Prior covariance of ln m_w over the lines' vehicles (their cross-covariances)."""
    n = len(vehicles)
    P = np.array([[vehicles[i].cross(vehicles[j])[_MW, _MW] for j in range(n)] for i in range(n)])
    return P + 1e-12 * np.eye(n)  # one named unit's batches share one m_w


def _posterior(r, var, P) -> tuple[np.ndarray, np.ndarray]:
    """Posterior mean and covariance of μ in the module doc's model (γ marginalised), from
    the observed ``r = ln c``, their variances ``var`` and the prior ``P``."""
    n, w = len(r), 1.0 / var
    # Unknowns [γ, μ]; observations r = γ + μ + ε; prior on μ only.
    J = np.hstack([np.ones((n, 1)), np.eye(n)])
    H = J.T @ (J * w[:, None])
    H[1:, 1:] += np.linalg.inv(P)
    cov = np.linalg.inv(H)
    theta = cov @ (J.T @ (w * r))
    return theta[1:], cov[1:, 1:]


def wheelset_levels(vehicles: Sequence) -> WheelsetLevels | None:
    """Posterior of the wheelsets' masses of a batch and its baselines (module doc).

    Parameters
    ----------
    vehicles : sequence of VehicleUncertainty
        The batch's, then each baseline's, each with its ``wheelset`` evidence and its
        ``load_parts`` (kg).

    Returns
    -------
    WheelsetLevels or None
        None when a line lacks either.
    """
    evs = [getattr(v, "wheelset", None) for v in vehicles]
    if len(vehicles) < 2 or any(e is None for e in evs):
        return None
    if any("m_w" not in v.load_parts for v in vehicles):
        return None
    P = _prior(vehicles)
    loads = np.array([sum(v.load_parts.values()) for v in vehicles])
    m_w = np.array([v.load_parts["m_w"] for v in vehicles])
    r = np.log([e.compliance() for e in evs])
    var = np.array([e.log_variance() + e.model_variance() for e in evs])
    mu, cov = _posterior(r, var, P)
    sd = tuple(float(v) for v in np.sqrt(var))
    if np.ptp(m_w) > 1e-9 * m_w.mean():
        # The batches give their units' own wheelset masses: those are taken as known
        # (a user's weighing beats a ratio measured to a few per cent).
        note = "the batches give their units' wheelset masses; those stand"
        return WheelsetLevels(mu, cov, (1.0,) * len(mu), tuple(m_w / loads), False, note, sd)
    # Each baseline's compliance against the batch's, in the sds the model gives it.
    z = (r[1:] - r[0]) / np.sqrt(np.diag(P)[1:] + P[0, 0] - 2 * P[0, 1:] + var[1:] + var[0])
    if np.any(np.abs(z) > MAX_PRIOR_Z):
        note = (
            "the off-bridge track compliances of the batch and a baseline differ by "
            f"{100 * (np.exp(np.max(np.abs(r[1:] - r[0]))) - 1):.0f} %, more than a fleet's "
            "wheelsets could: the track changed between them; the wheelsets' masses are "
            "left at the prior"
        )
        return WheelsetLevels(mu, cov, (1.0,) * len(mu), tuple(m_w / loads), False, note, sd)
    moved = loads + m_w * (np.exp(mu) - 1)
    factors, shares = tuple(loads / moved), tuple(m_w * np.exp(mu) / moved)
    return WheelsetLevels(mu, cov, factors, shares, True, "", sd)
