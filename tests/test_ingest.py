"""``railopt ingest``, ``status`` and ``trend`` over a store (railopt/ingest.py).

Most tests are about the store, not about D: they put a cheap stand-in in place of the
analysis (each batch's "D1" is ``test_d1`` of its batch.json minus its site's baselines'
mean, ±0.5). The tests marked slow ingest copies of the independent samples end to end,
by default and on a Dask LocalCluster.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from datetime import date, timedelta
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import SAMPLES, edit_json, make_batch

from railopt import ingest as ingest_mod
from railopt.assess import BatchAnalysis
from railopt.cli import main
from railopt.damage import DamageIndicators

TESTS = Path(__file__).resolve().parent
MONDAY = date(2026, 3, 2)


# --- the stand-in analysis ----------------------------------------------------------------


def fake_analyse(path, batch, model, method):
    d = batch.meta.get("test_d1", 0.0)
    if d == "fail":
        return f"{path}: the stand-in cannot analyse this batch"
    time.sleep(batch.meta.get("test_sleep", 0.0))
    influence = SimpleNamespace(vehicle=None, lam={}, value=float(d))
    return BatchAnalysis(path, batch, None, None, None, influence, None, 0.0)


def fake_compare(analysis, baselines):
    d = analysis.influence.value - float(np.mean([b.influence.value for b in baselines]))
    ci = (d - 0.5, d + 0.5)
    n = 2 * len(baselines)
    return DamageIndicators(
        d, d, ci, ci, d, d, ci, ci, 0.0, 0.0, "cross", n_runs=2, n_baseline_runs=n
    )


def fake_artefacts(folder, model, method, analysis, damage, figures=None):
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "assessment.json").write_text("{}")


def install_standin(monkeypatch=None):
    """The stand-in in place of the analysis, in this process (no worker processes)."""
    patches = {
        "analyse": fake_analyse,
        "compare": fake_compare,
        "write_artefacts": fake_artefacts,
        "default_workers": lambda n, w=None: 1,
    }
    for name, fn in patches.items():
        if monkeypatch is None:
            setattr(ingest_mod, name, fn)
        else:
            monkeypatch.setattr(ingest_mod, name, fn)


@pytest.fixture
def standin(monkeypatch):
    install_standin(monkeypatch)


@pytest.fixture(scope="module")
def template(tmp_path_factory):
    return make_batch(tmp_path_factory.mktemp("template") / "batch")


def week_batch(template, root, site, week, d1=0.0, healthy=None, **extra):
    """A copy of the template batch: ``site``'s batch of week ``week`` (1-based)."""
    dst = root / site / f"week-{week:02d}"
    shutil.copytree(template, dst)
    start = MONDAY + timedelta(weeks=week - 1)
    period = {"start": start.isoformat(), "end": (start + timedelta(days=6)).isoformat()}

    def edit(m):
        m["site"].update(id=site, healthy=healthy)
        m.update(period=period, test_d1=d1, **extra)

    edit_json(dst / "batch.json", edit)
    return dst


def dump(store: Path) -> tuple:
    """Everything in a store: the database's rows and the artefact files."""
    db = store / "railopt.sqlite"
    if not db.exists():
        return (), ()
    with sqlite3.connect(db) as c:
        rows = tuple(c.iterdump())
    files = tuple(sorted(str(p.relative_to(store)) for p in (store / "batches").rglob("*")))
    return rows, files


def ingest_cli(*args) -> int:
    return main(["ingest", *map(str, args)])


def one_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return err


def status(store) -> dict:
    from railopt.status import status_json
    from railopt.store import Store

    st = Store.open(store)
    try:
        return status_json(st)
    finally:
        st.close()


# --- ingest, again, changed ---------------------------------------------------------------


def test_ingest_twice_does_nothing_the_second_time(standin, template, tmp_path, capsys):
    a = week_batch(template, tmp_path, "A", 1, 0.0, healthy=True)
    b = week_batch(template, tmp_path, "A", 2, 2.0)
    store = tmp_path / "store"
    assert ingest_cli(a, b, "--store", store) == 0
    assert "2 ingested" in capsys.readouterr().out
    before = dump(store)
    assert ingest_cli(a, b, "--store", store) == 0
    assert "0 ingested, 0 replaced, 2 unchanged" in capsys.readouterr().out
    assert dump(store) == before
    (site,) = status(store)["sites"]
    assert site["batches"] == 2 and site["latest"]["D1_percent"] == pytest.approx(2.0)


