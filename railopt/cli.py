"""Command line: a thin shell over the library.

Exit status: 0 done, 2 bad input, 3 a solver did not converge (its best estimate is
still written, marked).
"""

from __future__ import annotations

import argparse
import math
import sys
from contextlib import contextmanager
from pathlib import Path

from .blindtest import MODELS as BLIND_TEST_MODELS
from .errors import InputError, RailoptError
from .properties import HALFCAR_MASSES
from .report import fixed, interval


def _out_dir(path: str, force: bool, create: bool = True) -> Path:
    """An output folder that is new, empty, or that ``--force`` allows to reuse; made
    now, or (``create=False``) checked now and made by the caller once it has results."""
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise InputError(f"{out}: folder exists and is not empty (use --force to write into it)")
    if create:
        make_dir(out)
    return out


def make_dir(out: Path) -> None:
    """Create an output folder, or say in one line why it cannot be."""
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"{out}: cannot create the output folder ({exc.strerror})") from None


def _progress(desc: str):
    from tqdm import tqdm

    return lambda it: tqdm(it, desc=desc, unit="run", leave=False, file=sys.stderr)


def cmd_profile(args) -> int:
    from .batch import read_batch
    from .calibration.transcription import checked_speeds
    from .profiles import profile_batch, write_profiles
    from .properties import default_properties, read_properties

    batch = read_batch(args.batch)
    props = (
        read_properties(args.properties, batch) if args.properties else default_properties(batch)
    )
    # the calibration's checks of units, signs and geometry, before anything is written
    checked_speeds(batch, props, args.model)
    out = _out_dir(args.out, args.force)
    profiles = profile_batch(batch, props, args.model, progress=_progress("profile"))
    write_profiles(out, profiles)
    print(
        f"wrote {len(profiles.runs)} profiles to {out / 'profiles'} and {out / 'profile_mean.csv'}"
    )
    return 0


def _method_option(q) -> None:
    from .calibration import METHODS

    q.add_argument(
        "--method",
        choices=METHODS,
        default="ipopt",
        help="solver of the runs' m_v, I_v and speeds: IPOPT (default, on the "
        "Newmark-constrained CasADi NLP), the same explicitly, IPOPT on the condensed "
        "problem, scipy least_squares, Cross-Entropy; the same optimum. The unit's "
        "globals (fitted jointly with the runs) and the within-bogie refinement are "
        "always solved by scipy least_squares: their residuals are the inverse "
        "Newmark filter rebuilt at each trial of the globals, with no symbolic form",
    )


