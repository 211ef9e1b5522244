"""``railopt status``: one row per site of a store, and each site's EWMA chart.

:func:`site_chart` is the one place that turns a site's stored history into the alarm
chart of :mod:`railopt.monitor`: ``ingest`` stores its state, ``status`` reads it and
``trend`` draws it.

``status --json`` writes::

    {"sites": [{"site_id": ..., "batches": n, "baselines": n,
                "latest": {"path": ..., "period_start": ..., "period_end": ...,
                           "healthy": ..., "D1_percent": ..., "D2_percent": ...,
                           "D1_ci95": [lo, hi], "D2_ci95": [lo, hi], "error": ...,
                           "network_level": null | {"delta_percent": ..., ...}},
                "alarm": true | false, "alarm_since": <period_end or null>,
                "ewma": Z, "limit": h, "shared_sd_percent": τ,
                "detectable_percent": the step of D1 seen within 4 batches or null,
                "false_alarm_chance_52": the model's chance of a false alarm or null,
                "trend_points_per_week": slope or null,
                "location": null}],
     "expected_false_alarms_52": their sum,
     "units": [{"unit_id": ..., "level_percent": ..., "sd_percent": ..., "sites": n,
                "batches": n}]}

``false_alarm_chance_52`` is the chance, by the alarm rule's own model, that the site,
were it healthy, would alarm within 52 batches of a fresh chart (its limit and its
baselines' shared error: :meth:`railopt.monitor.Chart.false_alarm_chance`); their sum
over the sites is the false alarms a year of weekly batches would bring if none were
damaged: what the store's guarantee (``ingest --guarantee``) trades against detection.

Where the batches name their units and the units run over other sites of the store,
D1, D2 and their intervals (in ``latest``, the chart and ``trend``) have the unit's load
level against its baselines' taken out (:mod:`railopt.unit_levels`): ``network_level``
gives the level difference taken out (``delta_percent``, its sd) and the values as
assessed (``as_assessed``); null where the network cannot tell the levels. ``units``
lists each named unit's level (its load against the fleet's mean, from every site's
batches; empty where the records name too few units).

``location`` is null: D1 and D2 are mid-span and area indicators of the whole span, and
railopt does not locate damage. ``trend_points_per_week`` is the least-squares slope of
D1 over the site's last :data:`TREND_BATCHES` charted batches (at least 3).
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import date

import numpy as np

from .monitor import GUARANTEE, Chart, InControl, chart, in_control
from .report import interval, markdown_table
from .store import AssessmentRecord, Store, StoreError
from .unit_levels import corrected_history, fit_levels, unit_table

#: Charted batches the trend's slope is fitted to.
TREND_BATCHES = 8
#: Batches of the false-alarm chance in ``status`` (a year of weekly batches).
YEAR_BATCHES = 52


@dataclass(frozen=True, eq=False)
class SiteChart:
    """A site's history, the batches on its chart (in order) and the chart."""

    history: tuple[AssessmentRecord, ...]
    charted: tuple[AssessmentRecord, ...]
    base: InControl
    chart: Chart

    @property
    def alarm_since(self) -> str | None:
        i = self.chart.alarm_index
        return None if i is None else self.charted[i].batch.period_end

    def alarm_state(self) -> dict:
        """The ``alarms`` row of the store (without site and time)."""
        stat = self.chart.statistic
        return {
            "alarm": int(self.chart.alarm_index is not None),
            "alarm_since": self.alarm_since,
            "statistic": float(stat[-1]) if len(stat) else None,
            "limit_value": self.chart.limit,
            "mean_percent": self.base.mean_percent,
            "sd_percent": self.base.sd_percent,
            "lam": self.chart.lam,
            "arl0": self.chart.arl0,
            "charted": len(self.charted),
        }

    def trend_points_per_week(self) -> float | None:
        """Least-squares slope of D1 over the last :data:`TREND_BATCHES` charted batches."""
        last = self.charted[-TREND_BATCHES:]
        if len(last) < 3:
            return None
        t = np.array([date.fromisoformat(r.batch.period_end).toordinal() for r in last]) / 7
        if np.ptp(t) == 0:
            return None
        return float(np.polyfit(t, [r.d1 for r in last], 1)[0])


def guarantee_of(store: Store) -> float:
    """The store's guarantee of its alarm limits (``ingest --guarantee``; default
    :data:`railopt.monitor.GUARANTEE`)."""
    value = store.settings().get("guarantee", GUARANTEE)
    try:
        return float(value)
    except ValueError:
        raise StoreError(
            f"{store.folder}: its guarantee setting {value!r} is not a number"
        ) from None


def histories(store: Store) -> dict:
    """Every site's history (:meth:`Store.history`), by site."""
    return {s: store.history(s) for s in store.sites()}


def network_chart(all_histories: dict, site: str, guarantee: float = GUARANTEE) -> SiteChart:
    """:func:`site_chart` of ``site`` with its units' load levels from the network's other
    sites (:mod:`railopt.unit_levels`; as assessed where they do not tell them)."""
    return site_chart(all_histories[site], guarantee, fit_levels(all_histories, left_out=site))


def chart_of(store: Store, site: str, all_histories: dict | None = None) -> SiteChart:
    """:func:`network_chart` of a site of ``store``, at the store's guarantee."""
    return network_chart(all_histories or histories(store), site, guarantee_of(store))


