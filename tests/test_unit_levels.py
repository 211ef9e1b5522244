"""The units' load levels across a network (railopt/unit_levels.py), on networks whose
records are drawn from the module's own model with known levels, losses and scatter:
the levels come back, a site's own loss is never taken for its units', what the records
cannot tell is left alone, and the corrected intervals hold."""

from __future__ import annotations

import csv
import math
from dataclasses import replace
from datetime import date, timedelta

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from railopt.ingest import update_alarm
from railopt.status import network_chart, site_chart, status_json, status_table
from railopt.store import AssessmentRecord, BatchRecord, Store
from railopt.trend import write_trend
from railopt.unit_levels import (
    MIN_SITES,
    baseline_shares,
    corrected_history,
    fit_levels,
)

START = date(2026, 1, 5)


def _record(site, week, unit, healthy, y, run_sd, vehicle_sd, runs=5):
    """A record of D1 = D2 = 100 (1 − e^−y) with the interval its runs and vehicle give."""
    half = 1.959964 * math.hypot(run_sd, vehicle_sd)
    d = 100 * (1 - math.exp(-y))
    ci = (100 * (1 - math.exp(-y + half)), 100 * (1 - math.exp(-y - half)))
    end = START + timedelta(weeks=week, days=6)
    batch = BatchRecord(
        week, f"{site}/week-{week + 1:02d}", "0" * 64, site, True if healthy else None,
        (end - timedelta(days=6)).isoformat(), end.isoformat(), unit, runs, None,
    )  # fmt: skip
    row = {
        "vehicle_sd_percent": [100 * vehicle_sd] * 2,
        "baseline_sd_percent": [100 * math.hypot(run_sd, vehicle_sd) / 2] * 2,
        "baseline_vehicle_sd_percent": [100 * vehicle_sd / 2] * 2,
    }
    return AssessmentRecord(batch, d, ci, d, ci, "cross", 4, None, row)


def network(seed, n_sites=12, n_units=8, weeks=30, n_base=4, level_sd=0.02, run_sd=0.004,
            losses=None, named=True, site_sd=0.0):  # fmt: skip
    """Histories of a network whose records follow the module's model: unit levels ℓ
    (sd ``level_sd``), site offsets (``site_sd``), losses (site → y per week) and run
    scatter; each baseline's D is its comparison with itself, 0, as railopt's. Returns
    (histories, levels, true y of each record without ℓ)."""
    rng = np.random.default_rng(seed)
    levels = rng.normal(0, level_sd, n_units)
    losses = losses or {}
    hist, truth = {}, {}
    for s in range(n_sites):
        site = f"site-{s + 1:02d}"
        roster = rng.integers(n_units, size=weeks)
        beta = rng.normal(0, site_sd)
        base = levels[roster[:n_base]].mean()
        loss = losses.get(site, np.zeros(weeks))
        recs = []
        for w in range(weeks):
            unit = f"unit-{roster[w] + 1}" if named else None
            if w < n_base:
                recs.append(_record(site, w, unit, True, 0.0, run_sd, 0.0))
                truth[(site, w)] = 0.0
                continue
            clean = beta + loss[w]
            y = clean + levels[roster[w]] - base + rng.normal(0, run_sd)
            recs.append(_record(site, w, unit, False, y, run_sd, math.sqrt(2) * level_sd))
            truth[(site, w)] = clean
        hist[site] = recs
    return hist, levels, truth


def step(weeks, onset, size_percent):
    y = np.zeros(weeks)
    y[onset:] = -math.log1p(-size_percent / 100)
    return y


def _y(d):
    return -math.log1p(-d / 100)


