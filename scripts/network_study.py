"""A bridge network over time: simulate sites × weeks, ingest week by week, score the alarms.

Each site is a scenario of ``problems/blind-test.toml`` (Table 4 carriage, a culvert on
ballasted track, a unit of the fleet per batch) with its own seed (its own track and
vehicles) and span; its bridge states are its weeks: healthy for the first weeks (the
first ``--baselines`` marked ``site.healthy = true``), then for the degrading sites a
loss of EI from an onset week on, sudden (a step) or gradual (a rise per week), at
several sizes. Every batch gets its week as ``period``. The weeks are ingested in
order, one ``ingest`` per week (all sites' batches of that week), into ``OUT/store``;
then, per site, the alarm against the truth:

- detection delay: batches from the first week whose loss reaches 3 % to the alarm;
- false alarms: healthy sites that alarm, and degrading sites that alarm before onset;
- batches per hour per core of the ingest; and, with ``--speedup-batches N``, the
  speed-up of 2 Dask workers over 1 on an ingest of the first N batches (fresh stores,
  ``--dask local:1`` and ``local:2``), with the two stores' D compared.

Usage::

    python scripts/network_study.py --out out/network --sites 4 --weeks 8 --runs 6

Prints the tables and writes ``OUT/summary.json``. The simulation is cached in
``OUT/batches`` (per site: delete the folder to redo it).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sqlite3
import sys
import time
from dataclasses import asdict, dataclass
from datetime import date, timedelta
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy: the Markov chains' solves
import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


from railopt.ingest import ingest  # noqa: E402
from railopt.monitor import (  # noqa: E402
    detection_delays,
    false_alarm_probability,
    limit_for_guarantee,
    loss_history,
)
from railopt.simulate.scenarios import simulate_scenario  # noqa: E402
from railopt.status import guarantee_of, histories, network_chart  # noqa: E402
from railopt.store import Store  # noqa: E402

BASE = ROOT / "problems" / "blind-test.toml"
FIRST_MONDAY = date(2026, 1, 5)
#: (kind, size): sudden steps of size %, gradual rises of size % per week; cycled.
DEGRADATIONS = (("sudden", 6.0), ("gradual", 3.0), ("gradual", 1.5), ("sudden", 4.0))
SPANS_M = (10.2, 12.0)
THRESHOLD = 3.0
#: Largest loss of EI a degrading site reaches, %: a gradual loss stops there (long
#: before, every rule alarms; the simulator takes losses below 100 %).
MAX_LOSS = 30.0


@dataclass(frozen=True)
class SiteSpec:
    """One site of the network: id, span (m), seed, and its degradation (or none)."""

    id: str
    span_m: float
    seed: int
    kind: str | None
    size: float
    onset: int  # 0-based week of the first loss

    def loss(self, weeks: int) -> np.ndarray:
        if self.kind is None:
            return np.zeros(weeks)
        return np.minimum(loss_history(weeks, self.onset, self.kind, self.size), MAX_LOSS)


def network(n_sites: int, weeks: int, baselines: int, n_degrading: int, seed: int):
    """The sites: the first ``n_degrading`` degrade, the rest do not. Onsets are staggered
    over the first half of the weeks after the baselines, so that a degrading site is
    watched healthy for a while too (its false alarms before onset count)."""
    sites = []
    half = max(1, (weeks - baselines) // 2)
    for k in range(n_sites):
        kind, size = DEGRADATIONS[k % len(DEGRADATIONS)] if k < n_degrading else (None, 0.0)
        onset = min(baselines + (3 * k) % half, weeks - 1)
        sites.append(
            SiteSpec(
                f"site-{k + 1:02d}", SPANS_M[k % len(SPANS_M)], seed + 101 * k, kind, size, onset
            )
        )
    return sites


def fleet_size(units: str) -> int | None:
    """N of ``--units fleet:N`` (one fleet of N units for the whole network), else None."""
    return int(units.split(":", 1)[1]) if units.startswith("fleet:") else None


def roster(site: SiteSpec, weeks: int, units: str, seed: int) -> list[int]:
    """The unit (1..N) of the network's fleet that records each week at ``site``: drawn
    per site and week, as the routes' timetables put the units on the line."""
    n = fleet_size(units)
    rng = np.random.default_rng([seed, 1, int(site.id.split("-")[-1])])
    return [int(u) for u in rng.integers(1, n + 1, weeks)]


