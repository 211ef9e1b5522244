"""Stage 3: influence lines of a batch and of its site's healthy baselines → damage (Eq 24).

Eq 24: ``D = 100 (1 − IL_healthy / IL_damaged)``, with IL the mean mid-span MR-IL (D1)
or the area under the mean MR-IL (D2): the MR-IL scales with 1/EI, so D is the loss of
flexural rigidity.

``D1_paper`` / ``D2_paper`` apply it to the raw fundamental MR-IL J⁰ of the paper
(Eq 16–17 per run), which carries the track profile and the track's compliance.
``D1`` / ``D2`` are the project's best estimates of the loss of EI: the same formula on
the line of the chosen route (:data:`BEST_ROUTE_RULE`), where the profile and the track
compliance are removed. Intervals are bootstrap 95 % percentile intervals over the runs
of the batch and of its baselines (independent resamples: each batch draws from its own
seed, :meth:`railopt.batch.Batch.content_seed`; same λ).

Speed adjustment (best estimates only): the faster a run, the more of the bridge's
dynamic response its MR-IL holds (on the independent sample its area grows ~1 % per m/s),
so batches whose speed distributions differ would differ without any damage. Each
batch's statistic is moved to one reference speed, the mean over the runs of the batch
and its baselines, along a relative slope fitted to the per-run statistics, pooled over
the within-batch variation of all of them: ``s(v_ref) = s (1 + β (v_ref − v̄))``.

Equal speed parameter (with the speed adjustment): a loss of EI also lowers the first
frequency, so the baseline is compared at the speed where it had the same v/f₁
(:func:`_equal_alpha`). On blind-test batches at 25–35 m/s this removed a systematic
+0.5 to +1.4 point overestimate of the profile-free route, which at 8–10 m/s was absent.

Shared compliance (routes with a track-compliance term): the compliance belongs to the
track, not to the deck, so a batch and its baselines are given one value, their
run-weighted mean; each batch's own estimate of it also holds part of its dynamic
response, which would otherwise move its bridge part by as much.

Wheelsets (batch and baselines of different units): the track they share measures their
wheelsets' masses against each other (:mod:`railopt.wheelsets`); each line moves by its
static axle load's change, and the interval takes that measurement's uncertainty in place
of the m_w prior's.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from scipy import stats

from .errors import InputError, RailoptError
from .influence import InfluenceLine
from .unit_match import match_levels, one_unit
from .vehicle_uncertainty import pooled_variance, ratio_variance
from .wheelsets import wheelset_levels

#: How ``route="auto"`` picks the best estimate. The profile-free cross MR-IL when the
#: analysis model is the recording vehicle's (a half-car standing for a carriage's bogie
#: lacks the body force, which the cross difference keeps) and its error (off-bridge RMS
#: of the two axles' difference over its on-bridge RMS) is at most MAX_CROSS_ERROR in the
#: batch and its baselines; of its ordinary (``cross``) and generalised (``cross-gls``)
#: least-squares lines OLS unless GLS's bootstrap spread (:func:`_spread`: the relative
#: variances of the mid-span and area statistics summed over the batch and its baselines,
#: which is what the interval of D is made of) is smaller beyond :func:`gls_margin`.
#: Otherwise the weights route (profile as a shared unknown, separated by the runs' load
#: spread) when the loads vary; else the bridge part of the joint J⁰ (compliance
#: removed; the profile then is not).
#: Measured (carriage, largest error of D over the damaged states, cross / cross-gls /
#: weights; ``scripts/route_study.py``, measured before the F margin): the spread picks the better
#: of the two cross lines on 3, 4, 5 and 30 m spans (OLS: 3.9 / 0.6 / 0.3 / 0.2 points
#: against GLS 95 / 5.7 / 1.8 / 12.7, weights 19 / 5.9 / 7.3 / 1.1) and on the noisy blind
#: test (GLS: 0.96 against OLS 3.28); the 3 m span, whose on-bridge difference is small,
#: has an error ratio of 0.45-0.55 (clean and noisy full-size spans: 0.01-0.2). A
#: half-car standing for the carriage's bogie without the body force has 0.22-0.75.
BEST_ROUTE_RULE = (
    "cross (complete model, error <= 1): OLS, or GLS where its bootstrap spread is "
    "smaller beyond the F margin; "
    "else weights, else bridge"
)
MAX_CROSS_ERROR = 1.0
#: Without bootstrap replicates, GLS is taken when the cross error exceeds this.
GLS_ABOVE = 0.1
#: GLS replaces OLS only when its spread is smaller beyond this F quantile
#: (:func:`gls_margin`; the case that asked for it: docs/network.md, "Few runs").
GLS_F_LEVEL = 0.95


#: Correlation of the off-bridge mean APs above which two batches are on the same track.
SAME_TRACK_CORRELATION = 0.8
#: Below this pooled within-batch SD of speed (m/s) no speed adjustment is made.
MIN_SPEED_SD_MPS = 0.5
#: Sd of ln(1 − D) that the best estimates keep beyond the runs and the vehicles (the
#: separation of deck and track, the deck's dynamics): the RMS over the clean scenarios of
#: their errors with the batches' true globals (docs/coverage.md), in every interval.
METHOD_SD_LOG = 0.008


class NoBaselineError(RailoptError):
    """A batch's site has no healthy baseline batch to compare with (exit status 2)."""

    exit_status = 2