def test_changed_batch_refused_unless_force(standin, template, tmp_path, capsys):
    a = week_batch(template, tmp_path, "A", 1, 0.0, healthy=True)
    b = week_batch(template, tmp_path, "A", 2, 2.0)
    store = tmp_path / "store"
    assert ingest_cli(a, b, "--store", store) == 0
    before = dump(store)
    edit_json(b / "batch.json", lambda m: m.update(test_d1=5.0))
    capsys.readouterr()
    assert ingest_cli(a, b, "--store", store) == 2
    assert "changed since it was ingested" in one_line(capsys)
    assert dump(store) == before
    assert ingest_cli(a, b, "--store", store, "--force") == 0
    assert "1 replaced, 1 unchanged" in capsys.readouterr().out
    assert status(store)["sites"][0]["latest"]["D1_percent"] == pytest.approx(5.0)


def test_a_new_baseline_reassesses_its_site(standin, template, tmp_path, capsys):
    store = tmp_path / "store"
    a = week_batch(template, tmp_path, "A", 1, 0.0, healthy=True)
    b = week_batch(template, tmp_path, "A", 3, 4.0)
    other = week_batch(template, tmp_path, "B", 1, 7.0, healthy=True)
    assert ingest_cli(a, b, other, "--store", store) == 0
    c = week_batch(template, tmp_path, "A", 2, 1.0, healthy=True)
    assert ingest_cli(c, "--store", store) == 0
    assert "3 re-assessed" in capsys.readouterr().out  # site A's three batches, not B's
    sites = {s["site_id"]: s for s in status(store)["sites"]}
    assert sites["A"]["latest"]["D1_percent"] == pytest.approx(3.5)  # 4 − mean(0, 1)
    assert sites["A"]["baselines"] == 2 and sites["B"]["batches"] == 1


def test_a_batch_before_its_baseline_gets_its_d_later(standin, template, tmp_path, capsys):
    store = tmp_path / "store"
    b = week_batch(template, tmp_path, "A", 2, 4.0)
    assert ingest_cli(b, "--store", store) == 0
    assert "no healthy baseline" in capsys.readouterr().err
    assert status(store)["sites"][0]["latest"]["D1_percent"] is None
    assert (
        ingest_cli(week_batch(template, tmp_path, "A", 1, 1.0, healthy=True), "--store", store) == 0
    )
    assert status(store)["sites"][0]["latest"]["D1_percent"] == pytest.approx(3.0)


def test_a_failed_analysis_is_not_stored(standin, template, tmp_path, capsys):
    store = tmp_path / "store"
    a = week_batch(template, tmp_path, "A", 1, 0.0, healthy=True)
    bad = week_batch(template, tmp_path, "A", 2, "fail")
    assert ingest_cli(a, bad, "--store", store) == 2
    err = capsys.readouterr().err
    assert "the stand-in cannot analyse this batch" in err
    assert status(store)["sites"][0]["batches"] == 1


# --- bad input: one line, exit 2, nothing changed ------------------------------------------


@pytest.mark.parametrize(
    "period, message",
    [
        (None, "no period"),
        ({"start": "2026-03-08", "end": "2026-03-02"}, "period ends (2026-03-02) before it starts"),
        ({"start": "2026-3-2", "end": "2026-03-08"}, "period.start must be an ISO 8601 date"),
        ({"start": "2026-02-30", "end": "2026-03-08"}, "period.start must be an ISO 8601 date"),
        ({"start": "2026-03-02"}, "period must be an object with start and end"),
    ],
)
def test_bad_period_is_refused(standin, template, tmp_path, capsys, period, message):
    store = tmp_path / "store"
    a = week_batch(template, tmp_path, "A", 1, 0.0, healthy=True)
    assert ingest_cli(a, "--store", store) == 0
    before = dump(store)
    b = week_batch(template, tmp_path, "A", 2, 1.0)
    edit_json(b / "batch.json", lambda m: m.update(period=period) if period else m.pop("period"))
    capsys.readouterr()
    assert ingest_cli(a, b, "--store", store) == 2
    line = one_line(capsys)
    assert message in line and "batch.json" in line
    assert dump(store) == before
    fresh = tmp_path / "fresh"  # and no store is made for it
    assert ingest_cli(b, "--store", fresh) == 2
    assert not (fresh / "railopt.sqlite").exists()


