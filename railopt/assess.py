"""The main job: batches of bogie records → calibrated runs → influence lines → damage.

For every batch: calibrate on its off-bridge data (carriage model; the half-car uses the
site means, as Section 6.2 does), compute the APs over the bridge, the MR-IL of the
leading bogie and the track condition; then D1 and D2 against the healthy baseline
batches (``site.healthy == true``) of the same ``site.id``.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Sequence
from contextlib import nullcontext
from dataclasses import dataclass, replace

from .batch import CARRIAGE, HALFCAR, Batch
from .errors import RailoptError
from .parallel import default_workers, process_pool
from .profiles import BatchProfiles, profile_batch
from .properties import Properties
from .track import TrackCondition, TrackTooShort, track_condition


@dataclass(frozen=True, eq=False)
class BatchAnalysis:
    """Everything computed for one batch before it is compared with its baseline."""

    path: str
    batch: Batch
    properties: Properties
    calibration: object | None
    profiles: BatchProfiles
    influence: object
    track: TrackCondition | None
    seconds: float
    refinement: object | None = None
    track_note: str | None = None


@dataclass(frozen=True, eq=False)
class BatchAssessment:
    """One batch's result: its analysis, its damage indicators or the error that stopped it."""

    analysis: BatchAnalysis | None
    path: str
    damage: object | None = None
    error: str | None = None

    @property
    def site_id(self):
        return self.analysis.batch.site.id if self.analysis else None

    @property
    def healthy(self):
        return self.analysis.batch.site.healthy if self.analysis else None

    @property
    def converged(self) -> bool:
        """False when the batch's calibration stopped short of convergence."""
        cal = self.analysis.calibration if self.analysis is not None else None
        return cal is None or bool(cal.converged)


@dataclass(frozen=True, eq=False)
class Assessment:
    model: str
    method: str
    batches: tuple[BatchAssessment, ...]

    @property
    def failed(self) -> list[BatchAssessment]:
        return [b for b in self.batches if b.error]

    @property
    def unconverged(self) -> list[BatchAssessment]:
        return [b for b in self.batches if not b.converged]


def batch_properties(
    batch: Batch,
    model: str = "carriage",
    method: str = "ipopt",
    progress: bool = False,
    calibrate_globals: bool = False,
    halfcar_masses: str = "site-mean",
    refine: bool = True,
    prior_cov=None,
):
    """The properties a batch is analysed with: calibrated, then refined.

    Parameters are those of :func:`analyse_batch`; ``prior_cov``, the covariance of ln φ
    of the batch's globals where they come from outside it (its unit's fit), is the
    refinement's prior (its own fit's covariance otherwise; none with the globals off).

    Returns
    -------
    calibration : CalibrationResult
    properties : Properties
    refinement : RefineResult or None
        None where the refinement does not apply (see ``refine`` of :func:`analyse_batch`).
    """
    from .calibration import calibrate
    from .calibration import globals as _globals
    from .refine import refine_bogie

    # On a carriage batch the half-car's speeds come from the carriage problem; its body
    # masses are the site means (Section 6.2) unless halfcar_masses="calibrated".
    # A calibration that did not converge still gives its best estimate: the batch is
    # assessed with it and marked (the CLI then exits with status 3).
    calib = calibrate(
        batch, method=method, analysis=model, progress=progress, halfcar_masses=halfcar_masses
    )
    props = calib.properties
    phi_cov = None
    # This batch's unit, its own globals: the carriage's fit, which the half-car takes as
    # well (it stands for the carriage's bogie): with the carriage's masses, or with only
    # its globals beside the site means (Section 6.2), refined as the carriage's: a unit's
    # ratios a few per cent off moved the site-mean half-car by up to 11.6 points on
    # `make run`'s blind test, 3.6 refined (README, "Limits").
    if calibrate_globals and batch.vehicle.model == CARRIAGE:
        if model == "carriage" or halfcar_masses == "calibrated":
            props, info = _globals.calibrate_globals(batch, props)
            phi_cov = info["phi_cov"][0]
        else:
            own = calibrate(batch, method=method).properties
            own, info = _globals.calibrate_globals(batch, own)
            if refine:  # the unit's ratios, pinned on the carriage's two bogies
                own = refine_bogie(batch, own, "carriage", prior_cov=info["phi_cov"][0]).properties
            props = replace(props, global_=dict(own.global_))
    prior_cov = phi_cov if phi_cov is not None else prior_cov
    refined = None
    # Refined on the carriage's two bogies: the carriage, and the half-car with the
    # carriage's masses, which stands for its bogie and so takes its refined ratios (the
    # figures: README, "Limits"). The site-mean half-car takes the refined globals above.
    carriage_masses = model == "carriage" or halfcar_masses == "calibrated"
    if refine and carriage_masses and batch.vehicle.model == CARRIAGE:
        refined = refine_bogie(batch, props, "carriage", prior_cov=prior_cov)
        props = refined.properties
    return calib, props, refined, phi_cov