def scenario_toml(
    site: SiteSpec, weeks: int, runs: int, units: str = "per-batch", seed: int = 0
) -> str:
    loss = [round(float(x), 4) for x in site.loss(weeks)]
    names = [f"week-{w + 1:02d}" for w in range(weeks)]
    if units == "per-batch":
        fleet = ""
    elif fleet_size(units):  # one fleet for the whole network: its own seed, a roster
        fleet = (
            f"\n[vehicle]\nunits = {fleet_size(units)}\nfleet_seed = {seed}\n"
            f"roster = {roster(site, weeks, units, seed)}\n"
        )
    else:
        fleet = f"\n[vehicle]\nunits = {int(units)}\n"
    return (
        f'extends = "{BASE}"\n\n[scenario]\nseed = {site.seed}\nruns = {runs}\n\n'
        f'[site]\nid = "{site.id}"\n\n[bridge]\nspan_m = {site.span_m}\n'
        f"damage_percent = {loss}\nstate_names = {json.dumps(names)}\n\n[profile]\ncount = 1\n"
        + fleet
    )


def period(week: int) -> dict:
    start = FIRST_MONDAY + timedelta(weeks=week)
    return {"start": start.isoformat(), "end": (start + timedelta(days=6)).isoformat()}


def simulate_site(
    site: SiteSpec,
    weeks: int,
    runs: int,
    baselines: int,
    out: Path,
    units: str = "per-batch",
    seed: int = 0,
    reuse: bool = False,
) -> list[Path]:
    """The site's batches (cached), each with its period, flag and its unit's id (a
    site's own fleet: prefixed with the site; the network's: ``fleet-unit-k``).
    ``reuse``: batches already there are kept whatever scenario file made them (a
    scoring of a store reads only their truth)."""
    folder = out / site.id
    toml = out / f"{site.id}.toml"
    text = scenario_toml(site, weeks, runs, units, seed)
    paths = [folder / f"profile-1_week-{w + 1:02d}" for w in range(weeks)]  # the simulator's
    cached = reuse or (toml.exists() and toml.read_text() == text)
    if not (cached and all((p / "truth.json").is_file() for p in paths)):
        shutil.rmtree(folder, ignore_errors=True)
        out.mkdir(parents=True, exist_ok=True)
        toml.write_text(text)
        simulate_scenario(toml, folder)
    for w, p in enumerate(paths):
        meta = json.loads((p / "batch.json").read_text())
        meta["period"] = period(w)
        meta["site"]["healthy"] = True if w < baselines else None
        unit = str(meta["vehicle"]["unit_id"]).split("unit-")[-1]
        owner = "fleet" if fleet_size(units) else site.id
        meta["vehicle"]["unit_id"] = f"{owner}-unit-{unit}"
        (p / "batch.json").write_text(json.dumps(meta, indent=1) + "\n")
    return paths


def ingest_weeks(
    paths_by_site: dict, weeks: int, store: Path, dask: str | None, guarantee: float | None = None
) -> list[float]:
    """One ingest per week (every site's batch of that week); the seconds of each."""
    seconds = []
    for w in range(weeks):
        week = [str(paths[w]) for paths in paths_by_site.values()]
        t0 = time.perf_counter()
        res = ingest(week, store, dask=dask, guarantee=guarantee)
        seconds.append(time.perf_counter() - t0)
        for line in res.errors:
            print(f"  error: {line}", file=sys.stderr)
        print(
            f"  week {w + 1:2d}: {len(res.ingested)} ingested, {len(res.unchanged)} unchanged "
            f"in {seconds[-1]:.0f} s",
            flush=True,
        )
    return seconds