@dataclass(frozen=True)
class DamageIndicators:
    """Damage indicators of one batch against its site's healthy baselines.

    Attributes
    ----------
    D1_percent, D2_percent : float
        Best estimates of the loss of EI, mid-span based and area based, % (route
        ``route``).
    D1_ci95, D2_ci95 : tuple of float
        Bootstrap 95 % intervals, %.
    D1_paper_percent, D2_paper_percent : float
        Eq 24 on the raw J⁰ (the paper's indicators), %.
    D1_paper_ci95, D2_paper_ci95 : tuple of float
    mid_span_il : float
        Mean of the runs' mid-span raw J⁰ (the paper's IL̄), m/N.
    il_area : float
        Area under the mean raw J⁰ (the paper's IL*), m²/N.
    route : str
        Route of the best estimates (``"cross"``, ``"cross-gls"``, ``"weights"``,
        ``"bridge"`` or ``"profile"``: :data:`BEST_ROUTE_RULE`).
    by_route : dict
        ``{route: (D1, D2)}`` for every route both lines have, %.
    n_runs, n_baseline_runs : int
    speed_slope_per_mps : tuple of float
        Relative slopes β (1/(m/s)) of the speed adjustment of D1 and D2 (0: none).
    same_track_baselines : bool
        True when only the baselines on the batch's own track were used
        (:func:`same_track`); False when none matched and all were pooled.
    """

    D1_percent: float
    D2_percent: float
    D1_ci95: tuple[float, float]
    D2_ci95: tuple[float, float]
    D1_paper_percent: float
    D2_paper_percent: float
    D1_paper_ci95: tuple[float, float]
    D2_paper_ci95: tuple[float, float]
    mid_span_il: float
    il_area: float
    route: str
    by_route: dict = field(default_factory=dict)
    n_runs: int = 0
    n_baseline_runs: int = 0
    speed_slope_per_mps: tuple[float, float] = (0.0, 0.0)
    same_track_baselines: bool = False
    #: Sd of ln(1 − D) from the vehicles of the batch and its baselines, % (D1, D2),
    #: included in the intervals; None where no batch carried its vehicle uncertainty.
    vehicle_sd_percent: tuple = (None, None)
    #: Where the batch and its baselines named no unit but their globals differ by one
    #: factor only (:mod:`railopt.unit_match`): that difference's residual RMS, %, and
    #: they were put at one load level; None otherwise.
    one_unit_rms_percent: float | None = None
    #: Sd of ln h, the pooled baselines' statistic (their runs, vehicles and the method's
    #: floor), % (D1, D2): the part of the interval every later batch of the site shares
    #: (:func:`baseline_variance`; the alarm chart's persistent offset).
    baseline_sd_percent: tuple = (None, None)
    #: Of that, the baselines' vehicles' part, % (D1, D2; None where they carry none):
    #: what a network's estimate of their units' levels replaces (railopt.unit_levels).
    baseline_vehicle_sd_percent: tuple = (None, None)
    #: The wheelsets' masses measured against the baselines' on the shared track
    #: (:mod:`railopt.wheelsets`): ``batch_percent`` and ``baselines_percent`` (their
    #: change from the analysis's, %), their posterior ``sd_percent``, the sd of each
    #: line's measurement ``evidence_sd_percent``, ``applied`` and ``note``; None where
    #: not measured.
    wheelsets: dict | None = None

    def to_json(self) -> dict:
        """The fields of ``assessment.json`` (issue 6) plus the per-route values."""
        return {
            "D1_percent": self.D1_percent,
            "D2_percent": self.D2_percent,
            "D1_ci95": list(self.D1_ci95),
            "D2_ci95": list(self.D2_ci95),
            "D1_paper_percent": self.D1_paper_percent,
            "D2_paper_percent": self.D2_paper_percent,
            "mid_span_il": self.mid_span_il,
            "il_area": self.il_area,
            "route": self.route,
            "by_route": {k: list(v) for k, v in self.by_route.items()},
            "vehicle_sd_percent": list(self.vehicle_sd_percent),
            "one_unit_rms_percent": self.one_unit_rms_percent,
            "baseline_sd_percent": list(self.baseline_sd_percent),
            "baseline_vehicle_sd_percent": list(self.baseline_vehicle_sd_percent),
            "wheelsets": self.wheelsets,
        }