class _Parser(argparse.ArgumentParser):
    """Usage errors reach the user as every other bad input does: one line, exit 2."""

    def error(self, message):
        raise InputError(f"{self.prog}: {message}")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="railopt", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)

    q = sub.add_parser("profile", help="apparent profile of every run of a batch")
    q.add_argument("batch", help="batch folder (railopt-batch/1)")
    q.add_argument("--out", required=True, help="output folder")
    q.add_argument("--properties", help="JSON of global and per-run properties")
    q.add_argument("--model", choices=("carriage", "halfcar"), default="carriage")
    q.add_argument("--force", action="store_true", help="write into a non-empty folder")
    q.set_defaults(func=cmd_profile)

    q = sub.add_parser("simulate", help="simulate the batches of a scenario (problems/*.toml)")
    q.add_argument("problem", help="scenario TOML file")
    q.add_argument("--out", required=True, help="output folder (one sub-folder per batch)")
    q.add_argument("--runs", type=int, help="runs per batch (default: the scenario's)")
    q.add_argument("--seed", type=int, help="random seed (default: the scenario's)")
    q.add_argument("--force", action="store_true", help="write into a non-empty folder")
    q.set_defaults(func=cmd_simulate)

    q = sub.add_parser("calibrate", help="fleet self-calibration of a batch (Section 4)")
    q.add_argument("batch", help="batch folder (railopt-batch/1)")
    _method_option(q)
    q.add_argument("--out", required=True, help="output folder")
    q.add_argument("--model", choices=("carriage", "halfcar"), default="carriage")
    q.add_argument("--force", action="store_true", help="write into a non-empty folder")
    q.set_defaults(func=cmd_calibrate)

    q = sub.add_parser("assess", help="bridge damage of batches against their healthy baselines")
    q.add_argument("batches", nargs="+", metavar="BATCH", help="batch folders")
    q.add_argument("--model", choices=("carriage", "halfcar"), default="carriage")
    _method_option(q)
    q.add_argument("--out", required=True, help="output folder")
    q.add_argument("--force", action="store_true", help="write into a non-empty folder")
    q.add_argument(
        "--globals",
        choices=("unit", "batch", "off"),
        default="unit",
        help="calibrate the global vehicle properties once per named unit (vehicle.unit_id; "
        "a half-car analysis also per unit its batches' own fits show) and in every other "
        "batch on its own (default), in every batch, or not at all (the reference taken as "
        "exact)",
    )
    _halfcar_masses_option(q)
    q.add_argument(
        "--refine",
        choices=("on", "off"),
        default="on",
        help="carriage model and half-car with the carriage's masses: refine each batch's "
        "calibrated properties on the agreement of each bogie's two axles off the bridge "
        "(default on)",
    )
    _dask_option(q)
    q.set_defaults(func=cmd_assess)

    q = sub.add_parser("blind-test", help="the paper's blind test: simulate, assess, Table 5")
    q.add_argument("--runs", type=int, help="runs per batch (default: the scenario's)")
    q.add_argument("--seed", type=int, help="random seed (default: the scenario's)")
    q.add_argument("--problem", default=None, help="scenario (default problems/blind-test.toml)")
    _method_option(q)
    q.add_argument("--out", default="out/blind-test", help="output folder (simulation cached)")
    q.add_argument(
        "--models",
        default=",".join(BLIND_TEST_MODELS),
        help="analyses, comma-separated (default: all of them)",
    )
    _dask_option(q)
    q.set_defaults(func=cmd_blind_test)
    _network_parsers(sub)
    return p


def _dask_option(q) -> None:
    q.add_argument(
        "--dask",
        metavar="ADDRESS",
        help="run the batches on Dask: 'local' (a LocalCluster, one single-threaded worker "
        "per core; 'local:N' for N workers) or a scheduler's tcp://HOST:PORT "
        "(default: worker processes of this command)",
    )


def _network_parsers(sub) -> None:
    q = sub.add_parser("ingest", help="assess batches into a store and update its alarms")
    q.add_argument("batches", nargs="+", metavar="BATCH", help="batch folders (with a period)")
    q.add_argument("--store", required=True, metavar="DIR", help="the store (made if new)")
    q.add_argument("--model", choices=("carriage", "halfcar"), default="carriage")
    _method_option(q)
    _dask_option(q)
    q.add_argument("--force", action="store_true", help="replace a batch whose content changed")
    q.add_argument(
        "--guarantee",
        type=float,
        metavar="P",
        help="chance a healthy site waits at least 370 batches for a false alarm, which the "
        "alarm limits are set for (a new store: 0.9; another value re-charts every site)",
    )
    q.set_defaults(func=cmd_ingest)

    q = sub.add_parser("status", help="one row per site of a store: latest D, trend, alarm")
    q.add_argument("--store", required=True, metavar="DIR")
    q.add_argument("--json", action="store_true", help="JSON on stdout instead of a table")
    q.set_defaults(func=cmd_status)

    q = sub.add_parser("trend", help="a site's D over time and its alarm chart")
    q.add_argument("site", metavar="SITE", help="site id")
    q.add_argument("--store", required=True, metavar="DIR")
    q.add_argument("--out", required=True, help="output folder (trend.png, trend.csv)")
    q.add_argument("--force", action="store_true", help="write into a non-empty folder")
    q.set_defaults(func=cmd_trend)