def analyse_batch(
    path: str,
    batch: Batch,
    model: str = "carriage",
    method: str = "ipopt",
    progress=None,
    calibrate_globals: bool = False,
    halfcar_masses: str = "site-mean",
    refine: bool = True,
    unit_cov=None,
) -> BatchAnalysis:
    """Calibrate (carriage model), profile, MR-IL and track condition of one batch.

    Parameters
    ----------
    path : str
        The batch as named by the user (carried to the output).
    batch : Batch
    model : {"carriage", "halfcar"}
        Analysis model; the half-car uses the site means (Section 6.2).
    method : {"ipopt", "ce", "lsq", ...}  (see :data:`railopt.calibration.METHODS`)
        Calibration solver for the carriage model.
    calibrate_globals : bool
        Fit the global properties in this batch too (``assess(globals_mode="batch")``).
    halfcar_masses : {"site-mean", "calibrated"}
        Half-car of a carriage batch: the runs' body masses (see
        :func:`railopt.calibration.calibrate`).
    refine : bool
        Carriage batch, carriage model or half-car with the carriage's masses: refine the
        calibrated properties on the within-bogie agreement off the bridge
        (:func:`railopt.refine.refine_bogie`).
    unit_cov : (str, ndarray, int or None), optional
        The batch's globals are its unit's (:func:`fleet_globals`): the unit, the joint
        covariance of its fit and the batch's place in it.
    """
    from .calibration.globals import phi_block
    from .influence import mr_il

    t0 = time.perf_counter()
    unit_prior = None if unit_cov is None else phi_block(unit_cov[1], *[unit_cov[2] or 0] * 2)
    # A half-car's own model error follows the vehicle's ratios: where its batches share a
    # unit's joint fit it cancels between them, as it would not once each is refined on
    # its own (sample-bridge, one unit: 8.30 / 8.53 against 7.43 / 7.71, truth 9.27 / 9.05).
    refine = refine and not (model == "halfcar" and unit_cov is not None)
    calib, props, refined, phi_cov = batch_properties(
        batch, model, method, progress is not None, calibrate_globals, halfcar_masses, refine,
        unit_prior,
    )  # fmt: skip
    # Refined on the calibration's prior where the data did not show the within-bogie
    # physics: the posterior is what is left of the vehicle (the line's own sensitivities
    # below carry it); a unit's joint fit is kept for the covariances between its batches.
    pinned = refined is not None and refined.applied and refined.shown
    if not pinned and refined is not None and refined.cov is not None and unit_cov is None:
        phi_cov = refined.cov
    profiles = profile_batch(batch, props, model)
    # Each batch its own bootstrap seed: with one for all, a batch's replicates and its
    # baselines' resampled the same run indices, and runs that happened to agree by index
    # tied them (a correlation of +0.64 took a third off one D's spread, docs/noise.md).
    seed = batch.content_seed()
    il = mr_il(profiles, batch.site.bridge_length_m, site_id=batch.site.id, seed=seed)
    unit, joint, member = unit_cov if unit_cov is not None else (None, phi_cov, 0)
    if joint is not None and (model == "carriage" or halfcar_masses == "calibrated"):
        from .calibration.globals import vehicle_band_hz
        from .vehicle_uncertainty import for_batch, line_sensitivities
        from .wheelsets import wheelset_evidence

        # A half-car standing for a carriage's bogie has its own model error, several
        # points, which the load levels' uncertainty covers: it is not put at one level
        # with its baselines (railopt.unit_match).
        own_model = {"carriage": CARRIAGE, "halfcar": HALFCAR}.get(model) == batch.vehicle.model
        vehicle = for_batch(joint, unit, member, props, matchable=own_model)
        if own_model and model == "carriage" and not pinned:
            vehicle = line_sensitivities(batch, props, il, vehicle)
        if own_model and pinned:  # the loads' shape is the true one's (railopt.wheelsets)
            L, m_w = batch.site.bridge_length_m, props.global_["m_w"]
            ev = wheelset_evidence(profiles, L, m_w, vehicle_band_hz(batch))
            vehicle = replace(vehicle, wheelset=ev)
        il = replace(il, vehicle=vehicle)
    # The track condition is a by-product: a stretch too short for its band loses it
    # (said in the outputs), not the damage assessment.
    try:
        tc, note = track_condition(profiles), None
    except TrackTooShort as exc:
        tc, note = None, str(exc)
    seconds = time.perf_counter() - t0
    return BatchAnalysis(path, batch, props, calib, profiles, il, tc, seconds, refined, note)