def eq24(healthy: float | np.ndarray, damaged: float | np.ndarray):
    """Damage indicator of Eq 24, %: ``100 (1 − IL_healthy / IL_damaged)``."""
    return 100.0 * (1.0 - np.asarray(healthy) / np.asarray(damaged))


def _spread(group: Sequence[InfluenceLine], route: str) -> float:
    """Sum over the lines of ``group`` of the relative bootstrap variances of the
    mid-span and area statistics of ``route`` (NaN without replicates)."""
    total = 0.0
    for g in group:
        line = g.lines[route]
        if len(line.boot_mid) < 2 or not (line.mid > 0 and line.area > 0):
            return float("nan")
        total += np.var(line.boot_mid) / line.mid**2 + np.var(line.boot_area) / line.area**2
    return float(total)


def gls_margin(group: Sequence[InfluenceLine]) -> float:
    """How much smaller the GLS line's bootstrap spread must be than the OLS line's for
    the route rule to take it: the one-sided :data:`GLS_F_LEVEL` quantile of F on
    Σ (n_runs − 1) degrees of freedom each, the sampling error of two spreads estimated
    from the same few runs (the smaller of two noisy spreads is the likelier to be
    underestimated: the winner of the comparison is also the one whose interval is too
    narrow)."""
    nu = sum(max(g.n_runs - 1, 1) for g in group)
    return float(stats.f.ppf(GLS_F_LEVEL, nu, nu))


def best_route(il: InfluenceLine, baselines: Sequence[InfluenceLine] = ()) -> str:
    """The route of :data:`BEST_ROUTE_RULE` for this line (and its baselines)."""
    group = [il, *baselines]
    errors = [g.cross_error_ratio for g in group]
    cross = [r for r in ("cross", "cross-gls") if all(r in g.lines for g in group)]
    if (
        cross
        and all(g.complete_model for g in group)
        and all(np.isfinite(e) and e <= MAX_CROSS_ERROR for e in errors)
    ):
        if len(cross) == 1:
            return cross[0]
        spread = {r: _spread(group, r) for r in cross}
        if all(np.isfinite(v) for v in spread.values()):
            margin = gls_margin(group)
            return "cross-gls" if spread["cross-gls"] * margin < spread["cross"] else "cross"
        return "cross-gls" if max(errors) > GLS_ABOVE else "cross"
    if "weights" in il.lines:
        return "weights"
    return "bridge"