def replay(store: Store, weeks: int, guarantee: float | None = None) -> tuple[dict, dict]:
    """Each site's alarm as ``railopt status`` would have shown it week by week: the week
    (0-based) its alarm was first raised, charting each week with the store's batches up
    to that week's end (the network's unit levels fitted again each week, so no batch's
    correction uses a later one), and each site's chart at the last week."""
    every = histories(store)
    g = guarantee_of(store) if guarantee is None else guarantee
    raised, last = {}, {}
    for w in range(weeks):
        end = period(w)["end"]
        now = {s: [r for r in h if r.batch.period_end <= end] for s, h in every.items()}
        for s in now:
            last[s] = network_chart(now, s, g)
            if s not in raised and last[s].chart.alarm_index is not None:
                raised[s] = w
    return raised, last


def score_site(site: SiteSpec, weeks: int, raised: dict, sc) -> dict:
    """The site's alarm against its truth; delays in batches (weeks). ``raised``: the
    week each site's alarm was first raised (:func:`replay`); ``sc``: its last chart."""
    alarm_week = raised.get(site.id)
    loss = site.loss(weeks)
    reach = np.flatnonzero(loss >= THRESHOLD)
    reach_week = int(reach[0]) if len(reach) else None
    out = {
        "site": site.id,
        "kind": site.kind or "healthy",
        "size": site.size,
        "onset_week": site.onset + 1 if site.kind else None,
        "reach_3_week": None if reach_week is None else reach_week + 1,
        "alarm_week": None if alarm_week is None else alarm_week + 1,
        "delay_batches": None,
        "false_alarm": bool(
            alarm_week is not None and (site.kind is None or alarm_week < site.onset)
        ),
        "D1": [r.d1 for r in sc.history],
        "D1_as_assessed": [
            (r.row.get("network_level") or {}).get("as_assessed", {}).get("D1_percent", r.d1)
            for r in sc.history
        ],
        "corrected": sum("network_level" in r.row for r in sc.charted),
        "sd": [float(x) for x in sc.chart.sd_percent],
        "z": [float(x) for x in sc.chart.z],
        "tau": sc.chart.shared_sd_percent,
        "limit": sc.chart.limit,
    }
    if reach_week is not None and alarm_week is not None:
        out["delay_batches"] = alarm_week - reach_week
    if reach_week is not None and len(sc.chart.sd_percent):
        sigma, tau = float(np.median(sc.chart.sd_percent)), sc.chart.shared_sd_percent
        mc = detection_delays(loss, sigma, THRESHOLD, 2000, h=sc.chart.limit, offset_sd=tau)
        out["mc_delay_median"] = float(np.nanmedian(mc))
        out["mc_within_4"] = float(np.mean((mc >= 0) & (mc <= 4)))
        out["mc_before_3"] = float(np.mean(mc < 0))
    return out


def score_all(sites, weeks: int, store: Store, guarantee: float | None = None) -> list[dict]:
    """:func:`score_site` of every site, from one :func:`replay` (at ``guarantee``: the
    store's by default; the same stored D)."""
    raised, last = replay(store, weeks, guarantee)
    return [score_site(s, weeks, raised, last[s.id]) for s in sites]


#: Guarantees of the trade-off table (``ingest --guarantee``).
GUARANTEES = (0.8, 0.9, 0.95, 0.99)


