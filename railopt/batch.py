"""Batch I/O for the ``railopt-batch/1`` format (``../shared/FORMAT.md``).

A batch is a folder with ``batch.json`` and one CSV (or CSV.gz) per run. Reading is
strict: any problem raises :class:`railopt.errors.BatchError` whose one-line message
names the file and the problem.
"""

from __future__ import annotations

import gzip
import hashlib
import io
import json
import math
import re
import zlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from datetime import date
from pathlib import Path

import numpy as np

from .errors import BatchError

FORMAT = "railopt-batch/1"
CARRIAGE = "carriage-4axle"
HALFCAR = "halfcar-2axle"
MODELS = (CARRIAGE, HALFCAR)

CARRIAGE_COLUMNS = ("bogie1_acc", "bogie1_pitch_rate", "bogie2_acc", "bogie2_pitch_rate")
HALFCAR_COLUMNS = ("bogie1_acc", "bogie1_pitch_rate")
GLOBAL_KEYS = {
    CARRIAGE: ("m_b", "I_b", "m_w", "k_p", "c_p", "k_s", "c_s", "L_b", "L_v"),
    HALFCAR: ("K", "C", "D"),
}
LOCAL_KEYS = {CARRIAGE: ("m_v", "I_v"), HALFCAR: ("m_s", "I_s")}
#: Shortest off-bridge stretch (m) that the calibration and the drift handling need.
MIN_OFF_BRIDGE_M = 20.0
#: Relative tolerance on the uniformity of ``time_s`` (CSV files round the times).
TIME_RTOL = 1e-3
#: Largest magnitude a bogie signal can physically have: accelerations (m/s², ~50 g; the
#: records we have peak at 2.7, wheel-flat impacts on a bogie frame at tens) and pitch
#: rates (rad/s; 0.06 here). Beyond is a glitch or another unit, never a measurement.
SIGNAL_LIMITS = {"_acc": (500.0, "m/s²"), "_pitch_rate": (10.0, "rad/s")}


@dataclass(frozen=True, eq=False)
class Run:
    """One crossing: uniformly sampled bogie signals.

    Attributes
    ----------
    file : str
        Run file name as listed in ``batch.json``.
    speed_gps_mps : float
        Approximate (GPS) speed, m/s.
    bridge_entry_time_s : float
        Time at which axle 1 reaches the start of the bridge, s.
    time_s : ndarray
        Sample times, s (0 at the first row).
    signals : mapping of str to ndarray
        ``bogie1_acc`` (m/s²), ``bogie1_pitch_rate`` (rad/s) and, for a carriage, the
        same for bogie 2; positive downward / leading end down.
    """

    file: str
    speed_gps_mps: float
    bridge_entry_time_s: float
    time_s: np.ndarray
    signals: Mapping[str, np.ndarray]

    @property
    def stem(self) -> str:
        return run_stem(self.file)

    @property
    def n_samples(self) -> int:
        return len(self.time_s)


@dataclass(frozen=True)
class Site:
    """Where the runs were taken: ``id``, bridge length (m), healthy flag."""

    id: str
    bridge_length_m: float
    healthy: bool | None


@dataclass(frozen=True)
class VehicleSpec:
    """The vehicle of a batch: model name, reference global properties, site means."""

    model: str
    global_: Mapping[str, float]
    local_mean: Mapping[str, float]
    #: The unit of the class that recorded the batch (``vehicle.unit_id``), or None when
    #: the batch does not say: only batches naming one unit may share its globals.
    unit_id: str | None = None


