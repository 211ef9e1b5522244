"""The main job: batches of bogie records → calibrated runs → influence lines → damage.

For every batch: calibrate on its off-bridge data (carriage model; the half-car uses the
site means, as Section 6.2 does), compute the APs over the bridge, the MR-IL of the
leading bogie and the track condition; then D1 and D2 against the healthy baseline
batches (``site.healthy == true``) of the same ``site.id``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

from .batch import CARRIAGE, Batch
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
):
    """The properties a batch is analysed with: calibrated, then refined.

    Parameters are those of :func:`analyse_batch`.

    Returns
    -------
    calibration : CalibrationResult
    properties : Properties
    refinement : RefineResult or None
        None where the refinement does not apply (see ``refine`` of :func:`analyse_batch`).
    """
    from .calibration import calibrate
    from .calibration import globals as _globals

    # On a carriage batch the half-car's speeds come from the carriage problem; its body
    # masses are the site means (Section 6.2) unless halfcar_masses="calibrated".
    # A calibration that did not converge still gives its best estimate: the batch is
    # assessed with it and marked (the CLI then exits with status 3).
    calib = calibrate(
        batch, method=method, analysis=model, progress=progress, halfcar_masses=halfcar_masses
    )
    props = calib.properties
    if calibrate_globals and model == "carriage":  # opt-in: batch-level k_p, k_s, ... fit
        props = _globals.calibrate_globals(batch, props)[0]
    refined = None
    # Carriage model only: refined on the carriage's two bogies, the half-car with the
    # carriage's masses came out worse on the blind test (largest error 1.20 against 0.93
    # points); the site-mean half-car is left as Section 6.2 has it.
    if refine and model == "carriage" and batch.vehicle.model == CARRIAGE:
        from .refine import refine_bogie

        refined = refine_bogie(batch, props, "carriage")
        props = refined.properties
    return calib, props, refined


def analyse_batch(
    path: str,
    batch: Batch,
    model: str = "carriage",
    method: str = "ipopt",
    progress=None,
    calibrate_globals: bool = False,
    halfcar_masses: str = "site-mean",
    refine: bool = True,
) -> BatchAnalysis:
    """Calibrate (carriage model), profile, MR-IL and track condition of one batch.

    Parameters
    ----------
    path : str
        The batch as named by the user (carried to the output).
    batch : Batch
    model : {"carriage", "halfcar"}
        Analysis model; the half-car uses the site means (Section 6.2).
    method : {"ipopt", "ce"}
        Calibration solver for the carriage model.
    calibrate_globals : bool
        Fit the global properties in this batch too (``assess(globals_mode="batch")``).
    halfcar_masses : {"site-mean", "calibrated"}
        Half-car of a carriage batch: the runs' body masses (see
        :func:`railopt.calibration.calibrate`).
    refine : bool
        Carriage model of a carriage batch: refine the calibrated properties on the
        within-bogie agreement off the bridge (:func:`railopt.refine.refine_bogie`).
    """
    from .influence import mr_il

    t0 = time.perf_counter()
    calib, props, refined = batch_properties(
        batch, model, method, progress is not None, calibrate_globals, halfcar_masses, refine
    )
    profiles = profile_batch(batch, props, model)
    il = mr_il(profiles, batch.site.bridge_length_m, site_id=batch.site.id)
    # The track condition is a by-product: a stretch too short for its band loses it
    # (said in the outputs), not the damage assessment.
    try:
        tc, note = track_condition(profiles), None
    except TrackTooShort as exc:
        tc, note = None, str(exc)
    seconds = time.perf_counter() - t0
    return BatchAnalysis(path, batch, props, calib, profiles, il, tc, seconds, refined, note)


#: Batches of one vehicle whose off-bridge data calibrate its global properties jointly
#: (healthy ones first). On the blind test four batches bring m_b from 6.3 % off (the
#: reference) to 1.3 %, k_p from 10.8 % to 2.2 %, the others within 1.3 %
#: (``calibrate_fleet_globals`` on its band, ~15 s).
FLEET_BATCHES = 4


def fleet_globals(
    batches: Sequence[tuple[str, Batch]], method: str = "ipopt", n_batches: int = FLEET_BATCHES
) -> dict:
    """Global properties of each vehicle, calibrated once on up to ``n_batches`` of its
    batches.

    The global properties (suspension, bogie) are those of the vehicle, the same in every
    batch it recorded; their reference values in ``batch.json`` are a few percent off.
    They are calibrated jointly with the local ones on the vehicle's healthy batches
    first, then its others, by
    :func:`railopt.calibration.globals.calibrate_fleet_globals`, and then used as the
    reference of all its batches. Returns a map from the vehicle's reference key to the
    calibrated globals.
    """
    from .calibration import calibrate
    from .calibration.globals import calibrate_fleet_globals

    out = {}
    groups: dict = {}
    for _, b in batches:
        if b.vehicle.model == "carriage-4axle":
            groups.setdefault(_vehicle_key(b), []).append(b)
    for key, group in groups.items():
        chosen = sorted(group, key=lambda b: b.site.healthy is not True)[:n_batches]
        local = [calibrate(b, method=method).properties for b in chosen]
        out[key] = calibrate_fleet_globals(chosen, local)[0][0].global_
    return out


def _vehicle_key(batch: Batch) -> str:
    return repr(sorted(batch.vehicle.global_.items()))


def with_globals(batch: Batch, global_: dict) -> Batch:
    """The batch with other reference global properties (geometry kept)."""
    glob = dict(batch.vehicle.global_) | {
        k: v for k, v in global_.items() if k not in ("L_b", "L_v")
    }
    return replace(batch, vehicle=replace(batch.vehicle, global_=glob))


def with_fleet_globals(batches: Sequence[tuple[str, Batch]], fleet: dict) -> list:
    """``(path, batch)`` pairs with each batch's vehicle given its fleet globals (those of
    :func:`fleet_globals`; a vehicle not in ``fleet`` keeps its reference)."""
    return [
        (p, with_globals(b, fleet[_vehicle_key(b)]) if _vehicle_key(b) in fleet else b)
        for p, b in batches
    ]


def fleet_globals_or_empty(batches: Sequence[tuple[str, Batch]], method: str = "ipopt") -> dict:
    """:func:`fleet_globals`, or ``{}`` (the reference globals kept) when its calibration
    fails: what :func:`assess` uses in ``globals_mode="fleet"``."""
    try:
        return fleet_globals(batches, method)
    except RailoptError:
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


def assess(
    batches: Sequence[tuple[str, Batch]],
    model: str = "carriage",
    method: str = "ipopt",
    progress: Callable | None = None,
    globals_mode: str = "fleet",
    *,
    fleet: dict | None = None,
    workers: int | None = None,
    halfcar_masses: str = "site-mean",
    refine: bool = True,
) -> Assessment:
    """Assess every batch against the healthy baselines of its site.

    Parameters
    ----------
    batches : sequence of (path as given, Batch)
    model, method : see :func:`analyse_batch`
    progress : callable, optional
        Wraps the iterable of batches (a progress bar); with worker processes, the
        iterable of their results, in batch order.
    globals_mode : {"fleet", "batch", "off"}
        Carriage model: calibrate the vehicle's global properties once per vehicle
        (``"fleet"``, :func:`fleet_globals`), jointly with the locals in every batch
        (``"batch"``: the most accurate on the blind test, about 30 s more per batch), or
        keep the reference values (``"off"``). See README, Status, for the measurements.
    fleet : dict, optional
        With ``globals_mode="fleet"``: the fleet globals of these batches, already
        calibrated (:func:`fleet_globals_or_empty` of the same batches and method, e.g.
        shared by the assessments of several analysis models); computed here if not given.
    workers : int, optional
        Worker processes over the batches (default: every core; 1 runs in this process).
        The results are those of the sequential run, batch by batch.
    halfcar_masses : {"site-mean", "calibrated"}
        Half-car of a carriage batch: the runs' body masses (see
        :func:`railopt.calibration.calibrate`).
    refine : bool
        Carriage model: the within-bogie refinement of every batch's properties
        (:func:`railopt.refine.refine_bogie`).

    Returns
    -------
    Assessment
        A batch whose site has no healthy baseline, or whose solver failed, carries an
        ``error`` and no indicators; the other batches are still assessed.
    """
    if globals_mode not in ("fleet", "batch", "off"):
        raise ValueError(f"globals_mode must be fleet, batch or off, not {globals_mode!r}")
    if globals_mode == "fleet":
        if fleet is None:
            fleet = fleet_globals_or_empty(batches, method)
        batches = with_fleet_globals(batches, fleet)
    from .damage import damage

    options = dict(
        calibrate_globals=globals_mode == "batch", halfcar_masses=halfcar_masses, refine=refine
    )
    n_workers = default_workers(len(batches), workers)
    analyses: list[BatchAnalysis | BatchAssessment]
    if n_workers <= 1:
        it = progress(batches) if progress else batches
        analyses = [
            _analyse_or_error(path, batch, model, method, progress, options) for path, batch in it
        ]
    else:
        with process_pool(n_workers) as pool:
            futures = [  # no progress bar of their own in the workers
                pool.submit(_analyse_or_error, path, batch, model, method, None, options)
                for path, batch in batches
            ]
            try:
                it = progress(futures) if progress else futures
                analyses = [f.result() for f in it]
            except BaseException:
                for f in futures:
                    f.cancel()
                raise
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
        keys = (
            "D1_percent",
            "D2_percent",
            "D1_ci95",
            "D2_ci95",
            "D1_paper_percent",
            "D2_paper_percent",
            "mid_span_il",
            "il_area",
        )
        for k in keys:
            v = getattr(b.damage, k, None) if b.damage is not None else None
            if isinstance(v, (tuple, list)):  # an interval; null where there is none
                row[k] = [float(x) for x in v] if all(map(math.isfinite, v)) else None
            else:
                row[k] = None if v is None else float(v)
        if b.damage is not None:
            row["route"] = b.damage.route
        if b.analysis is not None:
            tc = b.analysis.track
            row["track_sd_d1_mm"] = None if tc is None else tc.sd_d1_mm
            if b.analysis.track_note:
                row["track_note"] = b.analysis.track_note
            cal = b.analysis.calibration
            if cal is not None:
                row["calibration"] = {
                    "converged": bool(cal.converged),
                    "seconds": float(cal.seconds),
                    "objective": float(cal.objective),
                }
            if b.analysis.refinement is not None:
                row["refinement"] = b.analysis.refinement.to_json()
            lam = b.analysis.influence.lam
            if "track_compliance" in lam:
                row["track_compliance_m_per_N"] = float(lam["track_compliance"])
                row["dynamic_loads"] = bool(lam.get("dynamic_loads", 0.0))
        if b.error:
            row["error"] = b.error
        rows.append(row)
    return {"model": result.model, "method": result.method, "batches": rows}