def site_chart(history, guarantee: float = GUARANTEE, levels=None) -> SiteChart:
    """The chart of a site (:mod:`railopt.monitor`): its batches that are not baselines,
    have a D1 and end after its latest healthy baseline; with ``levels``
    (:class:`railopt.unit_levels.UnitLevels`) their units' level differences taken out."""
    history = corrected_history(history, levels)
    healthy = [r for r in history if r.batch.healthy is True]
    last = max((r.batch.period_end for r in healthy), default=None)
    charted = tuple(
        r
        for r in history
        if r.batch.healthy is not True
        and r.d1 is not None
        and last is not None
        and r.batch.period_end > last
    )
    base = in_control([r.d1 for r in healthy])
    shared = [(r.row.get("baseline_sd_percent") or [None])[0] for r in charted]
    c = chart(
        [r.d1 for r in charted], [r.d1_ci for r in charted], base, shared, guarantee=guarantee
    )
    return SiteChart(history, charted, base, c)


def _latest(r: AssessmentRecord) -> dict:
    return {
        "path": r.batch.path,
        "period_start": r.batch.period_start,
        "period_end": r.batch.period_end,
        "healthy": r.batch.healthy,
        "D1_percent": r.d1,
        "D2_percent": r.d2,
        "D1_ci95": None if r.d1_ci is None else list(r.d1_ci),
        "D2_ci95": None if r.d2_ci is None else list(r.d2_ci),
        "error": r.error,
        "network_level": r.row.get("network_level"),
    }


def site_status(store: Store, site: str, all_histories: dict | None = None) -> dict:
    """The ``status --json`` entry of one site (module doc)."""
    sc = chart_of(store, site, all_histories)
    state = store.alarm(site) or sc.alarm_state()
    stat = sc.chart.statistic
    return {
        "site_id": site,
        "batches": len(sc.history),
        "baselines": sc.base.n,
        "latest": _latest(sc.history[-1]) if sc.history else None,
        "alarm": bool(state["alarm"]),
        "alarm_since": state["alarm_since"],
        "ewma": float(stat[-1]) if len(stat) else None,
        "limit": sc.chart.limit,
        "shared_sd_percent": sc.chart.shared_sd_percent,
        "detectable_percent": sc.chart.detectable_percent,
        "false_alarm_chance_52": sc.chart.false_alarm_chance(YEAR_BATCHES),
        "trend_points_per_week": sc.trend_points_per_week(),
        "location": None,
    }


def status_json(store: Store) -> dict:
    """``{"sites": [...]}`` of every site of the store."""
    every = histories(store)
    sites = [site_status(store, s, every) for s in store.sites()]
    chances = [s["false_alarm_chance_52"] for s in sites if s["false_alarm_chance_52"] is not None]
    return {
        "sites": sites,
        "expected_false_alarms_52": float(sum(chances)),
        "units": unit_table(fit_levels(every)),
    }


def status_table(data: dict) -> str:
    """The sites as a Markdown table (``railopt status`` without ``--json``)."""

    rows = []
    for s in data["sites"]:
        la = s["latest"] or {}
        trend = s["trend_points_per_week"]
        alarm = f"ALARM since {s['alarm_since']}" if s["alarm"] else "–"
        rows.append(
            [
                s["site_id"],
                s["batches"],
                la.get("period_end", "–"),
                la.get("D1_percent"),
                interval(la.get("D1_ci95"), 1),
                la.get("D2_percent"),
                interval(la.get("D2_ci95"), 1),
                "–",
                "–" if trend is None else f"{trend:+.2f}/wk",
                "–" if s["ewma"] is None else f"{s['ewma']:.2f} / {s['limit']:.2f}",
                "–" if s["detectable_percent"] is None else f"{s['detectable_percent']:.1f}",
                alarm,
            ]
        )
    header = ["site", "batches", "latest", "D1", "D1 95 %", "D2", "D2 95 %", "location"]
    header += ["trend D1", "EWMA / limit", "sees (4 batches)", "alarm"]
    watched = sum(s["false_alarm_chance_52"] is not None for s in data["sites"])
    levelled = sum(bool((s["latest"] or {}).get("network_level")) for s in data["sites"])
    note = (
        f"\n\nThe latest D1, D2 of {levelled} site(s): their unit's load level against their "
        "baselines' taken out, from the units' batches at the other sites (network_level "
        "in --json)"
        if levelled
        else ""
    )
    false = (
        f"\n\nFalse alarms the rule expects in {YEAR_BATCHES} batches of each of the "
        f"{watched} charted sites were none damaged: "
        f"{data['expected_false_alarms_52']:.2f} (its guarantee sets it: ingest --guarantee)"
        if watched
        else ""
    )
    return markdown_table(header, rows) + note + false + _units_table(data.get("units"))


def _units_table(units) -> str:
    """The fleet's units of ``status --json`` as a Markdown table ('' without)."""
    if not units:
        return ""
    rows = [
        [
            u["unit_id"],
            f"{u['level_percent']:+.2f} %",
            f"{u['sd_percent']:.2f}",
            u["sites"],
            u["batches"],
        ]  # fmt: skip
        for u in units
    ]
    head = ["unit", "load level against the fleet's mean", "sd (points)", "sites", "batches"]
    return "\n\nThe fleet's units, from every site's batches:\n\n" + markdown_table(head, rows)


__all__ = [
    "SiteChart",
    "chart_of",
    "guarantee_of",
    "histories",
    "network_chart",
    "site_chart",
    "site_status",
    "status_json",
    "status_table",
]