def test_baselines_that_disagree_are_refused(standin, template, tmp_path, capsys):
    store = tmp_path / "store"
    assert (
        ingest_cli(week_batch(template, tmp_path, "A", 1, 0.0, healthy=True), "--store", store) == 0
    )
    before = dump(store)
    capsys.readouterr()
    b = week_batch(template, tmp_path, "A", 2, 5.0, healthy=True)
    c = week_batch(template, tmp_path, "A", 3, 5.0)
    assert ingest_cli(b, c, "--store", store) == 2
    line = one_line(capsys)
    assert "a healthy baseline that reads D1" in line and "nothing ingested" in line
    assert dump(store) == before


def test_other_bad_inputs(standin, template, tmp_path, capsys):
    store = tmp_path / "store"
    a = week_batch(template, tmp_path, "A", 1, 0.0, healthy=True)
    assert ingest_cli(a, "--store", store) == 0
    before = dump(store)
    capsys.readouterr()
    for argv, message in (
        ([a, a, "--store", store], "given twice"),
        ([a, "--store", store, "--model", "halfcar"], "holds --model carriage"),
        ([a, "--store", store, "--dask", "nowhere"], "expected local"),
        ([tmp_path / "missing", "--store", store], "batch folder not found"),
    ):
        assert ingest_cli(*argv) == 2
        assert message in one_line(capsys)
    assert main(["trend", "Z", "--store", str(store), "--out", str(tmp_path / "t")]) == 2
    assert "not in the store" in one_line(capsys)
    assert dump(store) == before


# --- crashes and concurrency --------------------------------------------------------------


def test_crash_after_the_first_commit_then_a_rerun_completes(
    standin, template, tmp_path, monkeypatch, capsys
):
    store = tmp_path / "store"
    paths = [week_batch(template, tmp_path, "A", 1, 0.0, healthy=True)]
    paths += [week_batch(template, tmp_path, "A", w, 0.1 * w) for w in (2, 3, 4)]
    real = ingest_mod._commit
    calls = []

    def crashing(*args, **kw):
        out = real(*args, **kw)
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt  # Ctrl-C just after the second batch's commit
        return out

    monkeypatch.setattr(ingest_mod, "_commit", crashing)
    assert ingest_cli(*paths, "--store", store) == 130
    assert status(store)["sites"][0]["batches"] == 2
    monkeypatch.setattr(ingest_mod, "_commit", real)
    capsys.readouterr()
    assert ingest_cli(*paths, "--store", store) == 0
    assert "2 ingested, 0 replaced, 2 unchanged" in capsys.readouterr().out
    assert status(store)["sites"][0]["batches"] == 4


CHILD = f"""
import sys
sys.path.insert(0, {str(TESTS)!r})
import test_ingest
test_ingest.install_standin()
from railopt.cli import main
sys.exit(main(sys.argv[1:]))
"""


def _child(*args) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-c", CHILD, "ingest", *map(str, args)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _wait_for_batches(store: Path, n: int, proc, timeout=60.0) -> int:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None:
        if (store / "railopt.sqlite").exists():
            with sqlite3.connect(store / "railopt.sqlite", timeout=10) as c:
                try:
                    k = c.execute("SELECT count(*) FROM batches").fetchone()[0]
                except sqlite3.OperationalError:  # the schema is being made
                    k = 0
            if k >= n:
                return k
        time.sleep(0.05)
    raise AssertionError(f"the ingest did not reach {n} batches ({proc.poll()})")


def _consistent(store: Path) -> int:
    with sqlite3.connect(store / "railopt.sqlite") as c:
        assert c.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        n = c.execute("SELECT count(*) FROM batches").fetchone()[0]
        for table in ("analyses", "assessments"):
            assert c.execute(f"SELECT count(*) FROM {table}").fetchone()[0] == n
    return n


@pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="needs SIGKILL")
def test_kill_9_loses_nothing_committed_and_a_rerun_completes(standin, template, tmp_path, capsys):
    store = tmp_path / "store"
    paths = [week_batch(template, tmp_path, "A", 1, 0.0, healthy=True)]
    paths += [week_batch(template, tmp_path, "A", w, 0.0, test_sleep=0.3) for w in range(2, 8)]
    proc = _child(*paths, "--store", store)
    try:
        _wait_for_batches(store, 3, proc)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        proc.kill()
    kept = _consistent(store)
    assert 3 <= kept < len(paths)
    assert ingest_cli(*paths, "--store", store) == 0
    assert f"{len(paths) - kept} ingested, 0 replaced, {kept} unchanged" in capsys.readouterr().out
    assert _consistent(store) == len(paths)


def test_two_ingests_at_once_one_is_refused(standin, template, tmp_path, capsys):
    store = tmp_path / "store"
    first = [week_batch(template, tmp_path, "A", 1, 0.0, healthy=True)]
    first += [week_batch(template, tmp_path, "A", w, 0.0, test_sleep=0.3) for w in (2, 3, 4, 5)]
    second = [week_batch(template, tmp_path, "B", 1, 0.0, healthy=True)]
    proc = _child(*first, "--store", store)
    try:
        _wait_for_batches(store, 1, proc)
        assert ingest_cli(*second, "--store", store) == 2
        assert "another ingest" in one_line(capsys)
        assert status(store)["sites"][0]["site_id"] == "A"  # a reader meanwhile
        out, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    assert _consistent(store) == len(first)
    assert ingest_cli(*second, "--store", store) == 0
    assert _consistent(store) == len(first) + 1


# --- status and trend ---------------------------------------------------------------------