def same_track(a: InfluenceLine, b: InfluenceLine) -> bool | None:
    """Whether two batches were taken on the same track (profile and its condition).

    Compares their mean APs before the bridge (:func:`railopt.influence.track_signature`)
    on the common positions: correlation ≥ :data:`SAME_TRACK_CORRELATION`. The
    profile-free route cancels the profile itself but not the wheel loads' dynamic part,
    which the profile excites and the track's compliance turns into deflection: on the
    simulator's blind test two healthy batches on different track realisations differ by
    1–2 points. None when either batch has no signature.
    """
    if len(a.track_x) < 10 or len(b.track_x) < 10:
        return None
    lo, hi = max(a.track_x[0], b.track_x[0]), min(a.track_x[-1], b.track_x[-1])
    if hi - lo < 5.0:
        return None
    xs = np.arange(lo, hi, 0.25)
    pa, pb = np.interp(xs, a.track_x, a.track_ap), np.interp(xs, b.track_x, b.track_ap)
    if pa.std() == 0 or pb.std() == 0:
        return None
    return bool(np.corrcoef(pa, pb)[0, 1] >= SAME_TRACK_CORRELATION)


def _shared_offset(group: Sequence[InfluenceLine], route: str):
    """Run-weighted mean track-compliance term of a route over a site's batches, and of
    its replicates (None when the route has none)."""
    lines = [g.lines[route] for g in group]
    if all(ln.offset == 0.0 and len(ln.boot_offset) == 0 for ln in lines):
        return None
    w = np.array([g.n_runs for g in group], float)
    c = float(w @ np.array([ln.offset for ln in lines]) / w.sum())
    nb = min(len(ln.boot_offset) for ln in lines)
    cb = w @ np.array([ln.boot_offset[:nb] for ln in lines]) / w.sum() if nb else np.zeros(0)
    return c, cb


def _stats(il, route, what, shared):
    """A batch's statistic, replicates and per-run values, with the site's shared
    compliance in place of its own (``stat + (c_own − c_site) k``, k = 1 at mid-span,
    k = span for the area)."""
    line = il.lines[route]
    value = getattr(line, what)
    boot = getattr(line, f"boot_{what}")
    runs = getattr(line, f"run_{what}")
    if shared is not None:
        k = 1.0 if what == "mid" else float(line.x[-1] - line.x[0])
        c, cb = shared
        value = value + (line.offset - c) * k
        nb = min(len(boot), len(cb), len(line.boot_offset))
        boot = boot[:nb] + (line.boot_offset[:nb] - cb[:nb]) * k
        if len(runs) == len(line.run_offset):
            runs = runs + (line.run_offset - c) * k
    return value, boot, runs


def speed_slope(
    ils: Sequence[InfluenceLine], route: str, what: str, shared=None
) -> tuple[float, float]:
    """Relative change of a per-run statistic per m/s, pooled within batches, and its
    standard error from the pooled residuals (1/(m/s)).

    (0, 0) when the runs' speeds barely vary (pooled SD below :data:`MIN_SPEED_SD_MPS`),
    the runs are too few to leave a residual or the route has no per-run statistics.
    """
    pts = []
    for il in ils:
        vals = _stats(il, route, what, shared)[2]
        v = il.speeds_mps
        if len(vals) != len(v) or len(v) < 2:
            return 0.0, 0.0
        pts.append((v - v.mean(), vals / vals.mean() - 1.0))
    dv, y = (np.concatenate(a) for a in zip(*pts, strict=True))
    den = float(dv @ dv)
    dof = len(dv) - len(pts) - 1  # a mean per batch and the slope
    if den < len(dv) * MIN_SPEED_SD_MPS**2 or dof < 1:
        return 0.0, 0.0
    beta = float(dv @ y) / den
    res = y - beta * dv
    return beta, float(np.sqrt(res @ res / dof / den))


def _adjusted(il, route, what, beta, v_ref, shared=None, factor=1.0):
    """A batch's statistic and its replicates, compliance shared, at the reference speed,
    times ``factor`` (its load level's correction, :mod:`railopt.unit_match`)."""
    value, boot, _ = _stats(il, route, what, shared)
    value, boot = value * factor, boot * factor
    if beta == 0.0:
        return value, boot
    vb = il.boot_speed_mps[: len(boot)]
    return (
        value * (1 + beta * (v_ref - il.speeds_mps.mean())),
        boot * (1 + beta * (v_ref - vb)),
    )