#: Batches of one unit whose off-bridge data calibrate its global properties jointly
#: (healthy ones first). On the blind test four batches bring m_b from 6.3 % off (the
#: reference) to 1.3 %, k_p from 10.8 % to 2.2 %, the others within 1.3 %
#: (``calibrate_fleet_globals`` on its band, ~15 s).
FLEET_BATCHES = 4


@dataclass(frozen=True)
class UnitGlobals:
    """The globals of one named unit, fitted on several of its batches, and the joint
    covariance of ln φ over them (:func:`railopt.calibration.globals.phi_block`;
    ``members``: the batch paths of the fit, in its order)."""

    unit: str
    global_: dict
    joint: object
    members: tuple

    def covariance(self, batch: Batch):
        """``(unit, joint, index)`` for :class:`~railopt.vehicle_uncertainty.
        VehicleUncertainty` of one of the unit's batches (index None: not in the fit; its
        levels are then taken as the first member's)."""
        path = str(batch.path)
        return self.unit, self.joint, self.members.index(path) if path in self.members else None


def fleet_globals(
    batches: Sequence[tuple[str, Batch]], method: str = "ipopt", n_batches: int = FLEET_BATCHES
) -> dict:
    """Global properties of each named unit, calibrated once on up to ``n_batches`` of
    the batches it recorded.

    Only batches with the same ``vehicle.unit_id`` share globals (FORMAT.md): a unit's are
    calibrated jointly with the local ones on its healthy batches first, then its others,
    by :func:`railopt.calibration.globals.calibrate_fleet_globals`. A unit with one batch,
    and every batch without a ``unit_id``, is left to its own fit (``globals_mode="batch"``
    for it). Returns ``{unit_id: UnitGlobals}``.
    """
    from .calibration import calibrate
    from .calibration.globals import calibrate_fleet_globals

    out = {}
    groups: dict = {}
    for _, b in batches:
        if b.vehicle.model == CARRIAGE and b.vehicle.unit_id is not None:
            groups.setdefault(b.vehicle.unit_id, []).append(b)
    for unit, group in groups.items():
        if len(group) < 2:
            continue
        chosen = sorted(group, key=lambda b: b.site.healthy is not True)[:n_batches]
        local = [calibrate(b, method=method).properties for b in chosen]
        props, info = calibrate_fleet_globals(chosen, local)
        members = tuple(str(b.path) for b in chosen)
        out[unit] = UnitGlobals(unit, dict(props[0].global_), info["phi_joint"], members)
    return out


