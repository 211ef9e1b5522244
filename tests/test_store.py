"""The store (railopt/store.py): schema and version, transactions, hashes, the lock."""

from __future__ import annotations

import hashlib
import sqlite3

import pytest
from conftest import edit_json, make_batch

from railopt.cli import main
from railopt.store import SCHEMA_VERSION, Store, StoreError, content_hash, ingest_lock

FIELDS = dict(
    path="week-01",  # a name only: the store keeps it as given
    content_hash="ab" * 32,
    site_id="s",
    healthy=True,
    period_start="2026-03-02",
    period_end="2026-03-08",
    unit_id=None,
    runs=2,
    artefacts=None,
)


def _digest(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_create_then_open(tmp_path):
    st = Store.create(tmp_path / "st")
    st.close()
    st = Store.open(tmp_path / "st")
    rows = st.conn.execute("SELECT version FROM schema_version").fetchall()
    assert [tuple(r) for r in rows] == [(SCHEMA_VERSION,)]
    assert st.counts() == {"batches": 0, "analyses": 0, "assessments": 0, "alarms": 0}
    assert st.conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    st.close()


def test_unknown_schema_version_is_one_line_and_changes_nothing(tmp_path, capsys):
    Store.create(tmp_path / "st").close()
    db = tmp_path / "st" / "railopt.sqlite"
    with sqlite3.connect(db) as c:
        c.execute("UPDATE schema_version SET version = 99")
    before = _digest(db)
    with pytest.raises(StoreError, match="schema version 99; this railopt reads version 1"):
        Store.open(tmp_path / "st")
    for argv in (
        ["status", "--store", str(tmp_path / "st")],
        ["ingest", str(make_batch(tmp_path / "b")), "--store", str(tmp_path / "st")],
    ):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "schema version 99" in err
    assert _digest(db) == before


def test_not_a_store(tmp_path):
    (tmp_path / "st").mkdir()
    (tmp_path / "st" / "railopt.sqlite").write_text("not a database")
    with pytest.raises(StoreError, match="not a railopt store"):
        Store.open(tmp_path / "st")
    with pytest.raises(StoreError, match="no store here"):
        Store.open(tmp_path / "none")


def test_a_failed_transaction_leaves_nothing(tmp_path):
    st = Store.create(tmp_path / "st")
    with pytest.raises(RuntimeError), st.transaction():
        bid = st.insert_batch(FIELDS, b"x")
        st.put_assessment(bid, {"D1_percent": 1.0, "D1_ci95": [0.5, 1.5]}, 1)
        raise RuntimeError("crash in the middle")
    assert st.counts()["batches"] == 0 and st.counts()["assessments"] == 0
    with st.transaction():
        bid = st.insert_batch(FIELDS, b"x")
        st.put_assessment(bid, {"D1_percent": 1.0, "D1_ci95": [0.5, 1.5]}, 1)
    (rec,) = st.history("s")
    assert rec.d1 == 1.0 and rec.d1_ci == (0.5, 1.5) and rec.d2_ci is None
    assert rec.batch.healthy is True and st.analysis(bid) == b"x"
    with st.transaction():  # deleting a batch takes its analysis and assessment along
        st.delete_batch(bid)
    assert st.counts() == {"batches": 0, "analyses": 0, "assessments": 0, "alarms": 0}
    st.close()


def test_content_hash_follows_batch_json_and_runs_only(tmp_path):
    b = make_batch(tmp_path / "b")
    runs = ["run_000.csv.gz", "run_001.csv"]
    h0 = content_hash(b, runs)
    (b / "truth.json").write_text("{}")  # not part of the batch's content
    assert content_hash(b, runs) == h0
    edit_json(
        b / "batch.json", lambda d: d.update(period={"start": "2026-03-02", "end": "2026-03-08"})
    )
    h1 = content_hash(b, runs)
    with open(b / "run_001.csv", "a") as f:
        f.write("\n")
    assert len({h0, h1, content_hash(b, runs)}) == 3


def test_a_second_ingest_lock_is_refused(tmp_path):
    with ingest_lock(tmp_path / "st"):
        with pytest.raises(StoreError, match="another ingest .* is writing to this store"):
            with ingest_lock(tmp_path / "st"):
                pass
    with ingest_lock(tmp_path / "st"):  # released with its holder
        pass