def _halfcar_masses_option(q) -> None:
    q.add_argument(
        "--halfcar-masses",
        choices=HALFCAR_MASSES,
        default=HALFCAR_MASSES[0],
        help="half-car of a carriage batch: the runs' body masses, the site means "
        "(default, the paper's Section 6.2) or the carriage calibration's",
    )


def _batch_progress(desc: str):
    from tqdm import tqdm

    return lambda it: tqdm(list(it), desc=desc, unit="batch", file=sys.stderr)


def cmd_assess(args) -> int:
    from .assess import VEHICLE_NOTE_SD_PERCENT, assess, baseline_disagreements
    from .batch import read_batch
    from .report import write_assessment

    seen: dict[Path, str] = {}
    for p in args.batches:  # one batch twice would count its runs twice in its baseline
        if (key := Path(p).resolve()) in seen:
            raise InputError(f"{p}: the same batch as {seen[key]}, given twice")
        seen[key] = p
    batches = [(p, read_batch(p)) for p in args.batches]  # every input checked first
    out = _out_dir(args.out, args.force)
    with _executor(args.dask) as executor:
        result = assess(
            batches,
            model=args.model,
            method=args.method,
            progress=_batch_progress(f"assess {args.model}"),
            globals_mode=args.globals,
            halfcar_masses=args.halfcar_masses,
            refine=args.refine == "on",
            executor=executor,
        )
    write_assessment(out, result)
    for b in result.batches:
        if b.error:
            print(f"railopt: error: {b.error}", file=sys.stderr)
        else:
            d = b.damage
            print(
                f"{b.path}: D1 {fixed(d.D1_percent)} %{_interval(d.D1_ci95)}, "
                f"D2 {fixed(d.D2_percent)} %{_interval(d.D2_ci95)}{_no_interval(d)}"
            )
            if b.analysis.track_note:
                print(f"railopt: note: {b.path}: {b.analysis.track_note}", file=sys.stderr)
            if (d.vehicle_sd_percent[0] or 0.0) > VEHICLE_NOTE_SD_PERCENT:
                print(
                    f"railopt: note: {b.path}: the units' load levels, which no record fixes, "
                    f"add ±{1.96 * d.vehicle_sd_percent[0]:.1f} points to D1 (in its interval); "
                    "batches naming one unit (vehicle.unit_id) cancel them",
                    file=sys.stderr,
                )
    print(f"wrote {out / 'assessment.json'} and {out / 'report.md'}")
    for line in baseline_disagreements(result):
        print(f"railopt: warning: {line}", file=sys.stderr)
    for b in result.unconverged:
        _warn_unconverged(b.path)
    return _status(bool(result.failed), bool(result.unconverged))


def _interval(ci) -> str:
    """`` [lo, hi]`` of a 95 % interval, or nothing where there is none."""
    text = interval(ci, sep=", ")
    return f" [{text}]" if text else ""


def _no_interval(d) -> str:
    """Why a batch's D has no interval (too few runs to resample), or nothing."""
    from .influence import MIN_BOOT_RUNS

    if all(map(math.isfinite, (*d.D1_ci95, *d.D2_ci95))):
        return ""
    return f" (no interval: the batch or its baseline has fewer than {MIN_BOOT_RUNS} runs)"


def _warn_unconverged(where: str) -> None:
    print(
        f"railopt: warning: {where}: calibration did not converge (best estimate used, "
        "marked in assessment.json)",
        file=sys.stderr,
    )


def _status(failed: bool, unconverged: bool) -> int:
    """Exit status of a run over batches: 2 if one failed, 3 if one did not converge."""
    return 2 if failed else 3 if unconverged else 0