@settings(max_examples=12, deadline=None)
@given(st.integers(0, 10_000), st.integers(4, 10))
def test_levels_come_back_and_take_the_units_out(seed, n_units):
    hist, levels, truth = network(seed, n_units=n_units)
    site = "site-01"
    lv = fit_levels(hist, left_out=site)
    assert lv is not None and lv.left_out == site
    true = dict(zip([f"unit-{k + 1}" for k in range(n_units)], levels - levels.mean(), strict=True))
    for u, est, var in zip(lv.units, lv.level, np.diag(lv.cov), strict=True):
        assert abs(est - true[u]) <= 5 * math.sqrt(var) + 1e-4
    before = [_y(r.d1) - truth[(site, r.batch.id)] for r in hist[site]]
    after = [_y(r.d1) - truth[(site, r.batch.id)] for r in corrected_history(hist[site], lv)]
    # what is left is about the runs' 0.4 % (the units' levels were 2 % apart)
    rms = np.sqrt(np.mean(np.square(after)))
    assert rms < 1.5 * 0.004 and rms <= np.sqrt(np.mean(np.square(before)))


def test_a_sites_own_loss_is_not_taken_for_its_units():
    weeks = 30
    losses = {"site-01": step(weeks, 10, 5.0)}
    # and three other sites lose 6 % from week 12: the robust fit weighs them little
    losses |= {f"site-0{k}": step(weeks, 12, 6.0) for k in (2, 3, 4)}
    hist, _, _ = network(3, losses=losses)
    lv = fit_levels(hist, left_out="site-01")
    after = corrected_history(hist["site-01"], lv)
    late = [r.d1 for r in after[10:]]
    early = [r.d1 for r in after[4:10]]
    assert abs(np.mean(late) - 5.0) < 0.5
    assert abs(np.mean(early)) < 0.5
    # the level differences are what was taken out: the same with the damaged sites healthy
    clean, _, _ = network(3)
    lv0 = fit_levels(clean, left_out="site-01")
    assert np.max(np.abs(lv.level - lv0.level)) < 0.003


def test_what_the_records_cannot_tell_is_left_alone():
    hist, _, _ = network(5)
    # a unit seen at no other site: the records of it stay as assessed
    lone = hist["site-01"][20]
    lone = replace(lone, batch=replace(lone.batch, unit_id="unit-new"))
    hist["site-01"][20] = lone
    lv = fit_levels(hist, left_out="site-01")
    assert not lv.usable("unit-new")
    out = corrected_history(hist["site-01"], lv)
    assert out[20] is lone and out[21] is not hist["site-01"][21]
    # units seen at fewer than MIN_SITES other sites
    few = {s: hist[s] for s in list(hist)[:MIN_SITES]}
    lv_few = fit_levels(few, left_out="site-01")
    assert lv_few is None or not any(lv_few.usable(u) for u in lv_few.units)
    # unnamed units: nothing to fit, nothing changed
    unnamed, _, _ = network(5, named=False)
    assert fit_levels(unnamed) is None
    assert baseline_shares(unnamed["site-01"]) is None
    assert corrected_history(unnamed["site-01"], None) == tuple(unnamed["site-01"])


def test_corrected_intervals_hold_and_narrow():
    hist, _, truth = network(11, site_sd=0.0)
    held, n, widths, widths0 = 0, 0, [], []
    for site in hist:
        lv = fit_levels(hist, left_out=site)
        for r0, r in zip(hist[site], corrected_history(hist[site], lv), strict=True):
            if r0.batch.healthy:  # a baseline against itself: left as it is
                assert r is r0
                continue
            d_true = 100 * (1 - math.exp(-truth[(site, r.batch.id)]))
            held += r.d1_ci[0] <= d_true <= r.d1_ci[1]
            n += 1
            widths.append(r.d1_ci[1] - r.d1_ci[0])
            widths0.append(r0.d1_ci[1] - r0.d1_ci[0])
            assert r.row["network_level"]["as_assessed"]["D1_percent"] == r0.d1
    assert held / n >= 0.9
    assert np.median(widths) < 0.5 * np.median(widths0)


