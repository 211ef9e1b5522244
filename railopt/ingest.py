"""``railopt ingest``: batches into a store, each assessed against its site's baselines.

For the batches given (each with a ``period``):

1. every input is checked first (readable, a period, not given twice; the store's
   schema version, model and method); a batch already in the store with the same
   content hash is left as it is, one whose content changed is refused unless
   ``force`` (then replaced); any refusal leaves the store as it was;
2. each new batch is analysed on its own (calibration with its own global properties,
   as ``assess --globals batch``: a batch's numbers do not depend on the batches it was
   ingested with), on worker processes or a Dask cluster;
3. the new healthy baselines of a site are checked against the site's others (each
   against them all; one that reads a D whose interval excludes 0 by a point, as
   ``assess`` warns, refuses the whole ingest) and committed first; a new baseline
   re-assesses every batch of its site (D is recomputed from the stored analyses);
4. then every other batch is committed as its analysis arrives, assessed against the
   site's baselines in the store.

Each batch is written in one transaction (its row, analysis, assessment and the site's
alarm, :mod:`railopt.monitor`), so a crash or Ctrl-C loses at most the batch being
written, and an ingest run again does the rest. Its report and figures (as ``assess``
writes them) go to ``DIR/batches/<site>/<name>-<hash>/`` just before.
"""

from __future__ import annotations

import pickle
import re
import shutil
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .assess import (
    Assessment,
    BatchAnalysis,
    BatchAssessment,
    analyse_batch,
    assessment_json,
    baseline_disagreements,
)
from .batch import Batch, Run, read_batch
from .errors import BatchError, InputError, RailoptError
from .monitor import GUARANTEE
from .parallel import default_workers, process_pool
from .store import BatchRecord, Store, StoreError, content_hash, ingest_lock


@dataclass(frozen=True, eq=False)
class Planned:
    """A batch to write: as given, its store key (absolute path), content hash, and the
    stored version it replaces (``force``) or None."""

    given: str
    key: str
    batch: Batch
    content_hash: str
    old: BatchRecord | None = None


@dataclass(frozen=True)
class IngestResult:
    """What an ingest did: paths as given, and one line per error or note."""

    ingested: tuple = ()
    replaced: tuple = ()
    unchanged: tuple = ()
    errors: tuple = ()
    notes: tuple = ()
    unconverged: tuple = ()
    reassessed: int = 0
    seconds: float = 0.0


# --- the stages (module functions: tests put cheap stand-ins in their place) ------------


def analyse(path: str, batch: Batch, model: str, method: str):
    """The batch's analysis (:func:`railopt.assess.analyse_batch`, its own globals), or
    the one-line error that stopped it. Runs in a worker."""
    options = dict(calibrate_globals=True, refine=True)
    try:
        return analyse_batch(path, batch, model, method, None, **options)
    except RailoptError as exc:
        msg = str(exc)
        return msg if path in msg or str(batch.path) in msg else f"{path}: {msg}"


def compare(analysis, baselines: Sequence):
    """D1, D2 of an analysis against its site's baselines' (:func:`railopt.damage.damage`)."""
    from .damage import damage

    return damage(analysis.influence, [b.influence for b in baselines])


def write_artefacts(
    folder: Path, model: str, method: str, analysis, damage, figures: dict | None = None
) -> None:
    """The batch's ``assessment.json``, ``report.md`` and figures, as ``assess`` writes them
    (``figures``: those drawn already by the worker, :func:`_task`)."""
    from .report import write_assessment

    write_assessment(folder, _one(model, method, analysis, damage), rendered=figures)


def _one(model: str, method: str, analysis, damage=None) -> Assessment:
    return Assessment(model, method, (BatchAssessment(analysis, analysis.path, damage=damage),))


def keep(analysis):
    """The analysis without its signals and profiles: what the store keeps (~100 kB)."""
    if not isinstance(analysis, BatchAnalysis):
        return analysis
    runs = tuple(
        Run(r.file, r.speed_gps_mps, r.bridge_entry_time_s, np.zeros(0), {})
        for r in analysis.batch.runs
    )
    return replace(analysis, batch=replace(analysis.batch, runs=runs), profiles=None)