@dataclass(frozen=True, eq=False)
class Batch:
    """A validated batch: metadata and every run's signals."""

    path: Path
    sample_rate_hz: float
    vehicle: VehicleSpec
    site: Site
    runs: tuple[Run, ...]
    meta: Mapping = field(repr=False, default_factory=dict)
    #: The first and last day of the runs (``period``), or None where batch.json has none.
    period: Period | None = None

    @property
    def dt(self) -> float:
        return 1.0 / self.sample_rate_hz

    def content_seed(self) -> int:
        """A seed of this batch's own, from its runs' records (speeds, entry times and
        signals as read): the same for the same records on any machine, another for
        another batch. Its run bootstrap draws from it, so that the resamples of a batch
        and of its baselines are independent (:func:`railopt.assess.analyse_batch`)."""
        h = hashlib.sha256()
        for r in self.runs:
            h.update(np.array([r.speed_gps_mps, r.bridge_entry_time_s]).tobytes())
            for name in sorted(r.signals):
                h.update(name.encode() + np.ascontiguousarray(r.signals[name], float).tobytes())
        return int.from_bytes(h.digest()[:8], "little")


def run_stem(file: str) -> str:
    """Run file name without ``.csv`` / ``.csv.gz``."""
    name = Path(file).name
    for suffix in (".csv.gz", ".csv"):
        if name.endswith(suffix):
            return name[: -len(suffix)]
    return name


@dataclass(frozen=True)
class Period:
    """The days of a batch's runs (``period`` of batch.json): ``start`` <= ``end``."""

    start: date
    end: date


_ISO_DATE = re.compile(r"\d{4}-\d{2}-\d{2}")


def _period(value, path) -> Period | None:
    """``period``: ``{"start": "YYYY-MM-DD", "end": "YYYY-MM-DD"}`` with start <= end, or absent."""
    if value is None:
        return None
    if not isinstance(value, dict) or set(value) != {"start", "end"}:
        raise BatchError(path, f"period must be an object with start and end, got {value!r}")
    days = []
    for key in ("start", "end"):
        text = value[key]
        try:
            if not (isinstance(text, str) and _ISO_DATE.fullmatch(text)):
                raise ValueError
            days.append(date.fromisoformat(text))
        except ValueError:
            raise BatchError(
                path, f"period.{key} must be an ISO 8601 date YYYY-MM-DD, got {text!r}"
            ) from None
    if days[1] < days[0]:
        raise BatchError(path, f"period ends ({days[1]}) before it starts ({days[0]})")
    return Period(*days)


def _unit_id(value, path) -> str | None:
    """``vehicle.unit_id``: a non-empty string or an integer, or absent."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (str, int)) or str(value).strip() == "":
        raise BatchError(path, f"vehicle.unit_id must be a non-empty string, got {value!r}")
    return str(value).strip()


def _positive_number(value, where: str, path) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise BatchError(path, f"{where} must be a number, got {value!r}")
    if not math.isfinite(value) or value <= 0:
        raise BatchError(path, f"{where} must be a positive finite number, got {value!r}")
    return float(value)


def _load_json(path: Path) -> dict:
    if not path.is_file():
        raise BatchError(path, "file not found")
    try:
        with path.open("r", encoding="utf-8-sig") as f:  # a byte-order mark is no error
            data = json.load(f)
    except json.JSONDecodeError as exc:
        raise BatchError(path, f"not valid JSON ({exc.msg} at line {exc.lineno})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise BatchError(path, f"cannot be read ({exc})") from None
    if not isinstance(data, dict):
        raise BatchError(path, "must hold a JSON object")
    return data


def _read_text(path: Path) -> str:
    try:
        with path.open("rb") as f:
            gz = f.read(2) == b"\x1f\x8b"
    except OSError as exc:
        raise BatchError(path, f"cannot be read ({type(exc).__name__}: {exc})") from None
    if gz != path.name.endswith(".gz"):
        what = "is gzip-compressed" if gz else "is not gzip-compressed"
        right = ".csv.gz" if gz else ".csv"
        raise BatchError(
            path, f"{what}: its name (and its entry in batch.json) must end in {right}"
        )
    try:
        if path.name.endswith(".gz"):
            with gzip.open(path, "rt", encoding="utf-8-sig") as f:
                return f.read()
        return path.read_text(encoding="utf-8-sig")  # Windows tools write a byte-order mark
    except (OSError, EOFError, zlib.error, UnicodeDecodeError) as exc:
        raise BatchError(path, f"cannot be read ({type(exc).__name__}: {exc})") from None


def read_table(path: Path, required: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Read a CSV(.gz) with a header; return the ``required`` columns as float arrays.

    Columns may come in any order; extra columns are ignored. Every value of a
    required column must be a finite number.
    """
    if not path.is_file():
        raise BatchError(path, "file not found")
    text = _read_text(path)
    lines = text.splitlines()
    if not lines or not lines[0].strip():
        raise BatchError(path, "empty file (no header row)")
    header = [h.strip().strip('"').strip() for h in lines[0].split(",")]
    missing = [c for c in required if c not in header]
    if missing:
        raise BatchError(path, f"missing column(s) {', '.join(missing)}{_header_hint(header)}")
    body = [ln for ln in lines[1:] if ln.strip()]
    if not body:
        raise BatchError(path, "header but no data rows")
    idx = [header.index(c) for c in required]
    try:
        data = np.loadtxt(
            io.StringIO("\n".join(body)), delimiter=",", usecols=idx, ndmin=2, dtype=float
        )
    except ValueError as exc:
        msg = str(exc).splitlines()[0]
        raise BatchError(path, f"a value is not a number ({msg})") from None
    if data.shape[0] != len(body):
        raise BatchError(path, "rows of unequal length")
    bad = ~np.isfinite(data)
    if bad.any():
        row, col = np.argwhere(bad)[0]
        raise BatchError(
            path, f"column {required[col]} row {row + 2}: value is not finite ({data[row, col]})"
        )
    return {c: data[:, i].copy() for i, c in enumerate(required)}