def with_globals(batch: Batch, global_: dict) -> Batch:
    """The batch with other reference global properties (geometry kept)."""
    glob = dict(batch.vehicle.global_) | {
        k: v for k, v in global_.items() if k not in ("L_b", "L_v")
    }
    return replace(batch, vehicle=replace(batch.vehicle, global_=glob))


def with_fleet_globals(batches: Sequence[tuple[str, Batch]], fleet: dict) -> list:
    """``(path, batch)`` pairs with each batch of a unit in ``fleet`` given that unit's
    globals (those of :func:`fleet_globals`); the others unchanged."""
    return [
        (p, with_globals(b, fleet[b.vehicle.unit_id].global_) if b.vehicle.unit_id in fleet else b)
        for p, b in batches
    ]


def fleet_globals_or_empty(batches: Sequence[tuple[str, Batch]], method: str = "ipopt") -> dict:
    """:func:`fleet_globals`, or ``{}`` when its joint calibration fails: every batch
    then gets its own fit (``globals_mode="batch"``), which names the batch that cannot
    be calibrated. Said on stderr."""
    try:
        return fleet_globals(batches, method)
    except RailoptError as exc:
        print(
            f"railopt: the units' joint calibration failed ({exc}); each batch is "
            "calibrated on its own",
            file=sys.stderr,
        )
        return {}


def _analyse_or_error(path, batch, model, method, progress, options: dict):
    """:func:`analyse_batch`, or the :class:`BatchAssessment` of the error that stopped it."""
    try:
        return analyse_batch(path, batch, model, method, progress, **options)
    except RailoptError as exc:
        return BatchAssessment(None, path, error=_naming(path, batch, str(exc)))


def _naming(path, batch: Batch, msg: str) -> str:
    """``msg`` prefixed with the batch as given, unless it already names it."""
    return msg if str(path) in msg or str(batch.path) in msg else f"{path}: {msg}"


def _analyse_all(batches, model, method, progress, options_of, workers, executor) -> list:
    """Every batch's analysis (or its error), in batch order: in this process, worker
    processes or ``executor``'s."""
    n_workers = default_workers(len(batches), workers)
    analyses: list[BatchAnalysis | BatchAssessment]
    if executor is None and n_workers <= 1:
        it = progress(batches) if progress else batches
        analyses = [
            _analyse_or_error(path, batch, model, method, progress, options_of(batch))
            for path, batch in it
        ]
    else:
        with nullcontext(executor) if executor is not None else process_pool(n_workers) as pool:
            futures = [  # no progress bar of their own in the workers
                pool.submit(_analyse_or_error, path, batch, model, method, None, options_of(batch))
                for path, batch in batches
            ]
            try:
                it = progress(futures) if progress else futures
                analyses = [f.result() for f in it]
            except BaseException:
                for f in futures:
                    f.cancel()
                raise
    return analyses


#: Prefix of the unit_id given to batches taken as one unit by their fits.
INFERRED_UNIT = "inferred:"


def inferred_unit_ids(analyses) -> dict:
    """``{path: unit_id}`` for the unnamed carriage batches that their fitted globals show
    to be one unit (:func:`railopt.unit_match.infer_units`, healthy baselines first), per
    site and across sites; the id names the group's first batch."""
    from .unit_match import infer_units

    members = [
        (a.path, a.properties.global_)
        for a in sorted(
            (a for a in analyses if isinstance(a, BatchAnalysis)),
            key=lambda a: a.batch.site.healthy is not True,
        )
        if a.batch.vehicle.unit_id is None and a.batch.vehicle.model == CARRIAGE
    ]
    return {p: f"{INFERRED_UNIT}{g[0]}" for g in infer_units(members) for p in g}