def row_of(model: str, method: str, analysis, damage=None, error=None) -> dict:
    """The ``assessment.json`` row of one batch."""
    b = BatchAssessment(analysis, analysis.path, damage=damage, error=error)
    return assessment_json(Assessment(model, method, (b,)))["batches"][0]


def _task(path, batch, model, method):
    """A worker's part of a batch: its analysis (or error) and the figures that D does not
    enter, drawn here (:func:`railopt.report.analysis_figures`): they are most of the
    artefacts' time, which the command would otherwise spend alone, batch after batch."""
    from .report import analysis_figures

    a = analyse(path, batch, model, method)
    return a, (analysis_figures(_one(model, method, a)) if isinstance(a, BatchAnalysis) else {})


# --- inputs -------------------------------------------------------------------------------


def read_inputs(paths: Sequence[str]) -> list[tuple[str, str, Batch]]:
    """``(as given, absolute path, Batch)`` of each batch; :class:`InputError` (one line)
    for one without a period, or given twice."""
    seen: dict[str, str] = {}
    out = []
    for p in paths:
        key = str(Path(p).resolve())
        if key in seen:
            raise InputError(f"{p}: the same batch as {seen[key]}, given twice")
        seen[key] = p
        batch = read_batch(p)
        if batch.period is None:
            raise BatchError(
                Path(p) / "batch.json",
                'no period ({"start": "YYYY-MM-DD", "end": "YYYY-MM-DD"}): a store keeps '
                "batches over time and needs one",
            )
        out.append((p, key, batch))
    return out


def plan(store: Store | None, inputs, force: bool) -> tuple[list[Planned], list[str]]:
    """The batches to write and those unchanged; :class:`InputError` for a changed one
    without ``force``."""
    todo, same = [], []
    for given, key, batch in inputs:
        digest = content_hash(batch.path, [r.file for r in batch.runs])
        old = store.batch(key) if store is not None else None
        if old is not None and old.content_hash == digest:
            same.append(given)
            continue
        if old is not None and not force:
            raise InputError(
                f"{given}: changed since it was ingested (content hash {old.content_hash[:12]} "
                f"→ {digest[:12]}); use --force to replace it"
            )
        todo.append(Planned(given, key, batch, digest, old))
    return todo, same


def check_settings(store: Store | None, model: str, method: str) -> None:
    """A store holds the assessments of one model and method."""
    have = store.settings() if store is not None else {}
    if have and (have.get("model"), have.get("method")) != (model, method):
        raise InputError(
            f"{store.folder}: the store holds --model {have.get('model')} --method "
            f"{have.get('method')} assessments, not {model} / {method}"
        )


# --- running the analyses -----------------------------------------------------------------


@contextmanager
def _pool(n_tasks: int, dask: str | None, workers):
    """Where the analyses run: a Dask cluster (started only for work), worker processes,
    or this process (None)."""
    if dask is not None and n_tasks:
        from .cluster import dask_pool

        with dask_pool(dask) as pool:
            yield pool
        return
    n = default_workers(n_tasks, workers)
    if n <= 1:
        yield None
        return
    with process_pool(n) as pool:
        yield pool


def _results(items: Sequence[Planned], pool, model, method) -> Iterator:
    """``(analysis, figures)`` of ``items`` in their order, all submitted at once to
    ``pool`` (:func:`_task`); in this process (no pool) the figures are left to the
    artefacts (None)."""
    if pool is None:
        for p in items:
            yield analyse(p.key, p.batch, model, method), None
        return
    futures = [pool.submit(_task, p.key, p.batch, model, method) for p in items]
    try:
        for f in futures:
            yield f.result()
    finally:
        for f in futures:
            f.cancel()


# --- writing ------------------------------------------------------------------------------


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("._") or "batch"


def _artefact_dir(p: Planned) -> str:
    return f"batches/{_slug(p.batch.site.id)}/{_slug(Path(p.key).name)}-{p.content_hash[:8]}"