def _pooled(baselines, route, what, beta=0.0, v_ref=0.0, shared=None, factors=None):
    """Run-weighted mean over the baselines of a statistic and of its replicates."""
    w = np.array([b.n_runs for b in baselines], float)
    factors = factors or [1.0] * len(baselines)
    adj = [
        _adjusted(b, route, what, beta, v_ref, shared, f)
        for b, f in zip(baselines, factors, strict=True)
    ]
    value = float(w @ np.array([a[0] for a in adj]) / w.sum())
    reps = [a[1] for a in adj]
    nb = min(len(r) for r in reps)
    boot = (w @ np.array([r[:nb] for r in reps]) / w.sum()) if nb else np.zeros(0)
    return value, boot


def _equal_alpha(h, d, beta, v_ref, iterations: int = 30):
    """Eq 24 with the baseline taken at the same speed parameter α = v/(2 f₁ L).

    A loss of EI lowers the first frequency, f₁ ∝ √(1 − D), so at one speed the damaged
    bridge responds more dynamically than the healthy one did, which Eq 24 would read as
    more damage. The baseline's statistic is moved (along the measured slope β) to the
    speed ``v_ref / √(1 − D)`` at which it had the same α; D and that speed are solved
    together by fixed-point iteration. β = 0 (no speed spread) gives Eq 24 itself.
    """
    h, d = np.asarray(h, float), np.asarray(d, float)
    D = 1.0 - h / d
    if beta == 0.0:
        return 100.0 * D
    for _ in range(iterations):
        Dc = np.clip(D, -0.5, 0.9)
        D = 1.0 - h * (1.0 + beta * v_ref * ((1.0 - Dc) ** -0.5 - 1.0)) / d
    return 100.0 * D


def _point(il, baselines, route, what, beta, v_ref, shared, f):
    """The pooled baselines' statistic and the batch's, with their replicates, adjusted
    (:func:`_adjusted`; ``f``: the load-level factors, batch first)."""
    h, hb = _pooled(baselines, route, what, beta, v_ref, shared, list(f[1:]))
    dvalue, db = _adjusted(il, route, what, beta, v_ref, shared, f[0])
    return h, hb, dvalue, db


def _slope_variance(il, baselines, route, what, slope, v_ref, shared, f) -> float:
    """Var of ln(1 − D) from the speed slope's standard error: the slope is measured on
    the runs (:func:`speed_slope`), so its error moves D along the speed adjustment and
    the equal-α shift (one se each way, halved)."""
    beta, se = slope
    if beta == 0.0 or se == 0.0:
        return 0.0
    q = []
    for b in (beta - se, beta + se):
        h, _, d, _ = _point(il, baselines, route, what, b, v_ref, shared, f)
        q.append(1.0 - float(_equal_alpha(h, d, b, v_ref)) / 100.0)
    if min(q) <= 0:
        return 0.0
    return float((np.log(q[1]) - np.log(q[0])) ** 2 / 4.0)


class _Indicator(NamedTuple):
    """One statistic's Eq 24 (:func:`_indicator`): D (%), its interval, the speed slope
    used, the vehicles' Var of ln(1 − D) (None: none), the one-unit match (or None), the
    Var every later batch of the site shares, its baselines' vehicles' part and the
    wheelsets' levels used (or None)."""

    D: float
    ci: tuple
    beta: float
    var: float | None
    match: object
    shared_var: float
    pooled: float | None
    wheels: object