def with_unit(batch: Batch, unit_id: str) -> Batch:
    """The batch with ``vehicle.unit_id`` set (a unit its fits showed)."""
    return replace(batch, vehicle=replace(batch.vehicle, unit_id=unit_id))


def assess(
    batches: Sequence[tuple[str, Batch]],
    model: str = "carriage",
    method: str = "ipopt",
    progress: Callable | None = None,
    globals_mode: str = "unit",
    *,
    fleet: dict | None = None,
    workers: int | None = None,
    halfcar_masses: str = "site-mean",
    refine: bool = True,
    executor=None,
) -> Assessment:
    """Assess every batch against the healthy baselines of its site.

    Parameters
    ----------
    batches : sequence of (path as given, Batch)
    model, method : see :func:`analyse_batch`
    progress : callable, optional
        Wraps the iterable of batches (a progress bar); with worker processes, the
        iterable of their results, in batch order.
    globals_mode : {"unit", "batch", "off"}
        Carriage model: the vehicle's global properties calibrated once per named unit on
        its batches (``"unit"``, :func:`fleet_globals`; a batch without ``unit_id``, or
        the only one of its unit, gets its own fit), jointly with the locals in every
        batch (``"batch"``), or kept at the reference values (``"off"``: taken as exact,
        and the intervals then carry no vehicle uncertainty).
    fleet : dict, optional
        With ``globals_mode="unit"``: the units' globals of these batches, already
        calibrated (:func:`fleet_globals_or_empty` of the same batches and method, e.g.
        shared by the assessments of several analysis models); computed here if not given.
    workers : int, optional
        Worker processes over the batches (default: every core; 1 runs in this process).
        The results are those of the sequential run, batch by batch.
    halfcar_masses : {"site-mean", "calibrated"}
        Half-car of a carriage batch: the runs' body masses (see
        :func:`railopt.calibration.calibrate`).
    refine : bool
        Carriage model and half-car with the carriage's masses: the within-bogie refinement
        of every batch's properties (:func:`railopt.refine.refine_bogie`).
    executor : object with ``submit``, optional
        Runs the batches instead of the worker processes (``workers`` then unused), e.g.
        a Dask cluster's (:func:`railopt.cluster.dask_pool`).

    Returns
    -------
    Assessment
        A batch whose site has no healthy baseline, or whose solver failed, carries an
        ``error`` and no indicators; the other batches are still assessed.
    """
    if globals_mode not in ("unit", "batch", "off"):
        raise ValueError(f"globals_mode must be unit, batch or off, not {globals_mode!r}")
    fleet = {} if globals_mode != "unit" else fleet
    if fleet is None:
        fleet = fleet_globals_or_empty(batches, method)
    batches = with_fleet_globals(batches, fleet)
    from .damage import damage

    def options_of(batch):
        unit = fleet.get(batch.vehicle.unit_id)
        return dict(
            calibrate_globals=globals_mode != "off" and unit is None,
            halfcar_masses=halfcar_masses,
            refine=refine,
            unit_cov=None if unit is None else unit.covariance(batch),
        )

    def run(pairs):
        return _analyse_all(pairs, model, method, progress, options_of, workers, executor)

    analyses = run(batches)
    if globals_mode == "unit" and model == "halfcar":
        # A half-car standing for the carriage's bogie: its own model error follows the
        # vehicle's ratios, so unnamed batches that their fits show to be one unit get
        # what a named unit's get, one joint fit of its globals, shared between them. (The
        # carriage's ratios are pinned by the refinement; its load level is matched in
        # railopt.damage: on fleet-units-unnamed the joint fit took its largest error from
        # 0.61 to 0.94 points and its intervals from 1.4 to 4.3 wide, docs/fleet.md.)
        inferred = inferred_unit_ids(analyses)
        if inferred:
            named = [(p, with_unit(b, inferred[p])) for p, b in batches if p in inferred]
            more = fleet_globals_or_empty(named, method)
            if more:
                fleet = fleet | more
                redo = dict(
                    zip([p for p, _ in named], run(with_fleet_globals(named, more)), strict=True)
                )
                analyses = [redo.get(a.path, a) for a in analyses]
    ok = [a for a in analyses if isinstance(a, BatchAnalysis)]
    out = []
    for a in analyses:
        if isinstance(a, BatchAssessment):
            out.append(a)
            continue
        base = [
            b.influence
            for b in ok
            if b.batch.site.id == a.batch.site.id and b.batch.site.healthy is True
        ]
        if not base:
            out.append(
                BatchAssessment(
                    a,
                    a.path,
                    error=f"{a.path}: site {a.batch.site.id!r} "
                    "has no healthy baseline batch (site.healthy = true)",
                )
            )
            continue
        try:
            out.append(BatchAssessment(a, a.path, damage=damage(a.influence, base)))
        except RailoptError as exc:
            out.append(BatchAssessment(a, a.path, error=_naming(a.path, a.batch, str(exc))))
    return Assessment(model, method, tuple(out))