def _load(store: Store, rec: BatchRecord):
    return pickle.loads(store.analysis(rec.id))


def _baselines(store: Store, site: str) -> list:
    return [_load(store, r) for r in store.batches(site) if r.healthy is True]


def _fields(p: Planned) -> dict:
    b = p.batch
    return dict(
        path=p.key,
        content_hash=p.content_hash,
        site_id=b.site.id,
        healthy=b.site.healthy,
        period_start=b.period.start.isoformat(),
        period_end=b.period.end.isoformat(),
        unit_id=b.vehicle.unit_id,
        runs=len(b.runs),
        artefacts=_artefact_dir(p),
    )


def _no_baseline(site: str) -> str:
    return (
        f"site {site!r} has no healthy baseline batch (site.healthy = true) in the store yet: "
        "its D follows when one is ingested"
    )


def reassess_site(store: Store, site: str, model: str, method: str) -> int:
    """Recompute the D of every batch of ``site`` from the stored analyses (inside a
    transaction); the number of batches."""
    records = store.batches(site)
    # one object per batch: a baseline compared with itself is known as such by identity
    # (its vehicle uncertainty then cancels, :mod:`railopt.vehicle_uncertainty`)
    loaded = {rec.id: _load(store, rec) for rec in records}
    base = [loaded[rec.id] for rec in records if rec.healthy is True]
    for rec in records:
        a = loaded[rec.id]
        if not base:
            store.put_assessment(rec.id, row_of(model, method, a, error=_no_baseline(site)), 0)
            continue
        store.put_assessment(rec.id, row_of(model, method, a, compare(a, base)), len(base))
    return len(records)


def update_alarm(store: Store, site: str, every=None, sticky: bool = True) -> None:
    """The site's alarm state (:mod:`railopt.monitor`) from its stored assessments (and
    the network's others: ``every``, :func:`railopt.status.histories`). ``sticky``: an
    alarm once raised stays, from the batch it was raised at, until a healthy baseline
    after it restarts the chart, even where the network's later batches move that
    batch's unit's level (:mod:`railopt.unit_levels`): a raised alarm is acted on."""
    from .status import chart_of

    state = chart_of(store, site, every).alarm_state()
    old = store.alarm(site) if sticky else None
    if old and old["alarm"] and not state["alarm"]:
        restarted = any(
            r.healthy is True and r.period_end > old["alarm_since"]
            for r in store.batches(site)
        )  # fmt: skip
        if not restarted:
            state |= {"alarm": 1, "alarm_since": old["alarm_since"]}
    store.put_alarm(site, state)


def update_alarms(store: Store, sticky: bool = True) -> None:
    """Every site's alarm (inside a transaction): a batch of one site moves the network's
    estimate of its unit's level, and with it the charts of the others."""
    from .status import histories

    every = histories(store)
    for site in every:
        update_alarm(store, site, every, sticky)


def rechart(store: Store, guarantee: float) -> str:
    """Set the store's guarantee and every site's alarm at it afresh (one transaction);
    a note."""
    with store.transaction():
        store.put_settings({"guarantee": guarantee})
        update_alarms(store, sticky=False)
    return f"{store.folder}: every site re-charted at a guarantee of {guarantee:g}"


def _check_baselines(store, new: list[tuple[Planned, object]], keys, model, method) -> None:
    """Each site's baselines, the stored ones with the new: they must agree."""
    for site in sorted({p.batch.site.id for p, _ in new}):
        base = [
            _load(store, r)
            for r in (store.batches(site) if store is not None else [])
            if r.healthy is True and r.path not in keys
        ] + [a for p, a in new if p.batch.site.id == site]
        try:
            rows = tuple(BatchAssessment(a, a.path, damage=compare(a, base)) for a in base)
        except RailoptError as exc:
            msg = f"site {site!r}: its healthy baselines cannot be compared: {exc}"
            raise InputError(msg) from None
        lines = baseline_disagreements(Assessment(model, method, rows))
        if lines:
            more = f" (and {len(lines) - 1} more)" if len(lines) > 1 else ""
            raise InputError(f"{lines[0]}{more}; nothing ingested")