def guarantee_rows(sites, scores, weeks: int, baselines: int, store: Store) -> list[dict]:
    """Per guarantee: what the rule's model expects of this network (its median σ and τ,
    each healthy site charted for ``weeks − baselines`` batches, each degradation kind)
    and what the stored D gave when charted at it."""
    sigma = float(np.median([np.median(sc["sd"]) for sc in scores if sc["sd"]]))
    tau = float(np.median([sc["tau"] for sc in scores if sc["sd"]]))
    n = weeks - baselines
    kinds = sorted({(s.kind, s.size, s.onset) for s in sites if s.kind}, key=str)
    healthy = sum(s.kind is None for s in sites)
    rows = []
    for g in GUARANTEES:
        h = limit_for_guarantee(tau / sigma, g)
        p_fa = false_alarm_probability(n, 20000, h=h, offset_sd=tau / sigma)
        within = []
        for kind, size, onset in kinds:
            loss = np.minimum(loss_history(weeks, onset, kind, size), MAX_LOSS)
            d = detection_delays(loss, sigma, THRESHOLD, 2000, h=h, offset_sd=tau)
            within.append(float(np.mean((d >= 0) & (d <= 4))))
        measured = score_all(sites, weeks, store, g)
        delays = [m["delay_batches"] for m, s in zip(measured, sites, strict=True) if s.kind]
        rows.append(
            {
                "guarantee": g,
                "h": h,
                "p_false_alarm_site": p_fa,
                "expected_false_alarm_sites": healthy * p_fa,
                "p_within_4_worst": min(within) if within else None,
                "p_within_4_mean": float(np.mean(within)) if within else None,
                "delays": delays,
                "false_alarms": [m["site"] for m in measured if m["false_alarm"]],
                "sigma": sigma,
                "tau": tau,
                "batches": n,
            }
        )
    return rows