def _header_hint(header: list[str]) -> str:
    """What the header looks like, when that says why a column is missing."""
    for sep in (";", "\t", "|"):
        if len(header) == 1 and sep in header[0]:
            return f" (columns must be separated by commas; this header uses {sep!r})"
    names = ("time_s", *CARRIAGE_COLUMNS)
    lower = {h.lower(): h for h in header}
    near = [lower[c.lower()] for c in names if c.lower() in lower and lower[c.lower()] != c]
    if near:
        return f" (the header has {', '.join(near)}: column names are case-sensitive)"
    return ""


def _check_signals(path: Path, table: Mapping[str, np.ndarray]) -> None:
    """A channel that never changes (a dead or unplugged sensor) or that goes beyond any
    physical bogie motion (:data:`SIGNAL_LIMITS`) is an error, not a record."""
    for name, v in table.items():
        if np.ptp(v) == 0.0:
            raise BatchError(path, f"column {name} is constant ({v[0]:g}): a dead sensor?")
        limit, unit = SIGNAL_LIMITS["_acc" if name.endswith("_acc") else "_pitch_rate"]
        k = int(np.argmax(np.abs(v)))
        if abs(v[k]) > limit:
            raise BatchError(
                path,
                f"column {name} row {k + 2}: {v[k]:g} {unit} is beyond any bogie's motion "
                f"(±{limit:g} {unit}): a glitch, or another unit",
            )


def _check_time(path: Path, t: np.ndarray, fs: float) -> None:
    if len(t) < 2:
        raise BatchError(path, "fewer than 2 samples")
    d = np.diff(t)
    if np.any(d <= 0):
        k = int(np.argmax(d <= 0))
        raise BatchError(path, f"time_s is not increasing at row {k + 3}")
    dt = 1.0 / fs
    if abs(t[0]) > 0.5 * dt:
        raise BatchError(path, f"time_s must start at 0, starts at {t[0]}")
    step = np.median(d)
    if np.max(np.abs(d - step)) > TIME_RTOL * step + 1e-9:
        k = int(np.argmax(np.abs(d - step)))
        raise BatchError(
            path, f"time_s is not uniformly sampled (step {d[k]:.6g} s at row {k + 3})"
        )
    if abs(step - dt) > TIME_RTOL * dt:
        raise BatchError(
            path,
            f"sample_rate_hz {fs:g} disagrees with time_s (step {step:.6g} s = {1 / step:.6g} Hz)",
        )