def _commit(
    store: Store,
    p: Planned,
    analysis,
    model: str,
    method: str,
    figures: dict | None = None,
    guarantee: float = GUARANTEE,
) -> tuple[int, str | None]:
    """Write one batch in one transaction; (batches re-assessed, a note or None).
    ``figures``: drawn by the worker (:func:`_task`); ``guarantee``: a new store's."""
    site = p.batch.site.id
    baseline_change = p.batch.site.healthy is True or (p.old is not None and p.old.healthy)
    base = _baselines(store, site)
    if p.old is not None:
        base = [b for b in base if b.path != p.old.path]
    if p.batch.site.healthy is True:
        base = base + [analysis]
    damage = compare(analysis, base) if base else None
    write_artefacts(store.folder / _artefact_dir(p), model, method, analysis, damage, figures)
    note = None if base else f"{p.given}: {_no_baseline(site)}"
    reassessed = 0
    with store.transaction():
        if not store.settings():  # a new store: its settings with its first batch
            store.put_settings({"model": model, "method": method, "guarantee": guarantee})
        if p.old is not None:
            store.delete_batch(p.old.id)
        batch_id = store.insert_batch(_fields(p), pickle.dumps(keep(analysis)))
        sites = {site} | ({p.old.site_id} if p.old is not None else set())
        if baseline_change:
            for s in sorted(sites):
                reassessed += reassess_site(store, s, model, method)
        else:
            err = None if base else _no_baseline(site)
            store.put_assessment(batch_id, row_of(model, method, analysis, damage, err), len(base))
        for s in sorted(sites):
            update_alarm(store, s)
    if p.old is not None and p.old.artefacts and p.old.artefacts != _artefact_dir(p):
        shutil.rmtree(store.folder / p.old.artefacts, ignore_errors=True)
    return reassessed, note


def ingest(
    paths: Sequence[str],
    store_dir,
    model: str = "carriage",
    method: str = "ipopt",
    *,
    force: bool = False,
    dask: str | None = None,
    workers: int | None = None,
    progress: Callable | None = None,
    guarantee: float | None = None,
) -> IngestResult:
    """Ingest batches into the store at ``store_dir`` (module doc).

    Parameters
    ----------
    paths : sequence of str
        Batch folders, each with a ``period``.
    store_dir : path-like
        The store (made if there is none).
    model, method : str
        Analysis model and calibration solver (:func:`railopt.assess.analyse_batch`);
        one store holds one of each.
    force : bool
        Replace a stored batch whose content changed.
    dask : str, optional
        Run the analyses on Dask (:func:`railopt.cluster.dask_pool`: ``"local"``,
        ``"local:N"`` or a scheduler address); default: ``workers`` worker processes
        (default: every core; 1: this process).
    progress : callable, optional
        ``progress(iterable, total)`` wraps the iterable of the analyses as they arrive
        (a progress bar).
    guarantee : float, optional
        The chance a healthy site's in-control ARL is at least ARL0 that the alarm limits
        are set for (:data:`railopt.monitor.GUARANTEE` in a new store); a store keeps its
        own, and another value re-charts every site of it.

    Raises
    ------
    InputError, BatchError, StoreError
        One line; the store is left as it was.
    """
    from .status import guarantee_of

    t0 = time.perf_counter()
    store_dir = Path(store_dir)
    _check_options(store_dir, dask, guarantee)
    inputs = read_inputs(paths)
    with ExitStack() as stack:
        stack.enter_context(ingest_lock(store_dir))
        run = _Session(stack, store_dir, model, method, guarantee or GUARANTEE)
        if Store.exists(store_dir):
            run.open(Store.open(store_dir))
        check_settings(run.store, model, method)
        todo, same = plan(run.store, inputs, force)
        if run.store is not None and guarantee is not None and guarantee != guarantee_of(run.store):
            run.notes.append(rechart(run.store, guarantee))
        for p, a, figure in run.analysed(todo, dask, workers, progress):
            run.commit(p, a, figure)
        if run.done:
            with run.store.transaction():
                update_alarms(run.store)
    return IngestResult(
        ingested=tuple(p.given for p in run.done if p.old is None),
        replaced=tuple(p.given for p in run.done if p.old is not None),
        unchanged=tuple(same),
        errors=tuple(run.errors),
        notes=tuple(run.notes),
        unconverged=tuple(run.slow),
        reassessed=run.reassessed,
        seconds=time.perf_counter() - t0,
    )