def test_a_4_percent_step_alarms_within_4_batches_with_the_network_not_without():
    weeks, onset = 30, 12
    hist, _, _ = network(21, n_sites=16, losses={"site-01": step(weeks, onset, 4.0)})
    with_levels = network_chart(hist, "site-01")
    alone = site_chart(hist["site-01"])
    first = with_levels.charted[0].batch.id
    assert with_levels.chart.alarm_index is not None
    assert 0 <= with_levels.chart.alarm_index + first - onset <= 4
    # its chart's sd is the runs' and the levels' fit's, not the units' spread
    assert np.median(with_levels.chart.sd_percent) < 0.5 * np.median(alone.chart.sd_percent)
    # the healthy sites raise none
    assert all(network_chart(hist, s).chart.alarm_index is None for s in list(hist)[1:])


def _store(folder, hist) -> Store:
    """A store holding the records of ``hist`` as their assessments."""
    store = Store.create(folder)
    with store.transaction():
        for recs in hist.values():
            for r in recs:
                fields = {k: v for k, v in r.batch.__dict__.items() if k != "id"}
                bid = store.insert_batch(fields, b"")
                row = {"D1_percent": r.d1, "D1_ci95": list(r.d1_ci)}
                row |= {"D2_percent": r.d2, "D2_ci95": list(r.d2_ci)} | r.row
                store.put_assessment(bid, row, 4)
    return store


def test_status_gives_the_levelled_d_and_what_was_taken_out(tmp_path):
    hist, levels, _ = network(8, n_sites=8, weeks=20)
    store = _store(tmp_path / "st", hist)
    data = status_json(store)
    latest = {s["site_id"]: s["latest"] for s in data["sites"]}
    for site, recs in hist.items():
        lv = fit_levels(hist, left_out=site)
        want = lv.correct(recs[-1], baseline_shares(recs))
        got = latest[site]
        assert got["D1_percent"] == pytest.approx(want.d1)
        assert got["network_level"]["as_assessed"]["D1_percent"] == pytest.approx(recs[-1].d1)
    assert "unit's load level" in status_table(data)
    # the units' levels: each against the fleet's mean, as drawn (within its sd)
    true = dict(zip([f"unit-{k + 1}" for k in range(8)], levels - levels.mean(), strict=True))
    for u in data["units"]:
        want = 100 * np.expm1(true[u["unit_id"]])
        assert abs(u["level_percent"] - want) <= 5 * u["sd_percent"] + 0.05
    assert "The fleet's units" in status_table(data)
    # trend.csv: the level difference taken out, and D1 as it was assessed
    csv_path, png = write_trend(store, "site-02", tmp_path / "trend")
    rows = list(csv.DictReader(csv_path.open()))
    assert float(rows[-1]["D1_as_assessed"]) == pytest.approx(hist["site-02"][-1].d1)
    delta = float(rows[-1]["level_delta_percent"]) / 100
    as_assessed = float(rows[-1]["D1_as_assessed"]) / 100
    assert float(rows[-1]["D1_percent"]) == pytest.approx(
        100 * (1 - (1 - as_assessed) * math.exp(delta))
    )  # y' = y − δ on y = −ln(1 − D)
    assert png.stat().st_size > 10_000
    store.close()


def test_an_alarm_stays_until_a_baseline_after_it(tmp_path):
    hist, _, _ = network(2, n_sites=1, weeks=12, losses={"site-01": step(12, 6, 8.0)})
    store = _store(tmp_path / "st", hist)
    with store.transaction():
        update_alarm(store, "site-01")
    first = store.alarm("site-01")
    assert first["alarm"] == 1
    # the loss's batches read healthy on a second look: the alarm stays, from where it was
    with store.transaction():
        for b in store.batches("site-01")[6:]:
            store.put_assessment(b.id, {"D1_percent": 0.0, "D1_ci95": [-1.0, 1.0]}, 4)
        update_alarm(store, "site-01")
    assert store.alarm("site-01")["alarm"] == 1
    assert store.alarm("site-01")["alarm_since"] == first["alarm_since"]
    # charted afresh (a new guarantee) it is gone; a baseline after it restarts the chart
    with store.transaction():
        update_alarm(store, "site-01", sticky=False)
    assert store.alarm("site-01")["alarm"] == 0
    store.close()