def _read_vehicle(veh, meta_path: Path) -> VehicleSpec:
    """``batch.json``'s ``vehicle`` object, validated."""
    if not isinstance(veh, dict):
        raise BatchError(meta_path, "vehicle must be an object")
    model = veh.get("model")
    if model not in MODELS:
        raise BatchError(meta_path, f"vehicle.model must be one of {MODELS}, got {model!r}")
    glob, local = veh.get("global"), veh.get("local_mean")
    if not isinstance(glob, dict) or not isinstance(local, dict):
        raise BatchError(meta_path, "vehicle.global and vehicle.local_mean must be objects")
    for k in GLOBAL_KEYS[model]:
        if k not in glob:
            raise BatchError(meta_path, f"vehicle.global lacks {k!r}")
    for k in LOCAL_KEYS[model]:
        if k not in local:
            raise BatchError(meta_path, f"vehicle.local_mean lacks {k!r}")
    glob = {k: _positive_number(v, f"vehicle.global.{k}", meta_path) for k, v in glob.items()}
    local = {k: _positive_number(v, f"vehicle.local_mean.{k}", meta_path) for k, v in local.items()}
    return VehicleSpec(model, glob, local, _unit_id(veh.get("unit_id"), meta_path))


def _read_site(site, meta_path: Path) -> Site:
    """``batch.json``'s ``site`` object, validated."""
    if not isinstance(site, dict) or "id" not in site or "bridge_length_m" not in site:
        raise BatchError(meta_path, "site must be an object with id and bridge_length_m")
    healthy = site.get("healthy")
    if healthy not in (True, False, None):
        raise BatchError(meta_path, f"site.healthy must be true, false or null, got {healthy!r}")
    length = _positive_number(site["bridge_length_m"], "site.bridge_length_m", meta_path)
    return Site(id=str(site["id"]), bridge_length_m=length, healthy=healthy)


def _run_file_name(rm, where: str, seen: set, meta_path: Path) -> str:
    """A run's ``file``: one name in the batch folder, listed once, .csv or .csv.gz."""
    if not isinstance(rm, dict) or "file" not in rm:
        raise BatchError(meta_path, f"{where} must be an object with a file")
    fname = str(rm["file"])
    if fname in seen:
        raise BatchError(meta_path, f"{where}: file {fname} listed twice")
    seen.add(fname)
    if Path(fname).name != fname or fname in ("", ".", ".."):
        raise BatchError(
            meta_path, f"{where}: file {fname!r} must be a file name in the batch folder"
        )
    if not (fname.endswith(".csv") or fname.endswith(".csv.gz")):
        raise BatchError(meta_path, f"{where}: file {fname} must end in .csv or .csv.gz")
    return fname


def _read_run(folder: Path, meta_path: Path, i: int, rm, seen: set, fs, columns, min_off_m):
    """Run ``i`` of ``batch.json``'s ``runs``: its entry and its file, validated."""
    where = f"runs[{i}]"
    fname = _run_file_name(rm, where, seen, meta_path)
    speed = _positive_number(rm.get("speed_gps_mps"), f"{where}.speed_gps_mps", meta_path)
    t_e = rm.get("bridge_entry_time_s")
    if isinstance(t_e, bool) or not isinstance(t_e, (int, float)) or not math.isfinite(t_e):
        raise BatchError(meta_path, f"{where}.bridge_entry_time_s must be a finite number")
    run_path = folder / fname
    table = read_table(run_path, ("time_s",) + columns)
    t = table.pop("time_s")
    _check_time(run_path, t, fs)
    _check_signals(run_path, table)
    if not (0.0 < t_e < t[-1]):
        raise BatchError(
            run_path,
            f"bridge_entry_time_s {t_e} s is outside the record (0 to {t[-1]:.4g} s)",
        )
    if speed * t_e < min_off_m:
        raise BatchError(
            run_path,
            f"only {speed * t_e:.1f} m of off-bridge track at the GPS speed "
            f"(at least {min_off_m:g} m needed)",
        )
    return Run(fname, speed, float(t_e), t, table)