def _indicator(il, baselines, route, what, adjust=False, wheels=None) -> _Indicator:
    """Eq 24 on one statistic with its bootstrap interval (and the slope used).

    With ``adjust`` the batch and its baselines share one track compliance (it is the
    track's, not the deck's), are compared at one reference speed and, where they are one
    unnamed unit, at one load level; otherwise at their wheelsets' measured levels
    (``wheels``, :func:`_wheelsets`) where those were applied.
    """
    beta, beta_se, v_ref, shared = 0.0, 0.0, 0.0, None
    if adjust:
        group = list({id(g): g for g in [il, *baselines]}.values())  # each batch once
        shared = _shared_offset(group, route)
        beta, beta_se = speed_slope(group, route, what, shared)
        v_ref = float(np.concatenate([g.speeds_mps for g in group]).mean())
    # One unit, unnamed (railopt.unit_match): the batches are put at one load level
    # (never a half-car standing for a carriage's bogie: railopt.assess.analyse_batch).
    vehicles, runs = [b.vehicle for b in baselines], [b.n_runs for b in baselines]
    match = match_levels(il.vehicle, vehicles, [il.n_runs, *runs]) if adjust else None
    f = match.factors if match is not None else [1.0] * (len(baselines) + 1)
    wl = wheels if adjust else None  # None where one unit (match) or no evidence
    if wl is not None and wl.applied:
        f = [a * b for a, b in zip(f, wl.factors, strict=True)]
    h, hb, dvalue, db = _point(il, baselines, route, what, beta, v_ref, shared, f)
    dval = float(_equal_alpha(h, dvalue, beta, v_ref))
    nb = min(len(db), len(hb))
    if nb >= 10:
        reps = _equal_alpha(hb[:nb], db[:nb], beta, v_ref)
        ci = (float(np.percentile(reps, 2.5)), float(np.percentile(reps, 97.5)))
        ci = few_runs(dval, ci, db[:nb], hb[:nb], il.n_runs, runs)
    else:
        ci = (float("nan"), float("nan"))
    if match is not None:
        var = match.var_log
    elif wl is not None and wl.applied:
        var = ratio_variance(il.vehicle, vehicles, runs, what, without=("m_w",))
        var = None if var is None else var + wl.var_log(runs)
    else:
        var = ratio_variance(il.vehicle, vehicles, runs, what)
    floor = METHOD_SD_LOG**2 if adjust else 0.0
    slope = _slope_variance(il, baselines, route, what, (beta, beta_se), v_ref, shared, f)
    ci = widened(dval, ci, (var or 0.0) + floor + slope)
    # What every later batch of the site shares: the baselines' runs and floor, and their
    # vehicles less what the batch cancels of them (a batch of a baseline's own unit).
    shared_var = baseline_variance(hb[:nb], runs, floor)
    pooled = None if match is not None else pooled_variance(vehicles, runs, what, il.vehicle)
    shared_var += pooled or 0.0
    return _Indicator(dval, ci, beta, var, match, shared_var, pooled, wl)


def baseline_variance(hb, baseline_runs: Sequence[int], floor: float = 0.0) -> float:
    """Var of ln h, the pooled baselines' statistic, from their runs (replicates ``hb``,
    the bootstrap's (n − k)/n bias undone, :func:`few_runs`) plus ``floor``: with their
    vehicles' part (:func:`railopt.vehicle_uncertainty.pooled_variance`) the error that
    every later batch of the site shares (docs/network.md, "Shared baselines")."""
    n_h, k_h = int(sum(baseline_runs)), len(baseline_runs)
    hb = np.asarray(hb, float)
    if len(hb) < 2 or n_h - k_h < 1 or not np.mean(hb) != 0:
        return floor
    raw = float(np.var(hb) / np.mean(hb) ** 2)
    return floor + (raw * n_h / (n_h - k_h) if np.isfinite(raw) else 0.0)


def few_runs(d: float, ci, db, hb, n_runs: int, baseline_runs: Sequence[int]):
    """The run bootstrap's interval of D (%) widened for the few runs it resamples.

    A bootstrap over n runs sees (n − 1)/n of the variance of a mean, and its percentile
    interval takes the normal quantile where the spread is itself estimated from n runs:
    at 5 runs a batch's cross-GLS replicates spread 0.2 % where its line stood 2.5 % from
    a same-unit baseline's (docs/network.md, "Few runs"). Each half-width about ``d`` is
    scaled by ``t_ν(0.975) / z(0.975) · √(Σ v_j n_j/(n_j − k_j) / Σ v_j)`` over the
    batch's and the pooled baselines' relative replicate variances v_j (n_j runs in k_j
    batches), ν their Welch–Satterthwaite degrees of freedom.
    """
    n_h, k_h = int(sum(baseline_runs)), len(baseline_runs)
    if n_runs < 2 or n_h - k_h < 1:
        return ci
    raw = np.array([np.var(db) / np.mean(db) ** 2, np.var(hb) / np.mean(hb) ** 2])
    dof = np.array([n_runs - 1.0, n_h - k_h])
    var = raw * (dof + np.array([1.0, k_h])) / dof
    if not (np.all(np.isfinite(var)) and var.sum() > 0):
        return ci
    nu = var.sum() ** 2 / np.sum(var**2 / dof)
    f = stats.t.ppf(0.975, nu) / stats.norm.ppf(0.975) * np.sqrt(var.sum() / raw.sum())
    return (float(d - f * (d - ci[0])), float(d + f * (ci[1] - d)))