def _check_options(store_dir: Path, dask: str | None, guarantee: float | None) -> None:
    """Refuse a malformed ``--dask``, a ``--guarantee`` out of range and a store of an
    unknown schema version, before anything is read or run."""
    if dask is not None:
        from .cluster import parse_address

        parse_address(dask)
    if guarantee is not None and not 0.5 <= guarantee < 1.0:
        raise InputError(f"--guarantee must be at least 0.5 and below 1, not {guarantee:g}")
    if Store.exists(store_dir):
        Store.open(store_dir).close()


@dataclass(eq=False)
class _Session:
    """One :func:`ingest`: its store (made at the first commit if there is none) and what
    it has done so far."""

    stack: ExitStack
    store_dir: Path
    model: str
    method: str
    guarantee: float
    store: Store | None = None
    errors: list = field(default_factory=list)
    notes: list = field(default_factory=list)
    done: list = field(default_factory=list)
    slow: list = field(default_factory=list)
    reassessed: int = 0

    def open(self, store: Store) -> None:
        self.store = store
        self.stack.callback(store.close)

    def analysed(self, todo: list[Planned], dask, workers, progress) -> Iterator:
        """``(planned, analysis or error line, figure)`` of every batch of ``todo``, the
        healthy ones first; the new baselines are checked before any other is given."""
        healthy = [p for p in todo if p.batch.site.healthy is True]
        others = [p for p in todo if p.batch.site.healthy is not True]
        pool = self.stack.enter_context(_pool(len(todo), dask, workers))
        results = _results(healthy + others, pool, self.model, self.method)
        self.stack.callback(results.close)
        it = iter(progress(results, len(todo)) if progress else results)
        new_base = []
        for p in healthy:
            a, figure = next(it)
            (self.errors.append(a) if isinstance(a, str) else new_base.append((p, a, figure)))
        if new_base:
            base = [(p, a) for p, a, _ in new_base]
            _check_baselines(self.store, base, {p.key for p in todo}, self.model, self.method)
        yield from new_base
        for p in others:  # committed one by one as they arrive
            a, figure = next(it)
            yield p, a, figure

    def commit(self, p: Planned, a, figure) -> None:
        """Store one analysed batch (an error line is kept as an error)."""
        if isinstance(a, str):
            self.errors.append(a)
            return
        if self.store is None:
            self.open(Store.create(self.store_dir))
        try:
            n, note = _commit(self.store, p, a, self.model, self.method, figure, self.guarantee)
        except RailoptError as exc:
            self.errors.append(f"{p.given}: {exc}")
            return
        self.reassessed += n
        self.notes += [note] if note else []
        self.done.append(p)
        cal = getattr(a, "calibration", None)
        if cal is not None and not cal.converged:
            self.slow.append(p.given)


def print_result(result: IngestResult, store_dir, file=None) -> None:
    """The ingest's summary (stdout) and its errors and notes (stderr)."""
    for line in result.errors:
        print(f"railopt: error: {line}", file=sys.stderr)
    for line in result.notes:
        print(f"railopt: note: {line}", file=sys.stderr)
    print(
        f"{store_dir}: {len(result.ingested)} ingested, {len(result.replaced)} replaced, "
        f"{len(result.unchanged)} unchanged, {len(result.errors)} failed; "
        f"{result.reassessed} re-assessed ({result.seconds:.1f} s)",
        file=file or sys.stdout,
    )


__all__ = ["IngestResult", "StoreError", "ingest", "print_result", "reassess_site"]