#: Least |D| (points) of a healthy baseline against its site's baselines for a warning:
#: a statistically clear but small difference is no reason to doubt one (two healthy
#: batches at 16-22 and 30-36 m/s read ±0.16 points with intervals that exclude 0).
BASELINE_DISAGREEMENT_POINTS = 1.0


def baseline_disagreements(result: Assessment) -> list[str]:
    """Healthy baselines that the others of their site (on the same track) do not bear out.

    Each healthy batch is assessed against its site's baselines, itself included; where
    the site has more than one, its own D1 or D2 should hold 0 in its 95 % interval. One
    that does not, by at least :data:`BASELINE_DISAGREEMENT_POINTS` (a damaged batch
    marked healthy, a season apart, another track state), moves every batch of the site:
    one line per such baseline.
    """
    lines = []
    for b in result.batches:
        d = b.damage
        if d is None or b.healthy is not True or d.n_baseline_runs <= d.n_runs:
            continue
        for name, value, (lo, hi) in (
            ("D1", d.D1_percent, d.D1_ci95),
            ("D2", d.D2_percent, d.D2_ci95),
        ):
            if (lo > 0 or hi < 0) and abs(value) >= BASELINE_DISAGREEMENT_POINTS:
                lines.append(
                    f"{b.path}: a healthy baseline that reads {name} {value:.2f} % "
                    f"[{lo:.2f}, {hi:.2f}] against the baselines of site {b.site_id!r} "
                    "(itself included): they disagree; check which are truly healthy"
                )
                break
    return lines


#: Sd (points of ln(1 − D), %) of the vehicles' share of D above which assessment.json
#: says so in words (``vehicle_note``) beside the widened interval.
VEHICLE_NOTE_SD_PERCENT = 0.5


def _line_sensitive(b: BatchAssessment) -> bool:
    """Whether the batch's vehicle uncertainty carries the line's own sensitivities."""
    vehicle = getattr(b.analysis.influence, "vehicle", None) if b.analysis else None
    return getattr(vehicle, "sensitivity", "load") == "line"


#: The damage fields of ``assessment.json``, each a number, an interval or null.
DAMAGE_KEYS = (
    "D1_percent",
    "D2_percent",
    "D1_ci95",
    "D2_ci95",
    "D1_paper_percent",
    "D2_paper_percent",
    "mid_span_il",
    "il_area",
)