def widened(d: float, ci, var_log: float | None):
    """The run bootstrap's interval of D (%) with the vehicle's Var of ln(1 − D) added.

    On ln(1 − D), where the vehicle's errors act as a factor on the line, each half-width
    becomes √(half² + (1.96 σ)²) about the estimate (independent parts in quadrature).
    """
    if var_log is None or not var_log > 0 or not np.all(np.isfinite(ci)):
        return ci
    q = 1.0 - np.array([d, *ci]) / 100.0
    if not np.all(q > 0):
        return ci
    lq = np.log(q)
    z = 1.959964 * np.sqrt(var_log)
    hi_q = lq[0] + np.hypot(lq[1] - lq[0], z)  # the lower D bound
    lo_q = lq[0] - np.hypot(lq[0] - lq[2], z)
    return (float(100 * (1 - np.exp(hi_q))), float(100 * (1 - np.exp(lo_q))))


def damage(
    il: InfluenceLine,
    baseline_ils: Sequence[InfluenceLine],
    route: str = "auto",
    speed_adjust: bool = True,
) -> DamageIndicators:
    """Damage indicators D1, D2 (Eq 24) of a batch against healthy baselines.

    Parameters
    ----------
    il : InfluenceLine
        The batch's MR-ILs (:func:`railopt.influence.mr_il`).
    baseline_ils : sequence of InfluenceLine
        MR-ILs of the healthy baseline batches of the same site; those on the batch's own
        track (:func:`same_track`) are used if any, and of them those of its own unit
        (:func:`railopt.unit_match.one_unit`) if any, pooled by run count.
    route : str
        ``"auto"`` (:data:`BEST_ROUTE_RULE`) or a route the lines have (``"cross"``,
        ``"cross-gls"``, ``"weights"``, ``"bridge"``, ``"profile"``, ``"paper"``).
    speed_adjust : bool
        Compare the best estimates at one reference speed and with one track compliance
        shared by the batch and its baselines (module doc); the paper's indicators never
        are.

    Raises
    ------
    NoBaselineError
        When there is no baseline.
    InputError
        When a baseline belongs to another site or span, or lacks the route.
    """
    site = il.site_id or "this site"
    _check_baselines(il, baseline_ils, site)
    baseline_ils, track_matched = _chosen_baselines(il, baseline_ils)
    route = best_route(il, baseline_ils) if route == "auto" else route
    _check_route(il, baseline_ils, route, site)
    wheels = _wheelsets(il, baseline_ils) if speed_adjust and track_matched else None
    i1 = _indicator(il, baseline_ils, route, "mid", speed_adjust, wheels)
    i2 = _indicator(il, baseline_ils, route, "area", speed_adjust, wheels)
    p1, p2 = (_indicator(il, baseline_ils, "paper", what) for what in ("mid", "area"))
    by_route = {}
    for r in il.lines:
        if all(r in b.lines for b in baseline_ils):
            adj = speed_adjust and r != "paper"
            by_route[r] = tuple(
                _indicator(il, baseline_ils, r, what, adj, wheels).D for what in ("mid", "area")
            )

    def sd(v):
        return None if v is None else 100 * float(np.sqrt(v))

    return DamageIndicators(
        D1_percent=i1.D,
        D2_percent=i2.D,
        D1_ci95=i1.ci,
        D2_ci95=i2.ci,
        D1_paper_percent=p1.D,
        D2_paper_percent=p2.D,
        D1_paper_ci95=p1.ci,
        D2_paper_ci95=p2.ci,
        mid_span_il=float(il.lines["paper"].mid),
        il_area=float(il.lines["paper"].area),
        route=route,
        by_route=by_route,
        n_runs=il.n_runs,
        n_baseline_runs=int(sum(b.n_runs for b in baseline_ils)),
        speed_slope_per_mps=(i1.beta, i2.beta),
        same_track_baselines=track_matched,
        vehicle_sd_percent=(sd(i1.var), sd(i2.var)),
        one_unit_rms_percent=None if i1.match is None else 100 * i1.match.rms,
        baseline_sd_percent=(sd(i1.shared_var), sd(i2.shared_var)),
        baseline_vehicle_sd_percent=(sd(i1.pooled), sd(i2.pooled)),
        wheelsets=None if i1.wheels is None else _wheelsets_json(i1.wheels),
    )


