"""``railopt trend SITE``: a site's D1 and D2 over time, its EWMA chart and alarm.

``trend.csv`` has one row per batch of the site (in order of period end): ``path``,
``period_start``, ``period_end``, ``healthy``, ``charted`` (on the alarm chart: not a
baseline, after the latest one), ``D1_percent``, ``D1_lo``, ``D1_hi``, ``D2_percent``,
``D2_lo``, ``D2_hi`` (%), and for charted batches ``sd_percent`` (σᵢ, points), ``z``,
``ewma`` (Zᵢ), ``limit`` (h) and ``alarm`` (1 from the batch that raised it on), then
``unit_id``, and where the network's other sites told the batch's unit's load level
(:mod:`railopt.unit_levels`) the level difference taken out, ``level_delta_percent``,
and D1 as assessed, ``D1_as_assessed``.
``trend.png``: D1 and D2 with their 95 % intervals against period end (baselines
hollow; D1 as assessed grey where the unit's level was taken out), the alarm's first
batch marked; below, the EWMA statistic with its limit.
"""

from __future__ import annotations

import csv
from datetime import date
from pathlib import Path

from .errors import InputError
from .status import SiteChart, chart_of
from .store import Store

COLUMNS = (
    "path",
    "period_start",
    "period_end",
    "healthy",
    "charted",
    "D1_percent",
    "D1_lo",
    "D1_hi",
    "D2_percent",
    "D2_lo",
    "D2_hi",
    "sd_percent",
    "z",
    "ewma",
    "limit",
    "alarm",
    "unit_id",
    "level_delta_percent",
    "D1_as_assessed",
)


def trend_rows(sc: SiteChart) -> list[dict]:
    """The rows of ``trend.csv`` (module doc)."""
    index = {id(r): i for i, r in enumerate(sc.charted)}
    alarm_at = sc.chart.alarm_index
    rows = []
    for r in sc.history:
        i = index.get(id(r))
        row = {
            "path": r.batch.path,
            "period_start": r.batch.period_start,
            "period_end": r.batch.period_end,
            "healthy": r.batch.healthy,
            "charted": int(i is not None),
            "D1_percent": r.d1,
            "D1_lo": r.d1_ci[0] if r.d1_ci else None,
            "D1_hi": r.d1_ci[1] if r.d1_ci else None,
            "D2_percent": r.d2,
            "D2_lo": r.d2_ci[0] if r.d2_ci else None,
            "D2_hi": r.d2_ci[1] if r.d2_ci else None,
            "unit_id": r.batch.unit_id,
        }
        level = r.row.get("network_level")
        if level:
            row["level_delta_percent"] = level["delta_percent"]
            row["D1_as_assessed"] = level["as_assessed"]["D1_percent"]
        if i is not None:
            row |= {
                "sd_percent": float(sc.chart.sd_percent[i]),
                "z": float(sc.chart.z[i]),
                "ewma": float(sc.chart.statistic[i]),
                "limit": sc.chart.limit,
                "alarm": int(alarm_at is not None and i >= alarm_at),
            }
        rows.append(row)
    return rows


def _or(value, default):
    return default if value is None else value


def _errorbars(ax, rows, key, color, label, offset_days):
    from matplotlib.dates import date2num

    for hollow in (False, True):
        sel = [r for r in rows if r[f"{key}_percent"] is not None and bool(r["healthy"]) == hollow]
        if not sel:
            continue
        x = [date2num(date.fromisoformat(r["period_end"])) + offset_days for r in sel]
        y = [r[f"{key}_percent"] for r in sel]
        lo = [r[f"{key}_percent"] - _or(r[f"{key}_lo"], r[f"{key}_percent"]) for r in sel]
        hi = [_or(r[f"{key}_hi"], r[f"{key}_percent"]) - r[f"{key}_percent"] for r in sel]
        ax.errorbar(
            x,
            y,
            yerr=[lo, hi],
            fmt="o",
            ms=4,
            color=color,
            mfc="white" if hollow else color,
            capsize=2,
            lw=0.8,
            label=f"{label} (baselines hollow)" if not hollow else None,
        )


def fig_trend(sc: SiteChart, rows: list[dict], path: Path, site: str) -> Path:
    """``trend.png`` (module doc)."""
    from matplotlib.dates import date2num

    from .report import _plt, _save

    plt = _plt()
    fig, (ax, bx) = plt.subplots(2, 1, figsize=(8, 6), sharex=True, height_ratios=(2, 1))
    _errorbars(ax, rows, "D1", "C0", "D1", -0.6)
    _errorbars(ax, rows, "D2", "C1", "D2", 0.6)
    moved = [r for r in rows if r.get("D1_as_assessed") is not None]
    if moved:
        x = [date2num(date.fromisoformat(r["period_end"])) - 0.6 for r in moved]
        ax.plot(x, [r["D1_as_assessed"] for r in moved], ".", color="0.6", ms=4,
                label="D1 as assessed (its unit's level since taken out)")  # fmt: skip
    ax.axhline(0.0, color="0.6", lw=0.6)
    ax.set_ylabel("loss of EI, D (%)")
    ax.set_title(f"Site {site}: D over time, EWMA chart of D1")
    charted = [r for r in rows if r["charted"]]
    if charted:
        x = [date2num(date.fromisoformat(r["period_end"])) for r in charted]
        bx.plot(x, [r["ewma"] for r in charted], ".-", color="C0", label="EWMA of z(D1)")
        c = sc.chart
        label = f"limit h (ARL₀ {c.arl0:g}; shared τ {c.shared_sd_percent:.1f} points)"
        bx.axhline(c.limit, color="C3", ls="--", lw=1, label=label)
    if sc.alarm_since is not None:
        xa = date2num(date.fromisoformat(sc.alarm_since))
        for a in (ax, bx):
            a.axvline(xa, color="C3", lw=1.2, alpha=0.7)
        ax.text(xa, ax.get_ylim()[1], " alarm", color="C3", va="top", fontsize=8)
    top = max([sc.chart.limit] + [r["ewma"] for r in charted])
    bx.set_ylim(0.0, 1.15 * top)
    bx.set_ylabel("EWMA Z")
    bx.set_xlabel("period end")
    bx.xaxis_date()
    for a in (ax, bx):
        a.legend(fontsize=7, loc="upper left")
    fig.autofmt_xdate()
    return _save(fig, path)


def write_trend(store: Store, site: str, out: Path) -> tuple[Path, Path]:
    """``out/trend.csv`` and ``out/trend.png`` of ``site``; :class:`InputError` if the
    store has no assessed batch of it."""
    sc = chart_of(store, site)
    if not sc.history:
        known = ", ".join(store.sites()) or "none"
        raise InputError(f"site {site!r}: not in the store {store.folder} (sites: {known})")
    rows = trend_rows(sc)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "trend.csv", "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS, restval="")
        w.writeheader()
        w.writerows({k: ("" if v is None else v) for k, v in r.items()} for r in rows)
    return out / "trend.csv", fig_trend(sc, rows, out / "trend.png", site)


__all__ = ["COLUMNS", "trend_rows", "write_trend"]