def assessment_json(result: Assessment) -> dict:
    """The fixed ``assessment.json`` schema (issue 6)."""
    rows = []
    for b in result.batches:
        row = {
            "path": b.path,
            "site_id": b.site_id,
            "healthy": b.healthy,
            "runs": len(b.analysis.batch.runs) if b.analysis else None,
        }
        for k in DAMAGE_KEYS:
            v = getattr(b.damage, k, None) if b.damage is not None else None
            if isinstance(v, (tuple, list)):  # an interval; null where there is none
                row[k] = [float(x) for x in v] if all(map(math.isfinite, v)) else None
            else:
                row[k] = None if v is None else float(v)
        if b.damage is not None:
            row |= _damage_json(b)
        if b.analysis is not None:
            row |= _analysis_json(b.analysis)
        if b.error:
            row["error"] = b.error
        rows.append(row)
    return {"model": result.model, "method": result.method, "batches": rows}


def _damage_json(b: BatchAssessment) -> dict:
    """The route, the interval's parts and the notes on what the batch's D rests on."""
    dmg = b.damage
    sd = dmg.vehicle_sd_percent
    row = {
        "route": dmg.route,
        "vehicle_sd_percent": list(sd),
        "baseline_sd_percent": list(dmg.baseline_sd_percent),
        "baseline_vehicle_sd_percent": list(dmg.baseline_vehicle_sd_percent),
    }
    unit_id = b.analysis.batch.vehicle.unit_id if b.analysis else None
    if unit_id is not None and unit_id.startswith(INFERRED_UNIT):
        row["one_unit"] = (
            "the batch names no unit, but its fitted global properties and those of "
            f"{unit_id[len(INFERRED_UNIT) :]} differ by one factor only: taken as one "
            "unit, whose globals were fitted jointly on its batches (docs/fleet.md)"
        )
    if dmg.one_unit_rms_percent is not None:
        row["one_unit"] = (
            "the batch and its baselines name no unit, but their global properties "
            f"differ by one factor only (the rest {dmg.one_unit_rms_percent:.2f} % "
            "RMS): taken as one unit and put at one load level (docs/fleet.md)"
        )
    if dmg.wheelsets is not None:
        row["wheelsets"] = dmg.wheelsets
    if sd[0] is not None and max(sd) > VEHICLE_NOTE_SD_PERCENT:
        row["vehicle_note"] = _vehicle_note(b, sd)
    return row


def _vehicle_note(b: BatchAssessment, sd) -> str:
    note = (
        f"the vehicles' uncertainty alone moves D1 / D2 by ±{1.96 * sd[0]:.1f} / "
        f"±{1.96 * sd[1]:.1f} points (95 %): the batch and its baselines were not "
        "recorded by one named unit, and the axle loads of a unit are fixed only "
        "by the priors of its globals (docs/fleet.md); included in the intervals"
    )
    w = b.damage.wheelsets
    if w is not None and w["applied"]:
        note += (
            "; the wheelsets' masses measured against the baselines' on the "
            "shared track (`wheelsets`) in part"
        )
    if _line_sensitive(b):
        note += (
            "; the within-bogie refinement could not pin the vehicle's ratios "
            "(sensor noise; at most its prior's update), so what is left of them "
            "moves the line too (its own sensitivities, docs/coverage.md)"
        )
    return note


def _analysis_json(a: BatchAnalysis) -> dict:
    """The track's condition, the calibration, the refinement and the vehicle's part."""
    row = {"track_sd_d1_mm": None if a.track is None else a.track.sd_d1_mm}
    if a.track_note:
        row["track_note"] = a.track_note
    cal = a.calibration
    if cal is not None:
        row["calibration"] = {
            "converged": bool(cal.converged),
            "seconds": float(cal.seconds),
            "objective": float(cal.objective),
        }
    if a.refinement is not None:
        row["refinement"] = a.refinement.to_json()
    if a.influence.vehicle is not None:
        row["vehicle"] = a.influence.vehicle.to_json()
    lam = a.influence.lam
    if "track_compliance" in lam:
        row["track_compliance_m_per_N"] = float(lam["track_compliance"])
        row["dynamic_loads"] = bool(lam.get("dynamic_loads", 0.0))
    return row