def read_batch(path, *, min_off_bridge_m: float = MIN_OFF_BRIDGE_M) -> Batch:
    """Read and validate a batch folder.

    Parameters
    ----------
    path : path-like
        Folder holding ``batch.json`` and the run files.
    min_off_bridge_m : float
        Shortest off-bridge stretch (m at the GPS speed) that a run may have.

    Returns
    -------
    Batch

    Raises
    ------
    BatchError
        With a one-line message naming the file and the problem.
    """
    folder = Path(path)
    if not folder.is_dir():
        raise BatchError(folder, "batch folder not found")
    meta_path = folder / "batch.json"
    meta = _load_json(meta_path)
    if meta.get("format") != FORMAT:
        raise BatchError(meta_path, f"format must be {FORMAT!r}, got {meta.get('format')!r}")
    for key in ("sample_rate_hz", "vehicle", "site", "runs"):
        if key not in meta:
            raise BatchError(meta_path, f"missing key {key!r}")
    fs = _positive_number(meta["sample_rate_hz"], "sample_rate_hz", meta_path)
    vehicle = _read_vehicle(meta["vehicle"], meta_path)
    site = _read_site(meta["site"], meta_path)
    runs_meta = meta["runs"]
    if not isinstance(runs_meta, list) or not runs_meta:
        raise BatchError(meta_path, "runs must be a non-empty list")
    columns = CARRIAGE_COLUMNS if vehicle.model == CARRIAGE else HALFCAR_COLUMNS
    seen: set = set()
    runs = tuple(
        _read_run(folder, meta_path, i, rm, seen, fs, columns, min_off_bridge_m)
        for i, rm in enumerate(runs_meta)
    )
    return Batch(
        path=folder,
        sample_rate_hz=fs,
        vehicle=vehicle,
        site=site,
        runs=runs,
        meta=meta,
        period=_period(meta.get("period"), meta_path),
    )


def read_truth(path) -> dict | None:
    """``truth.json`` of a synthetic batch, or None if the batch has none."""
    p = Path(path) / "truth.json"
    return _load_json(p) if p.exists() else None


def read_truth_ap(path, stem: str) -> dict[str, np.ndarray]:
    """True wheel displacements of one run (``truth_ap/<stem>.csv``), m, positive down."""
    folder = Path(path) / "truth_ap"
    p = folder / f"{stem}.csv"
    if not p.exists():
        p = folder / f"{stem}.csv.gz"
    header = _read_text(p).splitlines()[0].split(",") if p.exists() else []
    cols = tuple(c.strip() for c in header if c.strip().startswith("axle"))
    return read_table(p, ("time_s",) + cols)


def write_table(path: Path, columns: Mapping[str, np.ndarray], fmt: str = "%.9e") -> None:
    """Write columns as CSV (gzip-compressed if the name ends in ``.gz``)."""
    names = list(columns)
    data = np.column_stack([np.asarray(columns[n], dtype=float) for n in names])
    buf = io.StringIO()
    np.savetxt(buf, data, delimiter=",", header=",".join(names), comments="", fmt=fmt)
    text = buf.getvalue().replace("nan", "NaN")
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.name.endswith(".gz"):
        with gzip.open(path, "wt", encoding="utf-8", compresslevel=6) as f:
            f.write(text)
    else:
        path.write_text(text, encoding="utf-8")


def write_json(path: Path, data) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=1, allow_nan=False) + "\n", encoding="utf-8")


def write_batch(path, meta: Mapping, runs: Mapping[str, Mapping[str, np.ndarray]]) -> Path:
    """Write a batch folder: ``batch.json`` and one file per run.

    Parameters
    ----------
    path : path-like
        Folder to write (created).
    meta : mapping
        Content of ``batch.json``; ``format`` is set if absent.
    runs : mapping of file name to columns
        Each value holds ``time_s`` and the bogie signal columns.
    """
    folder = Path(path)
    folder.mkdir(parents=True, exist_ok=True)
    meta = dict(meta)
    meta.setdefault("format", FORMAT)
    for fname, cols in runs.items():
        write_table(folder / fname, cols, fmt="%.9e")
    write_json(folder / "batch.json", meta)
    return folder
