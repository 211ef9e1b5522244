"""The store of a bridge network: every ingested batch, its assessment and each site's alarm.

A store is a folder ``DIR``: ``DIR/railopt.sqlite`` (SQLite, standard library), the
per-batch artefacts of ``railopt ingest`` under ``DIR/batches/`` and its lock file
``DIR/ingest.lock``. The database is the record; the artefacts are the report and
figures of each batch as it was ingested.

Schema (version :data:`SCHEMA_VERSION`)::

    schema_version(version INTEGER)             one row: the version of this layout
    settings(key TEXT PRIMARY KEY, value TEXT)  "model", "method" of every assessment
    batches(
        id INTEGER PRIMARY KEY,
        path TEXT UNIQUE,            the batch folder, absolute
        content_hash TEXT,           sha256 of batch.json and the run files (content_hash)
        site_id TEXT,
        healthy INTEGER,             site.healthy: 1 a baseline, 0 not, NULL unknown
        period_start TEXT,           ISO dates (batch.json period)
        period_end TEXT,
        unit_id TEXT,                vehicle.unit_id or NULL
        runs INTEGER,
        artefacts TEXT,              folder of its report and figures, relative to DIR
        ingested_at TEXT)            UTC, ISO 8601
    analyses(batch_id PRIMARY KEY -> batches.id, analysis BLOB)
                                     the pickled analysis (no signals) that D is
                                     recomputed from when the site's baselines change
    assessments(
        batch_id PRIMARY KEY -> batches.id,
        d1_percent, d1_lo, d1_hi,    D1 and its 95 % interval, % (NULL: none)
        d2_percent, d2_lo, d2_hi,
        route TEXT, baselines INTEGER (healthy batches compared with), error TEXT,
        row_json TEXT,               the batch's assessment.json row
        assessed_at TEXT)
    alarms(
        site_id TEXT PRIMARY KEY, alarm INTEGER, alarm_since TEXT (period end or NULL),
        statistic REAL (the latest EWMA), limit_value REAL, mean_percent REAL,
        sd_percent REAL (the healthy scatter), lam REAL, arl0 REAL,
        charted INTEGER (batches on the chart), updated_at TEXT)

Writes go through :meth:`Store.transaction` (``BEGIN IMMEDIATE``: one writer at a time,
a second one waits up to :data:`BUSY_TIMEOUT_S`); the journal is SQLite's write-ahead
log, so a process killed mid-transaction leaves the last committed state, and readers
(``status``, ``trend``) read while a batch is written. One ``ingest`` at a time holds
:func:`ingest_lock`; another one is refused.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import sqlite3
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

from .errors import InputError

SCHEMA_VERSION = 1
DB_NAME = "railopt.sqlite"
LOCK_NAME = "ingest.lock"
#: How long a write waits for another writer's transaction to end, s.
BUSY_TIMEOUT_S = 60.0

SCHEMA = """
CREATE TABLE schema_version (version INTEGER NOT NULL);
CREATE TABLE settings (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE batches (
    id INTEGER PRIMARY KEY,
    path TEXT NOT NULL UNIQUE,
    content_hash TEXT NOT NULL,
    site_id TEXT NOT NULL,
    healthy INTEGER,
    period_start TEXT NOT NULL,
    period_end TEXT NOT NULL,
    unit_id TEXT,
    runs INTEGER NOT NULL,
    artefacts TEXT,
    ingested_at TEXT NOT NULL
);
CREATE INDEX batches_site ON batches (site_id, period_end);
CREATE TABLE analyses (
    batch_id INTEGER PRIMARY KEY REFERENCES batches (id) ON DELETE CASCADE,
    analysis BLOB NOT NULL
);
CREATE TABLE assessments (
    batch_id INTEGER PRIMARY KEY REFERENCES batches (id) ON DELETE CASCADE,
    d1_percent REAL, d1_lo REAL, d1_hi REAL,
    d2_percent REAL, d2_lo REAL, d2_hi REAL,
    route TEXT,
    baselines INTEGER NOT NULL,
    error TEXT,
    row_json TEXT NOT NULL,
    assessed_at TEXT NOT NULL
);
CREATE TABLE alarms (
    site_id TEXT PRIMARY KEY,
    alarm INTEGER NOT NULL,
    alarm_since TEXT,
    statistic REAL,
    limit_value REAL,
    mean_percent REAL,
    sd_percent REAL,
    lam REAL,
    arl0 REAL,
    charted INTEGER NOT NULL,
    updated_at TEXT NOT NULL
);
"""


class StoreError(InputError):
    """A store that cannot be used (unknown schema version, not a store): exit 2."""


@dataclass(frozen=True)
class BatchRecord:
    """One row of ``batches`` (dates as ISO strings)."""

    id: int
    path: str
    content_hash: str
    site_id: str
    healthy: bool | None
    period_start: str
    period_end: str
    unit_id: str | None
    runs: int
    artefacts: str | None


@dataclass(frozen=True)
class AssessmentRecord:
    """A batch with its assessment (``assessments`` joined to ``batches``); D in %."""

    batch: BatchRecord
    d1: float | None
    d1_ci: tuple | None
    d2: float | None
    d2_ci: tuple | None
    route: str | None
    baselines: int
    error: str | None
    row: dict


def now() -> str:
    """The time of a write: UTC, ISO 8601, seconds."""
    return datetime.now(UTC).isoformat(timespec="seconds")


def content_hash(folder: Path, run_files) -> str:
    """sha256 (hex) of a batch's ``batch.json`` and its run files (names and bytes)."""
    h = hashlib.sha256()
    for name in ("batch.json", *run_files):
        h.update(name.encode() + b"\0")
        with open(Path(folder) / name, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
        h.update(b"\0")
    return h.hexdigest()


def _record(row) -> BatchRecord:
    healthy = None if row["healthy"] is None else bool(row["healthy"])
    keys = ("id", "path", "content_hash", "site_id", "period_start", "period_end", "unit_id")
    return BatchRecord(
        **{k: row[k] for k in keys}, healthy=healthy, runs=row["runs"], artefacts=row["artefacts"]
    )


def _interval(lo, hi):
    return None if lo is None or hi is None else (lo, hi)


class Store:
    """An open store (see the module doc). Use :meth:`open` or :meth:`create`."""

    def __init__(self, folder: Path, conn: sqlite3.Connection):
        self.folder = folder
        self.conn = conn

    @classmethod
    def path_of(cls, folder) -> Path:
        return Path(folder) / DB_NAME

    @classmethod
    def exists(cls, folder) -> bool:
        return cls.path_of(folder).is_file()

    @classmethod
    def _connect(cls, folder) -> sqlite3.Connection:
        conn = sqlite3.connect(cls.path_of(folder), timeout=BUSY_TIMEOUT_S, isolation_level=None)
        conn.row_factory = sqlite3.Row
        conn.execute("PRAGMA foreign_keys = ON")
        conn.execute("PRAGMA synchronous = FULL")
        return conn

    @classmethod
    def open(cls, folder) -> Store:
        """Open an existing store; :class:`StoreError` if it is none or of another version."""
        folder = Path(folder)
        db = cls.path_of(folder)
        if not db.is_file():
            raise StoreError(f"{folder}: no store here ({DB_NAME} not found)")
        try:
            conn = cls._connect(folder)
            rows = conn.execute("SELECT version FROM schema_version").fetchall()
        except sqlite3.DatabaseError as exc:
            raise StoreError(f"{db}: not a railopt store ({exc})") from None
        versions = {r[0] for r in rows}
        if versions != {SCHEMA_VERSION}:
            conn.close()
            got = ", ".join(map(str, sorted(versions))) or "none"
            raise StoreError(
                f"{db}: schema version {got}; this railopt reads version {SCHEMA_VERSION}"
            )
        return cls(folder, conn)

    @classmethod
    def create(cls, folder) -> Store:
        """Open the store of ``folder``, making it (and the folder) if there is none."""
        folder = Path(folder)
        if cls.exists(folder):
            return cls.open(folder)
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StoreError(f"{folder}: cannot create the store folder ({exc.strerror})") from None
        conn = cls._connect(folder)
        conn.execute("PRAGMA journal_mode = WAL")
        store = cls(folder, conn)
        with store.transaction():
            made = conn.execute(
                "SELECT 1 FROM sqlite_master WHERE name = 'schema_version'"
            ).fetchone()
            if made is None:  # (else another process made it first)
                for statement in filter(str.strip, SCHEMA.split(";")):
                    conn.execute(statement)
                conn.execute("INSERT INTO schema_version VALUES (?)", (SCHEMA_VERSION,))
        conn.close()
        return cls.open(folder)

    def close(self) -> None:
        self.conn.close()

    @contextmanager
    def transaction(self) -> Iterator[sqlite3.Connection]:
        """``BEGIN IMMEDIATE`` … ``COMMIT``, or ``ROLLBACK`` on any exception."""
        self.conn.execute("BEGIN IMMEDIATE")
        try:
            yield self.conn
        except BaseException:
            self.conn.execute("ROLLBACK")
            raise
        self.conn.execute("COMMIT")

    # --- reading ------------------------------------------------------------------------

    def settings(self) -> dict:
        return {r["key"]: r["value"] for r in self.conn.execute("SELECT * FROM settings")}

    def batch(self, path: str) -> BatchRecord | None:
        row = self.conn.execute("SELECT * FROM batches WHERE path = ?", (path,)).fetchone()
        return None if row is None else _record(row)

    def batches(self, site_id: str | None = None) -> list[BatchRecord]:
        """Batches (of one site), in order of period end, start, path."""
        where, args = ("WHERE site_id = ?", (site_id,)) if site_id is not None else ("", ())
        sql = f"SELECT * FROM batches {where} ORDER BY period_end, period_start, path"
        return [_record(r) for r in self.conn.execute(sql, args)]

    def sites(self) -> list[str]:
        return [r[0] for r in self.conn.execute("SELECT DISTINCT site_id FROM batches ORDER BY 1")]

    def analysis(self, batch_id: int) -> bytes:
        row = self.conn.execute(
            "SELECT analysis FROM analyses WHERE batch_id = ?", (batch_id,)
        ).fetchone()
        return row[0]

    def history(self, site_id: str) -> list[AssessmentRecord]:
        """The site's batches with their assessments, in order of period end."""
        sql = (
            "SELECT b.*, a.d1_percent, a.d1_lo, a.d1_hi, a.d2_percent, a.d2_lo, a.d2_hi, "
            "a.route, a.baselines, a.error, a.row_json FROM batches b "
            "JOIN assessments a ON a.batch_id = b.id WHERE b.site_id = ? "
            "ORDER BY b.period_end, b.period_start, b.path"
        )
        return [
            AssessmentRecord(
                _record(r),
                r["d1_percent"],
                _interval(r["d1_lo"], r["d1_hi"]),
                r["d2_percent"],
                _interval(r["d2_lo"], r["d2_hi"]),
                r["route"],
                r["baselines"],
                r["error"],
                json.loads(r["row_json"]),
            )
            for r in self.conn.execute(sql, (site_id,))
        ]

    def alarm(self, site_id: str) -> dict | None:
        row = self.conn.execute("SELECT * FROM alarms WHERE site_id = ?", (site_id,)).fetchone()
        return None if row is None else dict(row)

    def counts(self) -> dict:
        """Rows per table (for tests and checks)."""
        tables = ("batches", "analyses", "assessments", "alarms")
        return {t: self.conn.execute(f"SELECT count(*) FROM {t}").fetchone()[0] for t in tables}

    # --- writing (inside a transaction) -------------------------------------------------

    def put_settings(self, values: dict) -> None:
        for k, v in values.items():
            self.conn.execute("INSERT OR REPLACE INTO settings VALUES (?, ?)", (k, str(v)))

    def delete_batch(self, batch_id: int) -> None:
        self.conn.execute("DELETE FROM batches WHERE id = ?", (batch_id,))

    def insert_batch(self, fields: dict, analysis: bytes) -> int:
        """A new ``batches`` row (``fields``: its columns but ``id``) and its analysis."""
        fields = dict(fields, ingested_at=now())
        if fields.get("healthy") is not None:
            fields["healthy"] = int(bool(fields["healthy"]))
        cols = ", ".join(fields)
        marks = ", ".join("?" * len(fields))
        cur = self.conn.execute(
            f"INSERT INTO batches ({cols}) VALUES ({marks})", tuple(fields.values())
        )
        self.conn.execute("INSERT INTO analyses VALUES (?, ?)", (cur.lastrowid, analysis))
        return int(cur.lastrowid)

    def put_assessment(self, batch_id: int, row: dict, baselines: int) -> None:
        """Write (or replace) a batch's assessment from its ``assessment.json`` row."""

        def ci(key):
            v = row.get(key)
            return (None, None) if v is None else (v[0], v[1])

        values = (
            batch_id,
            row.get("D1_percent"),
            *ci("D1_ci95"),
            row.get("D2_percent"),
            *ci("D2_ci95"),
            row.get("route"),
            baselines,
            row.get("error"),
            json.dumps(row, allow_nan=False),
            now(),
        )
        self.conn.execute(
            "INSERT OR REPLACE INTO assessments VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            values,
        )

    def put_alarm(self, site_id: str, state: dict) -> None:
        cols = ("alarm", "alarm_since", "statistic", "limit_value", "mean_percent")
        cols += ("sd_percent", "lam", "arl0", "charted")
        values = (site_id, *(state[c] for c in cols), now())
        marks = ", ".join("?" * len(values))
        self.conn.execute(
            f"INSERT OR REPLACE INTO alarms (site_id, {', '.join(cols)}, updated_at) "
            f"VALUES ({marks})",
            values,
        )


@contextmanager
def ingest_lock(folder) -> Iterator[Path]:
    """Hold ``DIR/ingest.lock`` (an exclusive ``flock``, released by the kernel when the
    process ends however it ends); :class:`StoreError` if another ingest holds it."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd = os.open(folder / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as exc:
        raise StoreError(f"{folder}: cannot create the store folder ({exc.strerror})") from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
            raise StoreError(
                f"{folder}: another ingest (pid {holder}) is writing to this store; "
                "run this one when it has finished"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield folder / LOCK_NAME
    finally:
        os.close(fd)


__all__ = [
    "SCHEMA_VERSION",
    "AssessmentRecord",
    "BatchRecord",
    "Store",
    "StoreError",
    "content_hash",
    "ingest_lock",
]
