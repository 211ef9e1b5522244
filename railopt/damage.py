"""Stage 3: influence lines of a batch and of its site's healthy baselines → damage (Eq 24).

Eq 24: ``D = 100 (1 − IL_healthy / IL_damaged)``, with IL the mean mid-span MR-IL (D1)
or the area under the mean MR-IL (D2): the MR-IL scales with 1/EI, so D is the loss of
flexural rigidity.

``D1_paper`` / ``D2_paper`` apply it to the raw fundamental MR-IL J⁰ of the paper
(Eq 16–17 per run), which carries the track profile and the track's compliance.
``D1`` / ``D2`` are the project's best estimates of the loss of EI: the same formula on
the line of the chosen route (:data:`BEST_ROUTE_RULE`), where the profile and the track
compliance are removed. Intervals are bootstrap 95 % percentile intervals over the runs
of the batch and of its baselines (independent resamples, same λ).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from .errors import InputError, RailoptError
from .influence import InfluenceLine

#: How ``route="auto"`` picks the best estimate: the profile-free cross MR-IL when the
#: bogie's axle spacing leaves it at least half the span (L − d ≥ L/2), else the bridge
#: part of the joint J⁰ (compliance removed; the profile is then not removed).
BEST_ROUTE_RULE = "cross if L - d >= L/2 else bridge"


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
        Route of the best estimates (``"cross"``, ``"bridge"`` or ``"profile"``).
    by_route : dict
        ``{route: (D1, D2)}`` for every route both lines have, %.
    n_runs, n_baseline_runs : int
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
        }


def eq24(healthy: float | np.ndarray, damaged: float | np.ndarray):
    """Damage indicator of Eq 24, %: ``100 (1 − IL_healthy / IL_damaged)``."""
    return 100.0 * (1.0 - np.asarray(healthy) / np.asarray(damaged))


def best_route(il: InfluenceLine) -> str:
    """The route of :data:`BEST_ROUTE_RULE` for this line's span and axle spacing."""
    L, d = il.bridge_length_m, il.spacing_m
    if "cross" in il.lines and L - d >= 0.5 * L:
        return "cross"
    return "bridge"


def _pooled(baselines: Sequence[InfluenceLine], route: str, what: str):
    """Run-weighted mean over the baselines of a statistic and of its replicates."""
    w = np.array([b.n_runs for b in baselines], float)
    vals = np.array([getattr(b.lines[route], what) for b in baselines])
    value = float(w @ vals / w.sum())
    reps = [getattr(b.lines[route], f"boot_{what}") for b in baselines]
    nb = min(len(r) for r in reps)
    boot = (w @ np.array([r[:nb] for r in reps]) / w.sum()) if nb else np.zeros(0)
    return value, boot


def _indicator(il, baselines, route, what):
    """Eq 24 on one statistic with its bootstrap interval."""
    h, hb = _pooled(baselines, route, what)
    line = il.lines[route]
    dval = float(eq24(h, getattr(line, what)))
    db = getattr(line, f"boot_{what}")
    nb = min(len(db), len(hb))
    if nb >= 10:
        reps = eq24(hb[:nb], db[:nb])
        ci = (float(np.percentile(reps, 2.5)), float(np.percentile(reps, 97.5)))
    else:
        ci = (float("nan"), float("nan"))
    return dval, ci


def damage(
    il: InfluenceLine, baseline_ils: Sequence[InfluenceLine], route: str = "auto"
) -> DamageIndicators:
    """Damage indicators D1, D2 (Eq 24) of a batch against healthy baselines.

    Parameters
    ----------
    il : InfluenceLine
        The batch's MR-ILs (:func:`railopt.influence.mr_il`).
    baseline_ils : sequence of InfluenceLine
        MR-ILs of the healthy baseline batches of the same site (pooled by run count).
    route : str
        ``"auto"`` (:data:`BEST_ROUTE_RULE`), ``"cross"``, ``"bridge"`` or ``"profile"``.

    Raises
    ------
    NoBaselineError
        When there is no baseline.
    InputError
        When a baseline belongs to another site or span, or lacks the route.
    """
    site = il.site_id or "this site"
    if not baseline_ils:
        raise NoBaselineError(
            f"site {site}: no healthy baseline batch (site.healthy = true) to compare with"
        )
    for b in baseline_ils:
        if il.site_id and b.site_id and b.site_id != il.site_id:
            raise InputError(f"baseline of site {b.site_id} given for site {il.site_id}")
        if abs(b.bridge_length_m - il.bridge_length_m) > 1e-6:
            raise InputError(
                f"site {site}: baseline span {b.bridge_length_m} m differs from "
                f"{il.bridge_length_m} m"
            )
    route = best_route(il) if route == "auto" else route
    if route not in il.lines or any(route not in b.lines for b in baseline_ils):
        raise InputError(f"site {site}: the {route!r} MR-IL was not computed for every batch")
    d1, c1 = _indicator(il, baseline_ils, route, "mid")
    d2, c2 = _indicator(il, baseline_ils, route, "area")
    p1, pc1 = _indicator(il, baseline_ils, "paper", "mid")
    p2, pc2 = _indicator(il, baseline_ils, "paper", "area")
    by_route = {}
    for r in il.lines:
        if all(r in b.lines for b in baseline_ils):
            by_route[r] = (
                float(eq24(_pooled(baseline_ils, r, "mid")[0], il.lines[r].mid)),
                float(eq24(_pooled(baseline_ils, r, "area")[0], il.lines[r].area)),
            )
    return DamageIndicators(
        D1_percent=d1,
        D2_percent=d2,
        D1_ci95=c1,
        D2_ci95=c2,
        D1_paper_percent=p1,
        D2_paper_percent=p2,
        D1_paper_ci95=pc1,
        D2_paper_ci95=pc2,
        mid_span_il=float(il.lines["paper"].mid),
        il_area=float(il.lines["paper"].area),
        route=route,
        by_route=by_route,
        n_runs=il.n_runs,
        n_baseline_runs=int(sum(b.n_runs for b in baseline_ils)),
    )