def guarantee_table(rows: list[dict], healthy: int) -> str:
    """The trade-off of ``ingest --guarantee`` (markdown)."""
    r0 = rows[0]
    lines = [
        f"The alarm's guarantee (`ingest --guarantee`), at this network's median σ "
        f"{r0['sigma']:.2f} and τ {r0['tau']:.2f} points: the model's chance that a healthy "
        f"site alarms within its {r0['batches']} charted batches, the false-alarm sites "
        f"it expects of the {healthy} healthy, the chance that a degrading site alarms "
        "within 4 batches of its loss reaching 3 % (the worst and the mean of the "
        "degrading sites' histories), and what the stored D gave charted at it:",
        "",
        "| guarantee | h | P(false alarm) a site | expected false-alarm sites "
        "| P(delay ≤ 4) worst / mean | measured delays | measured false alarms |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        worst, mean = r["p_within_4_worst"], r["p_within_4_mean"]
        cells = [f"{r['guarantee']:.0%}", f"{r['h']:.2f}", f"{r['p_false_alarm_site']:.3f}"]
        cells += [f"{r['expected_false_alarm_sites']:.2f}"]
        cells += ["–" if worst is None else f"{worst:.2f} / {mean:.2f}"]
        cells += [", ".join(_cell(d) for d in r["delays"]) or "–"]
        cells += [", ".join(r["false_alarms"]) or "none"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def truth_d1(paths) -> list[float]:
    return [json.loads((p / "truth.json").read_text()).get("d1_true") for p in paths]


def d_rows(store_dir: Path) -> dict:
    """path → (D1, D1 lo, D1 hi, D2) of a store."""
    q = (
        "SELECT b.path, a.d1_percent, a.d1_lo, a.d1_hi, a.d2_percent FROM batches b "
        "JOIN assessments a ON a.batch_id = b.id"
    )
    with sqlite3.connect(store_dir / "railopt.sqlite") as c:
        return {r[0]: r[1:] for r in c.execute(q)}


def speedup(paths: list[Path], out: Path) -> dict:
    """Wall time of one ingest of ``paths`` on 1 and on 2 local Dask workers."""
    times, rows = {}, {}
    load_before = os.getloadavg()[0]  # other jobs on the cores make this no measurement
    for n in (1, 2):
        store = out / f"speedup-{n}"
        shutil.rmtree(store, ignore_errors=True)
        t0 = time.perf_counter()
        res = ingest([str(p) for p in paths], store, dask=f"local:{n}")
        times[n] = time.perf_counter() - t0
        rows[n] = d_rows(store)
        print(f"  {len(res.ingested)} batches on {n} Dask worker(s): {times[n]:.0f} s", flush=True)
    return {
        "batches": len(paths),
        "seconds_1": times[1],
        "seconds_2": times[2],
        "speedup": times[1] / times[2],
        "same_numbers": rows[1] == rows[2],
        "load_before": load_before,
    }


def first_batches(paths: dict, sites, args) -> list[Path]:
    """The first ``--speedup-batches`` batches in week order (baselines first)."""
    order = [paths[s.id][w] for w in range(args.weeks) for s in sites]
    return order[: args.speedup_batches or 10]


def speedup_line(sp: dict) -> str:
    return (
        f"speed-up of 2 Dask workers over 1 on {sp['batches']} batches: {sp['speedup']:.2f} "
        f"({sp['seconds_1']:.0f} s → {sp['seconds_2']:.0f} s; load average before: "
        f"{sp['load_before']:.1f}); same D: {sp['same_numbers']}"
    )


def _cell(v, fmt="{}"):
    return "–" if v is None or (isinstance(v, float) and not np.isfinite(v)) else fmt.format(v)


def scores_table(sites: list[SiteSpec], scores: list[dict]) -> str:
    """The per-site table (markdown)."""
    lines = [
        "| site | degradation | onset | loss ≥ 3 % | alarm | delay | false alarm | median σ "
        "| τ | h | MC delay (median) | MC P(0 ≤ delay ≤ 4) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for sc, s in zip(scores, sites, strict=True):
        deg = "healthy" if s.kind is None else f"{s.kind} {s.size:g} %"
        deg += "/week" if s.kind == "gradual" else ""
        cells = [s.id, deg, _cell(sc["onset_week"]), _cell(sc["reach_3_week"])]
        cells += [_cell(sc["alarm_week"]), _cell(sc["delay_batches"])]
        cells += ["yes" if sc["false_alarm"] else "no"]
        cells += [_cell(float(np.median(sc["sd"])) if sc["sd"] else None, "{:.2f}")]
        cells += [_cell(sc.get("tau"), "{:.2f}"), _cell(sc.get("limit"), "{:.2f}")]
        cells += [_cell(sc.get("mc_delay_median"), "{:.1f}")]
        cells += [_cell(sc.get("mc_within_4"), "{:.2f}")]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


PAGE_INTRO = """\
Each site is a scenario of `problems/blind-test.toml` with its own seed (its own track
and vehicles) and span, recorded week by week (`--units`: a new unit every batch, a
fleet of N units per site, or `fleet:N`, one fleet of N named units for the whole
network, each site's batch of a week by one of them); the first `--baselines` weeks
are marked healthy, the degrading sites lose EI from an onset week on, sudden or
gradual. One `ingest` per week into one store, then each site's alarm against the
truth, as `railopt status` showed it week by week (each week charted with the batches
up to its end, the network's unit levels fitted again: `railopt/unit_levels.py`, which
takes a named unit's level out where it ran over three or more other sites): the delay
in batches from the week its loss reaches 3 % to the week the alarm was first raised,
and false alarms (healthy sites, or before onset). The MC columns are what the alarm
rule gives where D1 is the loss plus N(0, σ²) noise at the site's median σ, the part
of a batch's error its own (runs, unit), with the site's limit h, set for the shared
part τ (the baselines' error, the same in every later batch;
`railopt.monitor.detection_delays`). The rule and the store: `docs/network.md`.

"""


def write_page(path: Path, argv: list[str], seconds: float, table: str, notes: list[str]):
    """The measurement page: the command that regenerates it, the table, the notes."""
    import platform

    machine = f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"
    text = (
        f"# A network over time: measured\n\nMeasured {date.today().isoformat()} on {machine} "
        f"in {seconds:.0f} s.\nRegenerate: `python scripts/network_study.py {' '.join(argv)}`."
        f"\n\n{PAGE_INTRO}{table}\n\n" + "".join(f"- {n}\n" for n in notes)
    )
    path.write_text(text)


def in_control_z(sites, scores, baselines: int) -> list[list[float]]:
    """Per site, z of the charted batches taken before any loss (healthy sites, pre-onset
    weeks)."""
    out = []
    for s, sc in zip(sites, scores, strict=True):
        weeks = range(baselines, baselines + len(sc["z"]))
        out.append(
            [z for z, w in zip(sc["z"], weeks, strict=True) if s.kind is None or w < s.onset]
        )
    return out


def tau_ratio(scores) -> list[float]:
    """τ over the median σ of each site (the shared error in units of the independent)."""
    return [sc["tau"] / float(np.median(sc["sd"])) for sc in scores if sc["sd"]] or [np.nan]


def z_spread(per_site: list[list[float]]) -> tuple[float | None, float | None, int]:
    """The in-control z's sd within sites (about each site's mean: 1 if σ, the
    independent part, is right), the sd of the site means (about τ/σ, the shared part,
    where the histories are long), and the number of z."""
    within = [np.asarray(z) - np.mean(z) for z in per_site if len(z) >= 2]
    dof = sum(len(r) - 1 for r in within)
    sd_within = float(np.sqrt(sum(np.sum(r**2) for r in within) / dof)) if dof else None
    means = [float(np.mean(z)) for z in per_site if len(z) >= 2]
    sd_means = float(np.std(means, ddof=1)) if len(means) >= 2 else None
    return sd_within, sd_means, sum(len(z) for z in per_site)


def parse(argv):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--sites", type=int, default=4)
    ap.add_argument("--weeks", type=int, default=8)
    ap.add_argument("--runs", type=int, default=6, help="runs per batch")
    ap.add_argument("--baselines", type=int, default=2, help="healthy weeks marked as such")
    ap.add_argument("--degrading", type=int, help="degrading sites (default: half, at least 1)")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--guarantee", type=float, help="the store's alarm guarantee (ingest)")
    ap.add_argument("--units", default="per-batch",
                    help="each site's fleet: 'per-batch' (a new unit every batch) or its size N "
                         "(each batch by one of N units, so units recur); 'fleet:N': one "
                         "fleet of N units for the whole network, each week's batch of a "
                         "site by one of them")  # fmt: skip
    ap.add_argument("--score-only", action="store_true",
                    help="score the store OUT/store as it is (no ingest)")  # fmt: skip
    ap.add_argument("--dask", help="ingest on Dask (local, local:N, tcp://...)")
    ap.add_argument("--speedup-batches", type=int, default=0, help="0: no speed-up run")
    ap.add_argument("--speedup-only", action="store_true", help="simulate (cached), speed-up")
    ap.add_argument("--page", type=Path, help="write the measurement page (docs/network-study.md)")
    args = ap.parse_args(argv)
    if args.score_only and not (args.out / "summary.json").is_file():
        ap.error(f"--score-only: {args.out / 'summary.json'} is missing (run the study first)")
    n = args.units.removeprefix("fleet:")
    if args.units != "per-batch" and not (n.isdigit() and int(n) >= 1):
        ap.error(f"--units must be 'per-batch', N or fleet:N (N >= 1), got {args.units!r}")
    return args


def main(argv=None) -> int:
    args = parse(argv)
    n_deg = args.degrading if args.degrading is not None else max(1, args.sites // 2)
    sites = network(args.sites, args.weeks, args.baselines, n_deg, args.seed)
    t0 = time.perf_counter()
    out_b = args.out / "batches"
    paths = {
        s.id: simulate_site(
            s,
            args.weeks,
            args.runs,
            args.baselines,
            out_b,
            args.units,
            args.seed,
            reuse=args.score_only,
        )  # fmt: skip
        for s in sites
    }
    t_sim = time.perf_counter() - t0
    print(f"simulated {len(sites)} sites × {args.weeks} weeks × {args.runs} runs in {t_sim:.0f} s")
    if args.speedup_only:
        print(speedup_line(speedup(first_batches(paths, sites, args), args.out)))
        return 0
    store_dir = args.out / "store"
    before = {}
    if args.score_only:  # the store's own run: its simulation and ingest times
        before = json.loads((args.out / "summary.json").read_text())
        seconds, t_sim = before["ingest_seconds"], before["simulate_seconds"]
    else:
        shutil.rmtree(store_dir, ignore_errors=True)
        seconds = ingest_weeks(paths, args.weeks, store_dir, args.dask, args.guarantee)
    cores = min(os.cpu_count() or 1, args.sites)
    n_batches = len(sites) * args.weeks
    store = Store.open(store_dir)
    scores = score_all(sites, args.weeks, store)
    trade = guarantee_rows(sites, scores, args.weeks, args.baselines, store)
    store.close()
    table = scores_table(sites, scores)
    table += "\n\n" + guarantee_table(trade, sum(s.kind is None for s in sites))
    print("\n" + table)
    z_in = in_control_z(sites, scores, args.baselines)
    spread = z_spread(z_in)
    summary = {
        "args": {k: str(v) for k, v in vars(args).items()},
        "sites": [asdict(s) for s in sites],
        "scores": scores,
        "truth_d1": {s.id: truth_d1(paths[s.id]) for s in sites},
        "simulate_seconds": t_sim,
        "ingest_seconds": seconds,
        "batches": n_batches,
        "cores": cores,
        "batches_per_hour_per_core": n_batches / (sum(seconds) / 3600) / cores,
        "in_control_z_sd_within": spread[0],
        "in_control_z_sd_site_means": spread[1],
        "in_control_z_n": spread[2],
        "guarantees": trade,
    }
    notes = [
        f"ingest: {n_batches} batches in {sum(seconds):.0f} s on {cores} cores: "
        f"{summary['batches_per_hour_per_core']:.0f} batches per hour per core (simulation "
        f"{t_sim:.0f} s before it, not counted)"
    ]
    if summary["in_control_z_sd_within"] is not None:
        means = summary["in_control_z_sd_site_means"]
        notes.append(
            f"in-control charted batches (n = {summary['in_control_z_n']}): sd of z within "
            f"sites {summary['in_control_z_sd_within']:.2f} (1 if σ, the independent part, "
            "is right); sd of the sites' mean z "
            + ("–" if means is None else f"{means:.2f}")
            + f" (against the median τ/σ {np.median(tau_ratio(scores)):.2f}, the shared part)"
        )
    n_corr = sum(sc["corrected"] for sc in scores)
    n_chart = sum(len(sc["z"]) for sc in scores)
    notes.append(
        f"charted batches whose unit's level the network's other sites took out "
        f"(railopt/unit_levels.py): {n_corr} of {n_chart}"
    )
    false = [sc["site"] for sc in scores if sc["false_alarm"]]
    notes.append(f"false alarms: {', '.join(false) if false else 'none'}")
    if args.speedup_batches and args.score_only and "speedup" in before:
        summary["speedup"] = before["speedup"]  # measured with the run: a scoring is not one
        notes.append(speedup_line(summary["speedup"]))
    elif args.speedup_batches:
        summary["speedup"] = speedup(first_batches(paths, sites, args), args.out)
        notes.append(speedup_line(summary["speedup"]))
    for n in notes:
        print(n)
    if args.page:
        given = argv if argv is not None else sys.argv[1:]
        spent = time.perf_counter() - t0 + (t_sim + sum(seconds) if args.score_only else 0.0)
        # the page's command is the whole run's (a scoring alone gives the same page)
        write_page(args.page, [a for a in given if a != "--score-only"], spent, table, notes)
    (args.out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    print(f"wrote {args.out / 'summary.json'}; railopt status --store {store_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