def test_status_and_trend_of_a_site_that_degrades(standin, template, tmp_path, capsys):
    store = tmp_path / "store"
    d1 = [0.0, 0.2, 0.1, -0.1, 0.2, 3.0, 3.5, 4.0]
    paths = [
        week_batch(template, tmp_path, "A", w + 1, d, healthy=True if w < 2 else None)
        for w, d in enumerate(d1)
    ]
    paths.append(week_batch(template, tmp_path, "B", 1, 0.0, healthy=True))
    assert ingest_cli(*paths, "--store", store) == 0
    capsys.readouterr()
    assert main(["status", "--store", str(store), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    a = {s["site_id"]: s for s in data["sites"]}["A"]
    week6_end = (MONDAY + timedelta(weeks=5, days=6)).isoformat()
    assert a["alarm"] is True and a["alarm_since"] == week6_end
    week8_end = (MONDAY + timedelta(weeks=7, days=6)).isoformat()
    assert a["batches"] == 8 and a["latest"]["period_end"] == week8_end
    assert a["latest"]["D1_percent"] == pytest.approx(3.9)
    assert a["latest"]["D1_ci95"] == pytest.approx([3.4, 4.4])
    assert a["trend_points_per_week"] > 0.5
    b = {s["site_id"]: s for s in data["sites"]}["B"]
    assert b["alarm"] is False and b["alarm_since"] is None
    # the false alarms a year would bring: A's chance (a charted site), B has no chart
    assert 0 < a["false_alarm_chance_52"] < 1 and b["false_alarm_chance_52"] is None
    assert data["expected_false_alarms_52"] == pytest.approx(a["false_alarm_chance_52"])
    assert main(["status", "--store", str(store)]) == 0
    table = capsys.readouterr().out
    assert f"ALARM since {week6_end}" in table
    assert f"of the 1 charted sites were none damaged: {a['false_alarm_chance_52']:.2f}" in table
    out = tmp_path / "trend"
    assert main(["trend", "A", "--store", str(store), "--out", str(out)]) == 0
    rows = (out / "trend.csv").read_text().splitlines()
    assert len(rows) == 9 and rows[0].startswith("path,period_start,period_end")
    k = rows[0].split(",").index("alarm")
    assert [r.split(",")[k] for r in rows[3:]] == ["0", "0", "0", "1", "1", "1"]
    assert (out / "trend.png").stat().st_size > 10_000
    # a stricter guarantee: the store keeps it and every site is re-charted at it
    limit = a["limit"]
    assert ingest_cli(paths[0], "--store", store, "--guarantee", "0.99") == 0
    assert "re-charted at a guarantee of 0.99" in capsys.readouterr().err
    assert main(["status", "--store", str(store), "--json"]) == 0
    again = {s["site_id"]: s for s in json.loads(capsys.readouterr().out)["sites"]}["A"]
    assert again["limit"] > limit
    assert _guarantee(store) == 0.99
    assert ingest_cli(paths[0], "--store", store, "--guarantee", "1.5") == 2
    err = capsys.readouterr().err.strip()
    assert "--guarantee" in err and "\n" not in err
    assert _guarantee(store) == 0.99
    with sqlite3.connect(store / "railopt.sqlite") as c:  # a store edited by hand
        c.execute("UPDATE settings SET value = 'high' WHERE key = 'guarantee'")
    assert main(["status", "--store", str(store)]) == 2
    err = capsys.readouterr().err.strip()
    assert "guarantee" in err and "\n" not in err and "Traceback" not in err


def _guarantee(store: Path) -> float:
    with sqlite3.connect(store / "railopt.sqlite") as c:
        return float(c.execute("SELECT value FROM settings WHERE key = 'guarantee'").fetchone()[0])


# --- end to end on the independent samples -------------------------------------------------


def _samples_with_periods(root: Path) -> list[Path]:
    out = []
    for week, name in enumerate(("healthy", "later")):
        dst = root / name
        shutil.copytree(SAMPLES / name, dst)
        start = MONDAY + timedelta(weeks=week)
        period = {"start": start.isoformat(), "end": (start + timedelta(days=6)).isoformat()}
        edit_json(dst / "batch.json", lambda m, p=period: m.update(period=p))
        out.append(dst)
    return out


@pytest.fixture(scope="module")
def sample_store(tmp_path_factory):
    """The two samples ingested by default (worker processes)."""
    root = tmp_path_factory.mktemp("samples")
    paths = _samples_with_periods(root)
    assert ingest_cli(*paths, "--store", root / "store") == 0
    return root, paths


def _rows(store: Path) -> dict:
    with sqlite3.connect(store / "railopt.sqlite") as c:
        return {
            Path(r[0]).name: json.loads(r[1])
            for r in c.execute(
                "SELECT b.path, a.row_json FROM batches b JOIN assessments a ON a.batch_id = b.id"
            )
        }


@pytest.mark.slow
def test_samples_end_to_end(sample_store, capsys):
    root, paths = sample_store
    store = root / "store"
    rows = _rows(store)
    later = rows["later"]
    truth = json.loads((paths[1] / "truth.json").read_text())
    assert later["D1_ci95"][0] < truth["d1_true"] < later["D1_ci95"][1]
    assert abs(later["D1_percent"] - truth["d1_true"]) < 2.0
    assert rows["healthy"]["D1_percent"] == pytest.approx(0.0, abs=1e-9)
    assert (store / "batches" / "sample-bridge").is_dir()
    figures = list((store / "batches").rglob("figures/*.png"))
    assert len(figures) >= 10
    (site,) = status(store)["sites"]
    assert site["latest"]["path"] == str(paths[1]) and site["baselines"] == 1
    capsys.readouterr()
    assert ingest_cli(*paths, "--store", store) == 0
    assert "2 unchanged" in capsys.readouterr().out


KEYS = (
    "D1_percent",
    "D2_percent",
    "D1_ci95",
    "D2_ci95",
    "D1_paper_percent",
    "mid_span_il",
    "il_area",
    "vehicle_sd_percent",
)


@pytest.mark.slow
def test_dask_local_gives_the_same_numbers(sample_store, tmp_path):
    """``ingest --dask local:2`` and ``assess --dask local:2`` give the numbers of the
    default ingest (worker processes), to the last digit."""
    root, paths = sample_store
    default = _rows(root / "store")
    assert ingest_cli(*paths, "--store", tmp_path / "dask", "--dask", "local:2") == 0
    on_dask = _rows(tmp_path / "dask")
    out = tmp_path / "assess"
    assert main(["assess", *map(str, paths), "--out", str(out), "--dask", "local:2"]) == 0
    assessed = {
        Path(r["path"]).name: r
        for r in json.loads((out / "assessment.json").read_text())["batches"]
    }
    for name in ("healthy", "later"):
        for k in KEYS:
            assert on_dask[name][k] == default[name][k], (name, k)
            assert assessed[name][k] == default[name][k], (name, k)


def test_period_is_read_and_optional_elsewhere(template, tmp_path):
    from railopt.batch import Period, read_batch

    assert read_batch(template).period is None  # optional for assess
    b = read_batch(week_batch(template, tmp_path, "A", 2))
    assert b.period == Period(date(2026, 3, 9), date(2026, 3, 15))