def cmd_blind_test(args) -> int:
    from .blindtest import DEFAULT_PROBLEM, run_blind_test

    problem = Path(args.problem) if args.problem else DEFAULT_PROBLEM
    if not problem.is_file():
        raise InputError(f"{problem}: scenario file not found")
    models = tuple(m.strip() for m in args.models.split(",") if m.strip())
    bad = [m for m in models if m not in BLIND_TEST_MODELS]
    if not models or bad:
        raise InputError(
            f"--models: expected some of {', '.join(BLIND_TEST_MODELS)}, got {args.models!r}"
        )
    out = Path(args.out)
    with _executor(args.dask) as executor:
        scores, text = run_blind_test(
            out,
            runs=args.runs,
            seed=args.seed,
            problem=problem,
            method=args.method,
            models=models,
            progress=_batch_progress,
            executor=executor,
        )
    print(text)
    reports = [str(out / m / "report.md") for m in models] + [str(out / "table5.md")]
    print("reports: " + ", ".join(reports))
    for s in scores:
        if s.error:
            print(f"railopt: error: {s.model}: {s.error}", file=sys.stderr)
        elif not s.converged:
            _warn_unconverged(f"{s.model}: {s.batch}")
    return _status(any(s.error for s in scores), any(not s.converged for s in scores))


def cmd_simulate(args) -> int:
    from .simulate.scenarios import simulate_scenario

    out = _out_dir(args.out, args.force)
    paths = simulate_scenario(Path(args.problem), out, runs=args.runs, seed=args.seed)
    print(f"wrote {len(paths)} batches to {out}")
    return 0


def cmd_calibrate(args) -> int:
    from .batch import read_batch
    from .calibration import calibrate, write_calibration

    batch = read_batch(args.batch)
    out = _out_dir(args.out, args.force, create=False)  # no folder for a batch refused
    result = calibrate(batch, method=args.method, analysis=args.model, progress=True)
    make_dir(out)
    write_calibration(out, batch, result, analysis=args.model)
    state = "converged" if result.converged else "DID NOT CONVERGE (best estimate written)"
    print(f"{args.method}: objective {result.objective:.4g} in {result.seconds:.1f} s, {state}")
    return 0 if result.converged else 3


@contextmanager
def _executor(spec: str | None):
    """The Dask pool of ``--dask`` (:mod:`railopt.cluster`), or None without it."""
    if not spec:
        yield None
        return
    from .cluster import dask_pool

    with dask_pool(spec) as pool:
        yield pool


def cmd_ingest(args) -> int:
    from tqdm import tqdm

    from .ingest import ingest, print_result

    result = ingest(
        args.batches,
        args.store,
        args.model,
        args.method,
        force=args.force,
        dask=args.dask,
        progress=lambda it, n: tqdm(it, "ingest", n, unit="batch", file=sys.stderr, leave=False),
        guarantee=args.guarantee,
    )
    print_result(result, args.store)
    for p in result.unconverged:
        _warn_unconverged(p)
    return _status(bool(result.errors), bool(result.unconverged))


def cmd_status(args) -> int:
    import json

    from .status import status_json, status_table
    from .store import Store

    store = Store.open(args.store)
    try:
        data = status_json(store)
    finally:
        store.close()
    print(json.dumps(data, indent=1) if args.json else status_table(data))
    return 0


def cmd_trend(args) -> int:
    from .store import Store
    from .trend import write_trend

    store = Store.open(args.store)
    try:
        if args.site not in store.sites():
            known = ", ".join(store.sites()) or "none"
            raise InputError(f"site {args.site!r}: not in the store {args.store} (sites: {known})")
        out = _out_dir(args.out, args.force)
        csv_path, png = write_trend(store, args.site, out)
    finally:
        store.close()
    print(f"wrote {csv_path} and {png}")
    return 0


def main(argv=None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        return int(args.func(args) or 0)
    except RailoptError as exc:
        msg = str(exc).replace("\n", " ")
        print(f"railopt: error: {msg}", file=sys.stderr)
        return exc.exit_status
    except KeyboardInterrupt:
        print("railopt: interrupted", file=sys.stderr)
        return 130
    except OSError as exc:  # writing the outputs: a full disk, a read-only folder
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"railopt: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
