"""Within-bogie refinement: the two axles of a bogie must see the same rail off the bridge.

The fleet self-calibration (:mod:`railopt.calibration.problem`) makes the runs of a
batch agree with each other, axle by axle. It cannot see what every run gets wrong
alike, and the cross MR-IL (:mod:`railopt.influence`) is sensitive to exactly that: an
error of the vehicle model (the body's force on the bogie, the suspensions) reaches the
two axles of a bogie at different times when they pass one position, so it does not
cancel in their difference. On a second configuration of the blind test (15 m span,
rough track) a 0.34 % error of the batch's body-mass level moved D by up to 1.8 points.

The check used here is exact physics: off the bridge, axle A at x and axle B at x (a
time d/v later) roll over the same rail, so their APs differ only by the track's
compliance times the difference of their dynamic loads (:func:`~railopt.apparent_profile.
dynamic_wheel_loads`), plus each run's drift polynomial. The refinement minimises the
rest, over every run and bogie of the batch::

    min over z   Σ_runs Σ_bogies ‖P⊥ B (r_A − r_B − c (ΔQ_A − ΔQ_B))‖²   (c by least squares)

with ``B`` the low-pass at the vehicle's band, twice its highest natural frequency at the
run's speed (:func:`~railopt.influence.band_limited`): the vehicle's errors are there,
while sensor noise passed straight into the AP fills the band above it.

with z the log-scales of the global properties :data:`REFINE_GLOBALS` and one level
factor per body property (``m_v``, ``I_v``: the ratios between runs stay the
calibration's). Held: ``m_b`` (scaling every mass, stiffness and damping alike leaves the
APs unchanged, so one of them must be; the bogie mass is the best known), ``m_w`` (it
only enters the loads) and the geometry. Solved by ``scipy.optimize.least_squares``
(trust-region reflective, forward-difference Jacobian, the last one spared:
:mod:`railopt.calibration.lsq`; bounded to ±:data:`MAX_LOG_SCALE`);
kept only where it lowers the residual and the refined properties let the compliance
explain at least :data:`~railopt.influence.MIN_COMPLIANCE_R2` of the difference.

With the calibration's posterior as a prior (``prior_cov``, what ``assess`` passes), the
refinement is that prior's update instead (:func:`prior_update`): the data-only optimum,
weighed by the independent rows of its residual against the prior, linearised there.
It is applied even where the compliance does not explain the difference (sensor noise:
``shown`` False); its posterior then goes into the batch's interval with the line's own
sensitivities (:func:`railopt.assess.analyse_batch`). On the noisy fleet scenarios this
took the largest error from 2.7-10.4 to 1.4-5.7 points, the intervals holding and
narrower (``docs/coverage.md``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .apparent_profile import DriftFit
from .batch import Batch
from .calibration.globals import FIT_TOL, PHI_KEYS, vehicle_band_hz
from .calibration.lsq import forward_difference, least_squares
from .influence import (
    CROSS_MARGIN_M,
    MIN_COMPLIANCE_R2,
    compliance_fit,
    offbridge_differences,
    offbridge_references,
)
from .influence.references import offbridge_rows, projected_differences
from .profiles import BatchProfiles, profile_batch, run_inverse
from .properties import Properties, RunProperties

#: Global properties the refinement rescales (see module doc for those it holds).
REFINE_GLOBALS = ("k_p", "c_p", "k_s", "c_s", "I_b")
#: Bound on every log-scale: the refinement corrects a calibration, it does not replace it.
MAX_LOG_SCALE = 0.25
#: Relative step of the forward differences in the log-scales (scipy's ``diff_step``).
DIFF_STEP = 1e-3
#: Least off-bridge track (m, per run and bogie, on average) for the refinement to run.
MIN_OFFBRIDGE_M = 20.0
#: Rows this close to an abutment are left out (rail continuity; as the cross route).
ABUTMENT_MARGIN_M = CROSS_MARGIN_M


@dataclass(frozen=True)
class RefineResult:
    """Outcome of :func:`refine_bogie`.

    Attributes
    ----------
    properties : Properties
        The refined properties (the input ones when ``applied`` is False).
    applied : bool
    r2_before, r2_after : float
        Share of the off-bridge within-bogie difference explained by the track
        compliance times the dynamic loads, before and after.
    scales : dict
        Factor applied to each refined property (1 for none).
    nfev : int
        Residual evaluations.
    message : str
    shown : bool
        The data show the physics the refinement relies on: the track compliance explains
        at least :data:`~railopt.influence.MIN_COMPLIANCE_R2` of the difference after it.
        Where they do not (sensor noise), a refinement with a prior is still applied, as
        the prior's update, and ``cov`` says how much it pinned.
    cov : ndarray (9, 9) or None
        Posterior covariance of ln φ (:data:`~railopt.calibration.globals.PHI_KEYS`) after
        the refinement, where it had a prior (None otherwise).
    effective_rows : float
        Independent rows of the differences (their count over the residual's correlation
        length), which weigh the data against the prior; NaN without a prior.
    """

    properties: Properties
    applied: bool
    r2_before: float
    r2_after: float
    scales: dict
    nfev: int
    message: str
    shown: bool = False
    cov: np.ndarray | None = None
    effective_rows: float = float("nan")

    def to_json(self) -> dict:
        def num(v):
            return None if not np.isfinite(v) else float(v)

        return {
            "applied": self.applied,
            "shown": self.shown,
            "with_prior": self.cov is not None,
            "effective_rows": num(self.effective_rows),
            "r2_before": num(self.r2_before),
            "r2_after": num(self.r2_after),
            "scales": self.scales,
            "nfev": self.nfev,
            "message": self.message,
        }


def correlation_length(r: np.ndarray) -> float:
    """Integrated autocorrelation time of ``r`` in samples, ``1 + 2 Σ ρ_k`` summed up to
    the first lag where ρ_k ≤ 0 (at least 1): ``len(r)`` over it is the number of
    independent samples ``r`` holds."""
    r = np.asarray(r, float) - np.mean(r)
    n = len(r)
    if n < 3 or not np.any(r):
        return 1.0
    f = np.fft.rfft(r, 2 * n)
    acf = np.fft.irfft(f * np.conj(f))[:n]
    rho = acf[1:] / acf[0]
    stop = int(np.argmax(rho <= 0)) if np.any(rho <= 0) else len(rho)
    return max(1.0, 1.0 + 2.0 * float(rho[:stop].sum()))


def effective_rows(residual: np.ndarray, lengths) -> float:
    """Independent rows of the stacked residual: each (run, bogie) block's length over
    its correlation length (:func:`correlation_length`), summed."""
    blocks = np.split(np.asarray(residual, float), np.cumsum(lengths)[:-1])
    return float(sum(len(b) / correlation_length(b) for b in blocks if len(b)))


def prior_update(z0, residual, jac, n_eff: float, prior_cov, names):
    """The refinement's log-scales and ln φ's posterior with the calibration's posterior
    as the prior, linearised at the data-only optimum ``z0``.

    The data term is ``‖r(z)‖² n_eff / ‖r(z0)‖²``: its noise taken as the residual at
    ``z0`` spread over ``n_eff`` independent rows. The prior of the refined log-scales is
    the calibration's, given the held properties (m_b, m_w): its precision's block.

    Parameters
    ----------
    z0 : ndarray  data-only optimum of the log-scales of ``names``
    residual, jac : ndarray  the residual at ``z0`` and its Jacobian in the log-scales
    n_eff : float  independent rows of the residual (:func:`effective_rows`)
    prior_cov : ndarray (9, 9)  covariance of ln φ (PHI_KEYS order) of the calibration
    names : sequence of str  the refined properties, each one of PHI_KEYS

    Returns
    -------
    z : ndarray  the posterior mode of the log-scales
    cov : ndarray (9, 9)  posterior covariance of ln φ
    """
    idx = [PHI_KEYS.index(k) for k in names]
    precision = np.linalg.pinv(np.asarray(prior_cov, float))
    p_zz = precision[np.ix_(idx, idx)]
    w = n_eff / max(float(residual @ residual), 1e-300)
    info = w * jac.T @ jac
    z = z0 - np.linalg.solve(info + p_zz, p_zz @ z0)
    full = precision.copy()
    full[np.ix_(idx, idx)] += info
    return z, np.linalg.pinv(full)


def _scaled(props: Properties, z: np.ndarray, keys: tuple[str, ...], local_keys) -> Properties:
    glob = dict(props.global_)
    for k, zk in zip(keys, z, strict=False):
        glob[k] = glob[k] * float(np.exp(zk))
    f = dict(zip(local_keys, np.exp(z[len(keys) :]), strict=True))
    runs = tuple(
        RunProperties(
            r.file, {k: v * float(f.get(k, 1.0)) for k, v in r.local.items()}, r.speed_mps
        )
        for r in props.runs
    )
    return replace(props, global_=glob, runs=runs)


def _differences(batch: Batch, props: Properties, analysis: str):
    """Off-bridge within-bogie differences over every run and bogie, the off-bridge
    track per run and bogie (m), and the profiles they come from."""
    L = float(batch.site.bridge_length_m)
    profiles = profile_batch(batch, props, analysis)
    refs = offbridge_references(profiles, L)
    y, q = offbridge_differences(refs, L, ABUTMENT_MARGIN_M, band_hz=vehicle_band_hz(batch))
    return y, q, len(y) * refs[0].h / max(len(refs), 1), profiles


class _OffbridgeMap:
    """:func:`_differences` at trial properties, with what depends on the positions alone
    taken once: each run's drift fit and measured states, the rows of each run and bogie
    and their nuisance basis (the refinement holds the speeds and the geometry, hence the
    positions).

    Why: the inverse of each run is all that changes from one trial to the next; the
    rest cost as much again (1.5 s of the 2.8 s of a 10-run batch's refinement).

    Parameters
    ----------
    batch : Batch
    profiles : BatchProfiles
        The batch's profiles at the calibrated properties (its positions).
    analysis : str
    """

    def __init__(self, batch: Batch, profiles: BatchProfiles, analysis: str):
        self.batch, self.analysis = batch, analysis
        L = float(batch.site.bridge_length_m)
        self.x = [r.x for r in profiles.runs]
        self.drift = [DriftFit(r.t, r.x) for r in profiles.runs]
        self.states = [None] * len(profiles.runs)  # each run's measured states, once
        refs = offbridge_references(profiles, L)
        n = len(profiles.runs)
        band = vehicle_band_hz(batch)
        # (run, axle A, axle B, scan positions, low-pass wavelength, nuisance basis)
        self.rows = []
        for j, ref in enumerate(refs):
            rows = offbridge_rows(ref, L, ABUTMENT_MARGIN_M)
            if rows is not None:
                a = 2 * (j // n)  # offbridge_references: bogie by bogie, runs in order
                self.rows.append((j % n, a, a + 1, ref.x[rows[0]], ref.speed_mps / band, rows[1]))
        #: Rows of each (run, bogie) in the stacked differences, in order.
        self.lengths = [len(xs) for _, _, _, xs, _, _ in self.rows]

    def __call__(self, props: Properties) -> tuple[np.ndarray, np.ndarray]:
        """``y, q`` of :func:`offbridge_differences` at ``props``."""
        runs = []
        for i, fit in enumerate(self.drift):
            ap, dq, _, self.states[i] = run_inverse(
                self.batch, props, i, self.analysis, states=self.states[i]
            )
            runs.append((ap - fit(ap), dq))
        kept = []
        for i, a, b, xs, wavelength, Qn in self.rows:
            (ap, dq), x = runs[i], self.x[i]
            y = np.interp(xs, x[a], ap[a]) - np.interp(xs, x[b], ap[b])
            q = np.interp(xs, x[a], dq[a]) - np.interp(xs, x[b], dq[b])
            kept.append((np.vstack([y, q]), xs, wavelength, Qn))
        return projected_differences(kept)


def refine_bogie(
    batch: Batch,
    props: Properties,
    analysis: str = "carriage",
    keys: tuple[str, ...] = REFINE_GLOBALS,
    max_nfev: int = 60,
    prior_cov: np.ndarray | None = None,
) -> RefineResult:
    """Refine a batch's calibrated properties on the within-bogie agreement (module doc).

    Parameters
    ----------
    batch : Batch
    props : Properties
        The calibrated properties (globals and per-run masses and speeds).
    analysis : str
        Analysis model whose APs are compared (the refinement needs two axles per bogie).
    keys : tuple of str
        Global properties to rescale.
    max_nfev : int
        Budget of residual evaluations of the least-squares solver.
    prior_cov : ndarray (9, 9), optional
        Covariance of ln φ (PHI_KEYS order) of the calibration: the refinement is then its
        update (:func:`prior_update`), applied also where the data do not show the
        within-bogie physics (``shown`` False), and ``cov`` of the result is the posterior.

    Returns
    -------
    RefineResult
    """
    local_keys = tuple(props.runs[0].local) if props.runs else ()
    nz = len(keys) + len(local_keys)
    ones = {k: 1.0 for k in (*keys, *local_keys)}
    y, q, metres, profiles = _differences(batch, props, analysis)
    if metres < MIN_OFFBRIDGE_M:
        return RefineResult(
            props,
            False,
            float("nan"),
            float("nan"),
            ones,
            0,
            f"{metres:.0f} m of off-bridge track per bogie (at least {MIN_OFFBRIDGE_M:.0f})",
        )
    r2_0 = compliance_fit(y, q)[1]
    # The differences at each trial z, kept: the solver starts where y, q were taken and
    # the refined properties are one of its trials (each costs the inverse of every run).
    seen = {np.zeros(nz).tobytes(): (y, q)}
    at = _OffbridgeMap(batch, profiles, analysis)

    def differences_at(z):
        key = np.asarray(z, dtype=float).tobytes()
        if key not in seen:
            seen[key] = at(_scaled(props, z, keys, local_keys))
        return seen[key]

    def residual(z):
        yz, qz = differences_at(z)
        if len(yz) != len(y) or not np.isfinite(yz + qz).all():  # the rows must not change
            return np.full(len(y), 1e3)
        return compliance_fit(yz, qz)[2] * 1e6  # µm

    try:
        sol = least_squares(
            residual,
            np.zeros(nz),
            forward_difference(residual, DIFF_STEP),
            FIT_TOL,
            bounds=(-MAX_LOG_SCALE, MAX_LOG_SCALE),
            x_scale=0.05,
            max_nfev=max_nfev,
            xtol=FIT_TOL,
            gtol=FIT_TOL,
        )
    except (ValueError, np.linalg.LinAlgError) as exc:  # a trial the data cannot take
        return RefineResult(props, False, r2_0, r2_0, ones, 0, f"solver stopped: {exc}: kept")
    z, cov, n_eff = sol.x, None, float("nan")
    if prior_cov is not None and np.all(np.isfinite(prior_cov)):
        n_eff = effective_rows(sol.fun, at.lengths)
        z, cov = prior_update(sol.x, sol.fun, sol.jac, n_eff, prior_cov, (*keys, *local_keys))
        z = np.clip(z, -MAX_LOG_SCALE, MAX_LOG_SCALE)
    refined = _scaled(props, z, keys, local_keys)
    r2_1 = compliance_fit(*differences_at(z))[1]
    scales = dict(zip((*keys, *local_keys), map(float, np.exp(z)), strict=True))
    if cov is not None:
        shown = bool(r2_1 >= MIN_COMPLIANCE_R2)
        msg = sol.message if shown else f"R² {r2_1:.2f} < {MIN_COMPLIANCE_R2}: prior's update"
        return RefineResult(refined, True, r2_0, r2_1, scales, sol.nfev, msg, shown, cov, n_eff)
    if not r2_1 > r2_0:
        return RefineResult(props, False, r2_0, r2_0, ones, sol.nfev, "no improvement: kept")
    if r2_1 < MIN_COMPLIANCE_R2:
        # The data do not show the physics the refinement relies on (sensor noise swamps
        # the within-bogie difference: R² 0.0001-0.01 on the noisy blind test, where the
        # refined properties moved D by up to 1.8 points): kept.
        return RefineResult(
            props, False, r2_0, r2_1, ones, sol.nfev, f"R² {r2_1:.2f} < {MIN_COMPLIANCE_R2}: kept"
        )
    return RefineResult(refined, True, r2_0, r2_1, scales, sol.nfev, sol.message, shown=True)