def _check_baselines(il: InfluenceLine, baselines: Sequence[InfluenceLine], site: str) -> None:
    """Refuse no baseline, or one of another site or span."""
    if not baselines:
        raise NoBaselineError(
            f"site {site}: no healthy baseline batch (site.healthy = true) to compare with"
        )
    for b in baselines:
        if il.site_id and b.site_id and b.site_id != il.site_id:
            raise InputError(f"baseline of site {b.site_id} given for site {il.site_id}")
        if abs(b.bridge_length_m - il.bridge_length_m) > 1e-6:
            raise InputError(
                f"site {site}: baseline span {b.bridge_length_m} m differs from "
                f"{il.bridge_length_m} m"
            )


def _chosen_baselines(il: InfluenceLine, baselines: Sequence[InfluenceLine]):
    """The baselines on the batch's own track when there are any (else all of them),
    and of those its own unit's when it names none but one of them is its unit's
    (:mod:`railopt.unit_match`: their load levels then cancel); and whether the track
    matched."""
    matches = [same_track(il, b) for b in baselines]
    track_matched = any(m is True for m in matches)
    if track_matched:
        baselines = [b for b, m in zip(baselines, matches, strict=True) if m is True]
    own_unit = [b for b in baselines if one_unit(il.vehicle, b.vehicle)]
    return own_unit or list(baselines), track_matched


def _check_route(il: InfluenceLine, baselines, route: str, site: str) -> None:
    """Refuse a route that cannot tell the deflection from the profile, that a line
    lacks, or whose line comes out upward."""
    if route == "bridge" and "cross" not in il.lines and il.spacing_m >= il.bridge_length_m:
        # Eq 16 then compares the profile at points d apart: on a rough track that
        # difference is as large as the deflection itself.
        raise InputError(
            f"site {site}: the axles are {il.spacing_m:.2f} m apart, longer than the "
            f"{il.bridge_length_m:g} m span, so they are never on it together and the runs' "
            "loads do not vary (site means): the deflection cannot be told from the track "
            "profile (a bogie shorter than the span, or runs of known mass, are needed)"
        )
    if route not in il.lines or any(route not in b.lines for b in baselines):
        raise InputError(f"site {site}: the {route!r} MR-IL was not computed for every batch")
    # A deck deflects downward under the train (positive, FORMAT): an upward line says the
    # signals follow the other sign convention, which the axles' agreement cannot see
    # when every channel is inverted (the samples inverted: D1 8.64 instead of 9.23).
    if route != "paper" and not il.lines[route].mid > 0:
        raise InputError(
            f"the MR-IL comes out upward at mid-span ({il.lines[route].mid:.3g} m/N, route "
            f"{route}): check the signs of the bogie signals (down positive; pitch positive "
            "when the leading end moves down)"
        )


def _wheelsets(il, baselines):
    """The wheelsets of a batch and its baselines on its own track, measured against each
    other (:mod:`railopt.wheelsets`), once for every statistic and route; None where they
    are one unnamed unit (then at one load level already) or carry no evidence."""
    vehicles = [b.vehicle for b in baselines]
    if match_levels(il.vehicle, vehicles, [il.n_runs, *[b.n_runs for b in baselines]]):
        return None
    return wheelset_levels([il.vehicle, *vehicles])


def _wheelsets_json(wl) -> dict:
    """The ``wheelsets`` entry of :class:`DamageIndicators` from a WheelsetLevels."""
    pct = 100 * (np.exp(wl.mu) - 1)
    return {
        "batch_percent": float(pct[0]),
        "baselines_percent": [float(p) for p in pct[1:]],
        "sd_percent": [100 * float(np.sqrt(v)) for v in np.diag(wl.cov)],
        "evidence_sd_percent": [100 * v for v in wl.evidence_sd],
        "applied": bool(wl.applied),
        "note": wl.note,
    }
