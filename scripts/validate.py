"""Regenerate the measurement pages of ``docs/`` from the samples and ``problems/``.

    python scripts/validate.py                      # every page (about an hour here)
    python scripts/validate.py --pages fleet        # the independent samples (~3 min)
    python scripts/validate.py --pages blind-test,fleet-culvert-6m

Pages:

- ``fleet``: D on the independent samples in ``tests/data`` (the two batches of
  ``short-culvert`` come from two units; those of ``sample-bridge`` from one, assessed as
  given and with that unit named), each global's fit against the truth, the
  sensitivities of the line to the vehicle, and D with each unit's true m_w or globals
  written into its batch.json (``docs/fleet.md``).
- one page per scenario of :data:`SCENARIOS` (``docs/<name>.md``): the blind test on it
  with the default configuration, the Table 5 analogue and the intervals' coverage, and
  where the bridge's static deflection differs from the deck's flexure (elastic
  bearings) D against both.
- ``solvers``: the calibration's solvers on scenario batches (``docs/solvers.md``): CPU
  time, iterations, objective and errors per method, and where the Newmark-constrained
  NLP spends its time (``scripts/compare_solvers.py``).
- ``solvers-all``: the Newmark-constrained NLP against the condensed problem on every
  scenario of ``problems/`` (``docs/solvers-all.md``): the same optimum, iterations, time.
- ``seeds``: the fleet-variety scenarios drawn again on other seeds, as recorded and with
  the true globals: bias against one draw's scatter (``docs/seeds.md``).
- ``noise``: the noisy short culverts without their noise and with fresh draws of it,
  true globals: whether noise biases D and the intervals hold it (``docs/noise.md``).
- ``coverage``: the intervals' coverage over every scenario page present
  (``docs/coverage.md``; read from the pages' JSON beside them).

Every page carries the date, the machine and the command that made it.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from datetime import date
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from railopt.assess import assess, assessment_json  # noqa: E402
from railopt.batch import read_batch  # noqa: E402
from railopt.blindtest import coverage, run_blind_test, score  # noqa: E402
from railopt.calibration import calibrate  # noqa: E402
from railopt.calibration.globals import GLOBAL_KEYS, UNIT_SD, calibrate_globals  # noqa: E402
from railopt.damage import METHOD_SD_LOG  # noqa: E402
from railopt.report import markdown_table  # noqa: E402
from railopt.simulate.config import load_scenario  # noqa: E402
from railopt.unit_match import SAME_UNIT_RMS, UNIT_KEYS, level_gap  # noqa: E402
from railopt.wheelsets import WHEELSET_MODEL_KAPPA, wheelset_evidence  # noqa: E402

DOCS = ROOT / "docs"
DATA = ROOT / "tests" / "data"
#: Scenario pages: name → problem file (blind test of the carriage, default configuration).
SCENARIOS = {
    "blind-test": "blind-test.toml",
    "blind-test-noisy": "blind-test-noisy.toml",
    "blind-test-alt": "blind-test-alt.toml",
    "fleet-deck-track": "fleet-deck-track.toml",
    "fleet-transition": "fleet-transition.toml",
    "fleet-bearings": "fleet-bearings.toml",
    "fleet-culvert-6m": "fleet-culvert-6m.toml",
    "fleet-culvert-6m-slow": "fleet-culvert-6m-slow.toml",
    "fleet-culvert-8m-noisy": "fleet-culvert-8m-noisy.toml",
    "fleet-deck-track-noisy": "fleet-deck-track-noisy.toml",
    "fleet-transition-noisy": "fleet-transition-noisy.toml",
    "fleet-bearings-noisy": "fleet-bearings-noisy.toml",
    "fleet-culvert-6m-noisy": "fleet-culvert-6m-noisy.toml",
    "fleet-units-unnamed": "fleet-units-unnamed.toml",
    "fleet-few-runs": "fleet-few-runs.toml",
}


FLEET_INTRO = """\
Each batch is recorded by one unit of a fleet; its globals are a few per cent from the
class reference in `batch.json` and from another unit's. What the records can fix:

- the two axles of a bogie roll over one rail and every run of a batch over one track,
  so the off-bridge APs fix the vehicle's *ratios* (body frequency k_s / m_v, the bogie's
  k_p / m_b, damping ratios, the pitch inertias) to a per cent or two
  (`railopt/calibration/globals.py` fits them per unit, jointly with each run's m_v, I_v
  and speed);
- they cannot fix the *level*: scaling every mass, stiffness and damping by one factor
  leaves the bogie accelerations unchanged, while the static axle loads, which turn the
  deck's deflection into a line, scale with it. The level rests on the priors alone (the
  reference globals, each with sd `UNIT_SD`, and the site means of m_v, I_v): about
  1.5-2 % per batch;
- the wheelset mass m_w enters only the loads: nothing the bogies measure shows it.

So D of a batch against a baseline from another unit carries an unknown ratio of load
levels. `railopt/vehicle_uncertainty.py` propagates each batch's posterior covariance
(the fit's Gauss-Newton covariance, m_w from its prior) through the line's sensitivities
into the interval; batches that name one unit (`vehicle.unit_id`) share its fit, and the
shared part cancels.

The within-bogie refinement (`railopt/refine.py`) then pins the ratios the fit leaves: off
the bridge a bogie's two axles pass one point at two times, so their APs may differ only
by the track's compliance times their dynamic loads. It compares them in the vehicle's
band (twice its highest natural frequency at each run's speed), and it is the update of
the fit's posterior, the data weighed by the independent rows of their residual; where
sensor noise hides the compliance the update is weak, and the interval takes the line's
own sensitivities to what it leaves (`docs/coverage.md`). The half-car with the
carriage's masses stands for the carriage's bogie and takes the carriage's refined ratios
too, unless its batches share a unit's joint fit.

Batches that name no unit may still be one unit's: then the level errors of their fits
are the whole difference of their fitted globals, one factor for every property, while
two units differ property by property. `railopt/unit_match.py` takes a batch and its
baselines as one unit when that difference, less its mean, is at most `SAME_UNIT_RMS`
RMS (the table "One unit, unnamed" below is where that threshold comes from), puts them
at one load level and keeps only what is left of the difference in the interval. A
half-car analysis goes further and gives them a named unit's joint fit of the globals (a
second pass of `railopt.assess.assess`): its own model error follows the vehicle's
ratios, which then cancel between them as well (the carriage's are pinned by the
refinement; on `fleet-units-unnamed` the joint fit took the carriage's largest error from
0.61 to 0.94 points and its intervals from 1.4 to 4.3 points wide).

"""


def header(title: str, command: str, seconds: float) -> str:
    machine = f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"
    return (
        f"# {title}\n\nMeasured {date.today().isoformat()} on {machine} in {seconds:.0f} s.\n"
        f"Regenerate: `{command}`.\n\n"
    )


def _truth(path: Path) -> dict:
    return json.loads((path / "truth.json").read_text())


def _sample_rows(pairs, label, sens, props=None, **options):
    """The page's rows of D for the batch pairs (``props``, if given, receives each batch's
    analysed properties by path; ``options`` go to :func:`railopt.assess.assess`)."""
    rows = []
    result = assess(pairs, workers=2, **options)
    if props is not None:
        props.update({b.path: b.analysis.properties for b in result.batches if b.analysis})
        for b in result.batches:
            vu = getattr(b.analysis.influence, "vehicle", None) if b.analysis else None
            WHEELSET_EVIDENCE[b.path] = getattr(vu, "wheelset", None)
    for b in assessment_json(result)["batches"]:
        if b.get("vehicle"):
            sens.append((f"{label}: {Path(b['path']).name}", b["vehicle"]))
        t = _truth(Path(b["path"]))
        if b.get("healthy"):
            continue
        rows.append(
            [
                label,
                Path(b["path"]).name,
                t["d1_true"],
                b["D1_percent"],
                _ci(b["D1_ci95"]),
                t["d2_true"],
                b["D2_percent"],
                _ci(b["D2_ci95"]),
                b["vehicle_sd_percent"][0],
            ]
        )
    return rows


def _ci(ci):
    return "—" if ci is None else f"[{ci[0]:.2f}, {ci[1]:.2f}]"


def _edited(folder: Path, tmp: Path, tag: str, edit) -> Path:
    """A copy of a batch folder under ``tmp/tag`` whose batch.json ``edit(meta, truth)``
    changed in place (the sample itself untouched)."""
    import shutil

    dst = tmp / tag / folder.parent.name / folder.name
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(folder, dst)
    meta = json.loads((dst / "batch.json").read_text())
    edit(meta, _truth(folder))
    (dst / "batch.json").write_text(json.dumps(meta))
    return dst


def _named(folder: Path, unit: str, tmp: Path) -> Path:
    """A copy of a batch folder whose batch.json names its unit."""
    return _edited(folder, tmp, "named", lambda meta, _: meta["vehicle"].update(unit_id=unit))


def _true_globals(meta: dict, truth: dict, keys=None) -> None:
    """Write a batch's true globals (``keys`` of them; all: None) over its reference."""
    glob = meta["vehicle"]["global"]
    glob.update({k: v for k, v in truth["global_actual"].items() if k in (keys or glob)})


#: What the section on one number per unit writes into each batch.json from its truth
#: (``edit(meta, truth)``), and the options it assesses the copies with.
KNOWN_CASES = (
    ("as recorded (the reference globals)", lambda meta, truth: None, {}),
    ("each unit's true m_w", lambda meta, truth: _true_globals(meta, truth, ("m_w",)), {}),
    ("each unit's true globals, taken as exact", _true_globals, {"globals_mode": "off"}),
)

KNOWN_TEXT = """
## What one number per unit would give

No bogie record shows the wheelset mass m_w, and scaling every mass, stiffness and damping
of the vehicle by one factor leaves its records unchanged (above), so a batch assessed
against baselines of another unit carries the two units' load-level difference, and its
interval the prior's. The same sample batches with what their truth knows of each unit
written into its batch.json (`vehicle.global`), the default configuration otherwise
(the last row with `--globals off`: the written globals taken as exact, their interval
the runs' and the method's alone). FORMAT.md has no field for a unit's own measured
masses or axle loads; these rows show what one would give.

"""


def _known_rows(tmp: Path) -> list:
    """D on the samples with each unit's true m_w, or all its globals, in its batch.json."""
    rows = []
    for site in ("short-culvert", "sample-bridge"):
        for i, (case, edit, options) in enumerate(KNOWN_CASES):
            tag = f"known-{i}"
            paths = [_edited(DATA / site / b, tmp, tag, edit) for b in ("healthy", "later")]
            pairs = [(str(p), read_batch(p)) for p in paths]
            for r in _sample_rows(pairs, site, [], **options):
                rows.append([site, case, *r[2:8]])
    return rows


def _globals_rows():
    rows = []
    for site in ("short-culvert", "sample-bridge"):
        for name in ("healthy", "later"):
            path = DATA / site / name
            batch = read_batch(path)
            props, info = calibrate_globals(batch, calibrate(batch).properties)
            true = _truth(path)["global_actual"]
            ref = batch.vehicle.global_
            for k in GLOBAL_KEYS:
                rows.append(
                    [
                        f"{site}/{name}",
                        k,
                        100 * (true[k] / ref[k] - 1),
                        100 * (info["ratio"].get(k, 1.0) - 1),
                        100 * info["posterior_sd_log"].get(k, UNIT_SD),
                    ]
                )
    return rows


OFFBRIDGE_TEXT = """

## Wheelsets from the track

Off the bridge the two axles of a bogie pass the same rail, so what is left of their AP
difference is the track's compliance c times their dynamic-load difference, and the track
is the same for every batch on it. The within-bogie refinement frees the primary
stiffness, whose compliance is in series with the track's: the flat part of the fit goes
to k_p, and what only c explains is the wheelsets' inertia part of the loads, −m_w r̈,
whose true size is c m_w,true where the analysis writes c m_w. So the refined c reads the
track's times m_w,true / m_w. On short-culvert the later unit's wheelsets are
{mw_pct:.0f} % heavier than the healthy one's and its c is {c_pct:.0f} % higher (the
table); the controlled experiment and the spread over the scenarios are on
`docs/coverage.md`, "Wheelsets from the track". The inertia is a small part of the loads,
so the evidence is weak where it is smallest (a slow train): each batch's ln c is given
the sd `WHEELSET_MODEL_KAPPA / √s`, s its inertia share (`railopt.wheelsets`;
assessment.json's `wheelsets`). Only the difference is measured; the wheelsets' common
level stays the prior's, which D does not see. sample-bridge's two batches, one unit's,
differ by 7 %: their units are matched, so it is not used there, but it is in the spread.
Where batch.json gives each unit's own m_w, those are taken as known.

"""


def _sensitivity_rows(sens):
    """Per batch and property: the line's sensitivity, the posterior sd (%), their product."""
    rows = []
    for label, v in sens:
        for k, g in v["sensitivity"]["mid"].items():
            sd = v["sd_percent"][k]
            rows.append([label, k, g, v["sensitivity"]["area"][k], sd, abs(g) * sd])
    return rows


#: Wheelset evidence of the samples' batches as the fleet page assessed them, by path.
WHEELSET_EVIDENCE: dict = {}


def _culvert_ratios(records) -> dict:
    """short-culvert's later batch against its healthy one: m_w and c, % higher."""
    (h, d) = [r for r in records if r and r[0] == "short-culvert"]
    return {"mw_pct": 100 * np.expm1(d[2] - h[2]), "c_pct": 100 * np.expm1(d[1] - h[1])}


def _record(track: str, ev, m_w_true: float, m_w: float) -> list:
    """A batch's wheelset record: its track, ln c, ln(m_w,true / m_w), the jackknife
    variance of ln c and its inertia share (railopt.wheelsets)."""
    return [track, float(np.log(ev.compliance())), float(np.log(m_w_true / m_w)),
            ev.log_variance(), ev.inertia_share()]  # fmt: skip


def _wheelset_record(path: Path, props) -> list | None:
    """A sample batch's record for :func:`wheelset_spread` (None without evidence)."""
    ev = WHEELSET_EVIDENCE.get(str(path))
    if ev is None:
        return None
    m_w_true = _truth(path)["global_actual"]["m_w"]
    return _record(path.parent.name, ev, m_w_true, props.global_["m_w"])


def _wheelset_row(path: Path, props) -> list:
    """A sample batch's off-bridge compliance against its true and analysed m_w."""
    truth = _truth(path)
    ev = WHEELSET_EVIDENCE.get(str(path))
    m_w, m_t = props.global_["m_w"], truth["global_actual"]["m_w"]
    if ev is None:
        return [f"{path.parent.name}/{path.name}", f"{m_t:.0f}", f"{m_w:.0f}", "—", "—", "—"]
    c = ev.compliance()
    return [f"{path.parent.name}/{path.name}", f"{m_t:.0f}", f"{m_w:.0f}", f"{c:.4g}",
            f"{c * m_w / m_t:.4g}", ev.r2()]  # fmt: skip


def page_fleet(out: Path) -> None:
    t0 = time.perf_counter()
    tmp = ROOT / "out" / "validate"
    tmp.mkdir(parents=True, exist_ok=True)
    rows, sens, analysed = [], [], {}
    for site, label in (("short-culvert", "two units"), ("sample-bridge", "one unit, unnamed")):
        pairs = [(str(DATA / site / b), read_batch(DATA / site / b)) for b in ("healthy", "later")]
        rows += _sample_rows(pairs, f"{site} ({label})", sens, analysed)
    named = [_named(DATA / "sample-bridge" / b, "unit-7", tmp) for b in ("healthy", "later")]
    pairs = [(str(p), read_batch(p)) for p in named]
    rows += _sample_rows(pairs, "sample-bridge (unit named)", sens)
    head = ["sample", "batch", "d1_true", "D1", "D1 95 %", "d2_true", "D2", "D2 95 %",
            "vehicle sd %"]  # fmt: skip
    g_rows = _globals_rows()
    spread = np.sqrt(np.mean([(r[2] / 100) ** 2 for r in g_rows if r[1] not in ("L_b", "L_v")]))
    known, tol = _known_rows(tmp), _tol_rows()
    sites = ("short-culvert", "sample-bridge")
    folders = [DATA / s / b for s in sites for b in ("healthy", "later")]
    offbridge = [_wheelset_row(f, analysed[str(f)]) for f in folders]
    records = [_wheelset_record(f, analysed[str(f)]) for f in folders]
    (out / "fleet.json").write_text(json.dumps({"wheelsets": [r for r in records if r]}))
    text = header("A fleet: batches from several units", "python scripts/validate.py --pages fleet",
                  time.perf_counter() - t0)  # fmt: skip
    text += (
        FLEET_INTRO + "## D on the independent samples\n\n"
        "Carriage, default configuration. 'vehicle sd' is the sd of ln(1 − D), in %, that "
        "the vehicles' uncertainty adds to the interval.\n\n"
        + markdown_table(head, rows)
        + "\n\n## Each batch's globals fitted on its own off-bridge records\n\n"
        "True and fitted deviation from the reference, and the fit's posterior sd (%). "
        "m_w is not in the fit (no bogie signal carries it): it stays at the reference "
        "with the prior's sd.\n\n"
        + markdown_table(["batch", "global", "true %", "fitted %", "posterior sd %"], g_rows)
        + f"\n\nRMS deviation of the samples' units from the reference over every global: "
        f"{100 * spread:.1f} % (`UNIT_SD` = {100 * UNIT_SD:.1f} %, the prior of the fit).\n"
        "\n## How each property moves the line\n\n"
        "The interval's model: the line scales as 1 / P, P the mean static axle load "
        "(m_v / 4 + m_b / 2 + m_w), so ∂ ln(line) / ∂ ln(property) is minus the property's "
        "share of P; beside it the property's posterior sd (%) and their product (% of the "
        "line). Along the uniform scaling of the vehicle the line's own finite differences "
        "give the same (tests/test_fleet.py); the blind-test pages show D's errors following "
        "the batches' load levels. It holds for batches whose within-bogie refinement was "
        "applied (these samples'); the others take the line's own sensitivities "
        "(`docs/coverage.md`, 'Ratios not pinned').\n\n"
        + markdown_table(
            ["batch", "property", "∂ mid", "∂ area", "sd %", "|∂ mid| sd"], _sensitivity_rows(sens)
        )  # fmt: skip
        + ONE_UNIT_TEXT
        + markdown_table(
            [
                "batch",
                "against",
                "same unit (truth)",
                "level gap %",
                "rest RMS %",
                "taken as one unit",
            ],
            _one_unit_rows(analysed),
        )  # fmt: skip
        + OFFBRIDGE_TEXT.format(**_culvert_ratios(records))
        + markdown_table(
            ["batch", "m_w true", "m_w analysed", "c (m/N)", "c m_w / m_w,true", "R²"],
            offbridge,
        )  # fmt: skip
        + KNOWN_TEXT
        + markdown_table(
            ["sample", "batch.json holds", "d1_true", "D1", "D1 95 %", "d2_true", "D2", "D2 95 %"],
            known,
        )  # fmt: skip
        + TOLERANCE_TEXT
        + markdown_table(["sample", "tolerance", "CPU s (both batches)", "D1", "D2"], tol)
        + "\n"
    )
    (out / "fleet.md").write_text(text)


TOLERANCE_TEXT = """

## Tolerance of the fits

The globals' fit and the within-bogie refinement stop when a step changes the cost,
the properties or the gradient by less than `railopt.calibration.globals.FIT_TOL` (also
the refinement's); scipy's default is 1e-8. D of each sample's later batch against its
healthy one, and the CPU time of the two batches' analyses (one process):

"""


def _tol_rows() -> list:
    """D and CPU time of each sample's analyses at FIT_TOL and at scipy's 1e-8."""
    from railopt import refine
    from railopt.calibration import globals as g
    from railopt.ingest import analyse, compare

    rows, default = [], g.FIT_TOL
    for site in ("short-culvert", "sample-bridge"):
        for tol in (default, 1e-8):
            g.FIT_TOL = refine.FIT_TOL = tol
            t0 = time.process_time()
            h, d = (
                analyse(str(DATA / site / b), read_batch(DATA / site / b), "carriage", "ipopt")
                for b in ("healthy", "later")
            )
            seconds = time.process_time() - t0
            dmg = compare(d, [h])
            rows.append([site, f"{tol:g}", f"{seconds:.1f}", f"{dmg.D1_percent:.3f}",
                         f"{dmg.D2_percent:.3f}"])  # fmt: skip
    g.FIT_TOL = refine.FIT_TOL = default
    return rows


ONE_UNIT_TEXT = f"""

## One unit, unnamed

Every pair of the sample batches: the mean (level gap) and the RMS of the rest of the
difference of their fitted ln-globals ({", ".join(UNIT_KEYS)}), against
`SAME_UNIT_RMS` = {100 * SAME_UNIT_RMS:.1f} %. The units are the truth's
(`global_actual`).

"""


def _one_unit_rows(analysed: dict) -> list:
    """Level gap and rest of every pair of analysed sample batches."""
    import itertools

    rows = []
    for a, b in itertools.combinations(sorted(analysed), 2):
        la, lb = ({k: float(np.log(analysed[p].global_[k])) for k in UNIT_KEYS} for p in (a, b))
        u, rho = level_gap(la, lb)
        ga, gb = (_truth(Path(p))["global_actual"] for p in (a, b))
        name = lambda p: f"{Path(p).parent.name}/{Path(p).name}"  # noqa: E731
        rows.append([name(a), name(b), "yes" if ga == gb else "no", 100 * u, 100 * rho,
                     "yes" if rho <= SAME_UNIT_RMS else "no"])  # fmt: skip
    return rows


#: Pages that also show the half-car with the carriage calibration's masses (make run's
#: blind test, where its 2-point target is set), as recorded and with the true globals.
HALFCAR_PAGES = ("blind-test",)

HALFCAR_TEXT = """

## The half-car with the carriage's masses

The same batches assessed with the half-car (one bogie) and the runs' body masses of the
carriage's calibration (`make run`'s third analysis), as recorded and with each batch's
true globals taken as exact (as in the section above): the largest error (points), the
RMS error and the intervals holding the truth:

"""


def halfcar_section(name: str, recorded: list) -> str:
    """The half-car with the carriage's masses on a scenario: recorded and known globals
    ("" where the page has none)."""
    if not recorded:
        return ""
    known = known_scores(ROOT / "out" / "validate" / name, "halfcar", "calibrated")
    rows = []
    for label, scores in (("as recorded", recorded), ("true globals", known)):
        e = _errors(scores)
        held, n, _ = coverage(scores)
        rows.append([label, float(np.abs(e).max()), float(np.sqrt(np.mean(e**2))), f"{held}/{n}"])
    return HALFCAR_TEXT + markdown_table(["globals", "largest error", "RMS", "held"], rows)


def page_scenario(out: Path, name: str) -> None:
    t0 = time.perf_counter()
    problem = ROOT / "problems" / SCENARIOS[name]
    results = {}
    halfcar = name in HALFCAR_PAGES
    scores, text = run_blind_test(
        ROOT / "out" / "validate" / name,
        problem=problem,
        models=("carriage", "halfcar-calibrated-masses") if halfcar else ("carriage",),
        on_result=lambda model, res: results.setdefault(model, res),
    )
    halfcar_text = halfcar_section(name, [s for s in scores if s.model != "carriage"])
    scores = [s for s in scores if s.model == "carriage"]
    held, n, width = coverage(scores)
    body = header(f"Blind test: {name}", f"python scripts/validate.py --pages {name}",
                  time.perf_counter() - t0)  # fmt: skip
    models = "carriage and the half-car with its masses" if halfcar else "carriage"
    body += f"Scenario `problems/{SCENARIOS[name]}`, {models}, default configuration.\n\n"
    levels, left = load_level_section(results["carriage"])
    known, known_stats = known_globals_section(name)
    text += "\n\n" + levels + bridge_truth_section(name, scores) + known + halfcar_text
    figure(scores, out / f"{name}.png", name)
    body += f"![D against the truth](./{name}.png)\n\n"
    (out / f"{name}.md").write_text(body + text + "\n")
    errs = [abs(x) for s in scores for x in (s.err1, s.err2) if x is not None]
    (out / f"{name}.json").write_text(
        json.dumps(
            {
                "held": held,
                "n": n,
                "median_width": width,
                "max_error": max(errs) if errs else None,
                "left_rms": left,
                "noise": load_scenario(problem)["noise"]["relative_rms"],
                "wheelsets": wheelset_records(results["carriage"]),
                **known_stats,
            }
        )  # fmt: skip
    )


def wheelset_records(result) -> list:
    """Per batch with wheelset evidence (railopt.wheelsets): its track (site and profile),
    ln c of its off-bridge compliance, ln(m_w,true / m_w) of its analysis, and the
    jackknife variance of ln c."""
    out = []
    for b in result.batches:
        vu = getattr(b.analysis.influence, "vehicle", None) if b.analysis else None
        ev = getattr(vu, "wheelset", None)
        if ev is None:
            continue
        t = _truth(Path(b.path))
        m_w = b.analysis.properties.global_["m_w"]
        out.append(_record(f"{b.site_id}/{t['profile_id']}", ev, t["global_actual"]["m_w"], m_w))
    return out


def _by_track(records) -> dict:
    """Wheelset records grouped by track: ``(ln c − ln(m_w,true / m_w), jackknife
    variance, inertia share)`` of each batch."""
    by_track: dict = {}
    for track, lc, lm, var, share in records:
        by_track.setdefault(track, []).append((lc - lm, var, share))
    return by_track


def wheelset_kappa(records) -> tuple[float, int]:
    """REML estimate of ``κ`` in ``ln c − ln(m_w,true / m_w) = γ_track + ε``, ``Var ε =
    jackknife + κ² / s`` (s the batch's inertia share; railopt.wheelsets), over the
    tracks with two batches or more, and the batches used."""
    from scipy.optimize import minimize_scalar

    groups = [np.array(rows) for rows in _by_track(records).values() if len(rows) > 1]
    if not groups:
        return float("nan"), 0

    def nll(kappa):
        total = 0.0
        for e, jack, share in (g.T for g in groups):
            v = jack + kappa**2 / share
            w = 1 / v
            gamma = w @ e / w.sum()  # the track's level, profiled (REML: + its log-det)
            total += 0.5 * (np.sum(np.log(v) + (e - gamma) ** 2 / v) + np.log(w.sum()))
        return total

    fit = minimize_scalar(nll, bounds=(1e-6, 0.1), method="bounded")
    return float(fit.x), int(sum(len(g) for g in groups))


def wheelset_spread(records) -> tuple[float, int]:
    """Sd of ``ln c − ln(m_w,true / m_w)`` within each track, pooled over the tracks, less
    the runs' jackknife share (one sd for every batch, whatever its inertia share)."""
    by_track = _by_track(records)
    ss = dof = jack = 0.0
    for rows in by_track.values():
        if len(rows) < 2:
            continue
        r = np.array([x for x, *_ in rows])
        ss, dof = ss + float(np.sum((r - r.mean()) ** 2)), dof + len(r) - 1
        jack += float(np.sum([v for _, v, _ in rows])) * (len(r) - 1) / len(r)
    if dof == 0:
        return float("nan"), 0
    return float(np.sqrt(max(ss - jack, 0.0) / dof)), int(dof + len(by_track))


KNOWN_GLOBALS_TEXT = """

## With each batch's true globals

The same batches with each one's true globals (its truth's `global_actual`) written into
its batch.json and taken as exact (`--globals off`; the runs' body masses still
calibrated): what the errors keep once the units' globals are known, and whether the
intervals then left (the runs' and the method's floor) hold the truth (points):

"""


#: Indicators whose interval with the true globals is wider than this (points) already
#: say that their data cannot pin them; the method's floor is measured on the others.
FLOOR_MAX_WIDTH = 5.0


def known_scores(src: Path, model: str = "carriage", halfcar_masses: str = "site-mean") -> list:
    """Blind-test scores of the batches simulated under ``src/batches`` with each batch's
    true globals written into a copy of its batch.json (``src/known-globals``) and taken
    as exact (``--globals off``; the runs' body masses still calibrated)."""
    folders = sorted(p for p in (src / "batches").iterdir() if (p / "batch.json").exists())
    copies = [_edited(f, src, "known-globals", _true_globals) for f in folders]
    result = assess(
        [(str(p), read_batch(p)) for p in copies],
        model=model,
        halfcar_masses=halfcar_masses,
        workers=2,
        globals_mode="off",
    )
    return [s for s in score(result, model) if s.damage_percent > 0 and s.D1 is not None]


def _errors(scores) -> np.ndarray:
    """D1 and D2 errors (points) of the damaged batches among ``scores``."""
    return np.array([x for s in scores if s.damage_percent > 0 for x in (s.err1, s.err2)])


def _known_stats(scores) -> dict:
    errors = _errors(scores)
    held, n, _ = coverage(scores)
    logs = [
        np.log((1 - d / 100) / (1 - true / 100))
        for s in scores
        for d, ci, true in ((s.D1, s.D1_ci95, s.d1_true), (s.D2, s.D2_ci95, s.d2_true))
        if ci is not None and ci[1] - ci[0] <= FLOOR_MAX_WIDTH
    ]
    return {
        "known_max_error": float(np.abs(errors).max()) if errors.size else None,
        "known_held": int(held),
        "known_n": n,
        "known_rms_log": float(np.sqrt(np.mean(np.square(logs)))) if logs else None,
    }


def known_globals_section(name: str) -> tuple[str, dict]:
    """D of a scenario's batches with their true globals taken as exact: the page's
    section and its figures for the scenario's JSON."""
    scores = known_scores(ROOT / "out" / "validate" / name)
    rows = [
        [s.batch, s.d1_true, s.D1, _ci(s.D1_ci95), s.err1, s.d2_true, s.D2, _ci(s.D2_ci95), s.err2]
        for s in scores
    ]
    head = ["batch", "d1_true", "D1", "D1 95 %", "D1 err", "d2_true", "D2", "D2 95 %", "D2 err"]
    return KNOWN_GLOBALS_TEXT + markdown_table(head, rows), _known_stats(scores)


BRIDGE_TRUTH_TEXT = """

## Against the bridge's static deflection

`d1_true` / `d2_true` are on the deck's flexure: its deflection less the straight line
between its support displacements, which elastic bearings add and EI does not change.
`d1_bridge_true` / `d2_bridge_true` are Eq 24 on the deck with its bearings (the bridge's
static deflection), lower by the bearings' share of the line. Which of the two D follows
shows once the load levels are known (the next section: the flexure's); here D against
the bridge's deflection (points):

"""


def bridge_truth_section(name: str, scores) -> str:
    """D against both truths of the batches whose two differ (elastic bearings), or ""."""
    rows = []
    for s in scores:
        t = _truth(ROOT / "out" / "validate" / name / "batches" / s.batch)
        if s.D1 is None or "d1_bridge_true" not in t:
            continue
        gaps = (t["d1_bridge_true"] - t["d1_true"], t["d2_bridge_true"] - t["d2_true"])
        if max(map(abs, gaps)) < 0.01:
            continue
        b1, b2 = t["d1_bridge_true"], t["d2_bridge_true"]
        rows.append([s.batch, t["d1_true"], b1, s.D1, s.D1 - b1, t["d2_true"], b2, s.D2, s.D2 - b2])
    head = ["batch", "d1_true", "d1_bridge_true", "D1", "D1 − bridge", "d2_true",
            "d2_bridge_true", "D2", "D2 − bridge"]  # fmt: skip
    return BRIDGE_TRUTH_TEXT + markdown_table(head, rows) if rows else ""


def load_level(props, truth: dict, wheel_percent: float = 0.0) -> float:
    """The batch's estimated mean static axle load over the true one (m_v/4 + m_b/2 + m_w),
    its wheelsets moved by ``wheel_percent`` (their measurement, railopt.wheelsets)."""
    g, ga = props.global_, truth["global_actual"]
    m_v = np.mean([r.local["m_v"] for r in props.runs])
    m_t = np.mean([r["m_v"] for r in truth["runs"]])
    m_w = g["m_w"] * (1 + wheel_percent / 100)
    return float((m_v / 4 + g["m_b"] / 2 + m_w) / (m_t / 4 + ga["m_b"] / 2 + ga["m_w"]))


def load_level_section(result) -> tuple[str, float]:
    """How much of each D error the batch's and its baseline's load levels explain:
    ``D_pred = 1 − (1 − D_true) r_d / r_h`` with r the estimated / true axle load; the
    text and the RMS of what is left (points)."""
    ok = [b for b in result.batches if b.analysis is not None]
    props = {x.path: x.analysis.properties for x in ok}
    rows, err, pred = [], [], []
    for b in ok:
        if b.damage is None or b.healthy:
            continue
        t = _truth(Path(b.path))
        base = [h.path for h in ok if h.site_id == b.site_id and h.healthy]
        same = [h for h in base if _truth(Path(h))["profile_id"] == t["profile_id"]] or base
        # The levels D was read at: the wheelsets as measured against the baselines'.
        w = b.damage.wheelsets if b.damage.wheelsets and b.damage.wheelsets["applied"] else None
        w_d, w_h = (w["batch_percent"], float(np.mean(w["baselines_percent"]))) if w else (0, 0)
        r_d = load_level(props[b.path], t, w_d)
        r_h = float(np.mean([load_level(props[h], _truth(Path(h)), w_h) for h in same]))
        one_unit = b.damage.one_unit_rms_percent is not None  # the levels were matched
        for k, tk in (("D1_percent", "d1_true"), ("D2_percent", "d2_true")):
            d = getattr(b.damage, k)
            p = t[tk] if one_unit else 100 * (1 - (1 - t[tk] / 100) * r_d / r_h)
            err.append(d - t[tk])
            pred.append(p - t[tk])
        rows.append([Path(b.path).name, 100 * (r_d - 1), 100 * (r_h - 1), err[-2], pred[-2]])
    err, pred = np.array(err), np.array(pred)
    res = err - pred
    one = [b for b in ok if b.damage is not None and not b.healthy
           and b.damage.one_unit_rms_percent is not None]  # fmt: skip
    n_dam = sum(1 for b in ok if b.damage is not None and not b.healthy)
    corr = f" (correlation {np.corrcoef(err, pred)[0, 1]:.2f})" if np.ptp(pred) > 0 else ""
    return (
        "## What the errors are made of\n\n"
        "Each batch's estimated mean static axle load against the truth (r − 1, %; its "
        "wheelsets as measured against its baseline's, `railopt.wheelsets`), its "
        "baseline's, the D1 error and the error those load levels alone predict, "
        "D_pred = 1 − (1 − D_true) r_d / r_h (D_true where the batch and its baseline were "
        "taken as one unit and put at one level):\n\n"
        + markdown_table(["batch", "load level %", "baseline's %", "D1 error", "predicted"], rows)
        + f"\n\nOver D1 and D2: RMS error {np.sqrt(np.mean(err**2)):.2f} points, of which "
        f"the load levels predict {np.sqrt(np.mean(pred**2)):.2f}{corr}; what is left: "
        f"{np.sqrt(np.mean(res**2)):.2f}.\n"
        f"\nDamaged batches taken as one unit with their baselines (`railopt/unit_match.py`): "
        f"{len(one)} of {n_dam}.\n"
    ), float(np.sqrt(np.mean(res**2)))


def figure(scores, path: Path, title: str) -> None:
    """D1 and D2 against the truth with their 95 % intervals (one point per batch)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 4), sharey=True)
    for ax, (label, true, est, ci) in zip(
        axes,
        (("D1", "d1_true", "D1", "D1_ci95"), ("D2", "d2_true", "D2", "D2_ci95")),
        strict=True,
    ):
        pts = [(getattr(s, true), getattr(s, est), getattr(s, ci)) for s in scores]
        pts = [p for p in pts if p[1] is not None and p[2] is not None]
        t = np.array([p[0] for p in pts])
        e = np.array([p[1] for p in pts])
        lo = e - np.array([p[2][0] for p in pts])
        hi = np.array([p[2][1] for p in pts]) - e
        ax.errorbar(t, e, yerr=[lo, hi], fmt="o", ms=4, capsize=2)
        lim = [min(-1.0, t.min() - 2), t.max() + 3]
        ax.plot(lim, lim, "k--", lw=0.8)
        ax.set_xlabel(f"true {label} (%)")
        ax.set_title(f"{title}: {label}")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("estimate with 95 % interval (%)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


#: Scenarios measured again on other seeds (track, units, runs and noise drawn afresh;
#: offset 0 is the scenario's own page): whether what one page shows is the method's
#: bias or one draw's scatter.
SEED_SCENARIOS = (
    "fleet-deck-track",
    "fleet-transition",
    "fleet-bearings",
    "fleet-culvert-6m",
    "fleet-culvert-6m-slow",
    "fleet-culvert-8m-noisy",
)
SEED_OFFSETS = (0, 1, 2, 3)

SEEDS_TEXT = """
Each fleet-variety scenario drawn again on other seeds (the scenario's seed plus
the offset: its track, units, runs and noise afresh; offset 0 is its own page) and
assessed twice, as recorded (the default configuration) and with each batch's true
globals taken as exact (`--globals off`). A scenario page shows one draw; over the
draws, the mean error is what the method keeps (its bias) and the sd what one draw
adds. Errors of D1 and D2 (points) over every damaged indicator of every draw:

"""


SEEDS_KAPPA_TEXT = """
## The wheelsets' evidence over the draws

Each draw's units are new, so its batches test the wheelset model of `railopt.wheelsets`
(ln c − ln(m_w,true / m_w) equal on one track, to κ / √s) out of the sample its κ was
first fitted on (the scenario pages, offset 0). REML over every draw's tracks with two
batches or more: κ = {kappa:.2f} × 10⁻³ ({n} batches on {tracks} tracks), against
`WHEELSET_MODEL_KAPPA` = {model:.1f} × 10⁻³ in the code. Units whose other globals stand
far from the reference (one draw's bogie frame 11 % light, its primary stiffness 7 % soft)
move the refined compliance by more than their wheelsets do, which the model cannot tell
from a wheelset mass; the constant is therefore set from these draws, the widest sample.
"""


def _seed_scores(name: str, k: int) -> tuple[list, list, list]:
    """Default and known-globals scores of scenario ``name`` on its seed plus ``k``, and
    the wheelset records of its default assessment (:func:`wheelset_records`; each
    draw's tracks its own)."""
    problem = ROOT / "problems" / SCENARIOS[name]
    src = ROOT / "out" / "validate" / (name if k == 0 else f"seeds/{name}-{k}")
    seed = None if k == 0 else int(load_scenario(problem)["scenario"]["seed"]) + k
    results = {}
    keep = lambda model, res: results.setdefault(model, res)  # noqa: E731
    scores, _ = run_blind_test(src, seed=seed, problem=problem, models=("carriage",),
                               on_result=keep)  # fmt: skip
    records = [[f"{r[0]}#{k}", *r[1:]] for r in wheelset_records(results["carriage"])]
    damaged = [s for s in scores if s.damage_percent > 0 and s.D1 is not None]
    return damaged, known_scores(src), records


def _seed_stats(scores) -> dict:
    e = _errors(scores)
    return {
        "n": int(e.size),
        "mean": float(e.mean()),
        "sd": float(e.std(ddof=1)),
        "max": float(np.abs(e).max()),
        "within_1": int(np.sum(np.abs(e) <= 1.0)),
        "held": coverage(scores)[0],
        "errors": e.tolist(),
    }


def seeds_figure(stats: dict, path: Path) -> None:
    """Each draw's D errors per scenario, as recorded and with the true globals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 4))
    labels = {"default": "as recorded", "known": "true globals"}
    for i, st in enumerate(stats.values()):
        for dx, mode, colour in ((-0.15, "default", "C0"), (0.15, "known", "C1")):
            e = st[mode]["errors"]
            label = None if i else labels[mode]
            ax.plot(np.full(len(e), i + dx), e, "o", ms=3, alpha=0.6, color=colour, label=label)
            ax.plot([i + dx - 0.1, i + dx + 0.1], [st[mode]["mean"]] * 2, color=colour, lw=2)
    ax.axhline(0, color="k", lw=0.8)
    for y in (-1, 1):
        ax.axhline(y, color="k", lw=0.5, ls="--")
    ax.set_xticks(range(len(stats)), [n.removeprefix("fleet-") for n in stats], rotation=20)
    ax.set_ylabel("D error (points), bar: mean")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def page_seeds(out: Path) -> None:
    t0 = time.perf_counter()
    stats, records = {}, []
    for name in SEED_SCENARIOS:
        drawn = [_seed_scores(name, k) for k in SEED_OFFSETS]
        stats[name] = {
            mode: _seed_stats([s for d in drawn for s in d[i]])
            for i, mode in enumerate(("default", "known"))
        }
        records += [r for d in drawn for r in d[2]]
    kappa, n_kappa = wheelset_kappa(records)
    rows = [
        [name, len(SEED_OFFSETS)]
        + [f(st[m]) for m in ("default", "known") for f in (
            lambda x: x["mean"], lambda x: x["sd"], lambda x: x["max"],
            lambda x: f"{x['within_1']}/{x['n']}", lambda x: f"{x['held']}/{x['n']}")]
        for name, st in stats.items()
    ]  # fmt: skip
    head = ["scenario", "draws"] + [
        f"{m} {c}" for m in ("recorded:", "true globals:")
        for c in ("mean", "sd", "max", "within 1", "held")
    ]  # fmt: skip
    offsets = ",".join(map(str, SEED_OFFSETS))
    command = "python scripts/validate.py --pages seeds"
    body = header("D over several draws of each scenario", command, time.perf_counter() - t0)
    body += SEEDS_TEXT + markdown_table(head, rows)
    body += f"\n\nSeed offsets {offsets}.\n\n![errors per draw](./seeds.png)\n"
    body += SEEDS_KAPPA_TEXT.format(
        kappa=1e3 * kappa, n=n_kappa, tracks=len({r[0] for r in records}),
        model=1e3 * WHEELSET_MODEL_KAPPA,
    )  # fmt: skip
    seeds_figure(stats, out / "seeds.png")
    (out / "seeds.md").write_text(body)
    (out / "seeds.json").write_text(json.dumps(stats | {"wheelset_kappa": [kappa, n_kappa]}))


#: Scenarios whose sensor noise the ``noise`` page draws afresh, and how many draws.
NOISE_SCENARIOS = ("fleet-culvert-8m-noisy", "fleet-culvert-6m-noisy")
NOISE_DRAWS = 8
#: Seed of the fresh noise (its own stream: draw, batch, run under it).
NOISE_SEED = 20261225

NOISE_TEXT = """
Does sensor noise bias D, and do the intervals hold what it adds? Each scenario is
simulated once without its sensor noise (same seed: the same track, units and runs),
each batch's true globals are written into its batch.json and taken as exact
(`--globals off`, as in the scenario pages' last section), and the batches are assessed
as they are and then {draws} times with fresh noise of the scenario's own recipe
(`railopt.simulate.scenarios.add_noise`) on the same signals. Per damaged indicator
(points): the truth, D without noise, what the noise moves D by on average (± its
standard error over the draws: the noise's bias), D's sd over the draws, the sd the
95 % intervals state ((hi − lo) / 3.92, median over the draws), and how many draws'
intervals hold the truth.

"""

NOISE_ROUTES_TEXT = """

## By route

The same draws with each cross route forced (`railopt.damage.damage(route=...)`, the
same baselines): ordinary least squares (`cross`) and generalised (`cross-gls`, its rows
whitened by the error covariance that the batch's own off-bridge records estimate, held
fixed in the run bootstrap). Where the ratio of the sds is above 1 the intervals say less
than the noise does.

"""


def _noise_free(name: str) -> Path:
    """Scenario ``name`` simulated without its sensor noise (cached), under
    ``out/validate/noise/<name>``."""
    from railopt.blindtest import simulate_cached

    src = ROOT / "out" / "validate" / "noise" / name
    src.mkdir(parents=True, exist_ok=True)
    problem = src / "problem.toml"
    scenario = (ROOT / "problems" / SCENARIOS[name]).as_posix()
    problem.write_text(f'extends = "{scenario}"\n\n[noise]\nrelative_rms = 0.0\n')
    simulate_cached(problem, src / "batches")
    return src


def _noise_draw(folders: list, noise: dict, k: int, dst: Path) -> list:
    """Copies of the batch ``folders`` under ``dst`` with draw ``k`` of sensor noise
    ``noise`` (a scenario's ``[noise]``) added to every run."""
    import shutil

    from railopt.batch import write_table
    from railopt.simulate.plan import _rng
    from railopt.simulate.scenarios import add_noise

    paths = []
    for b, folder in enumerate(folders):
        to = dst / folder.name
        shutil.copytree(folder, to, dirs_exist_ok=True)
        for i, run in enumerate(read_batch(folder).runs):
            noisy = add_noise(dict(run.signals), noise, _rng(NOISE_SEED, k, b, i))
            write_table(to / run.file, {"time_s": run.time_s} | noisy)
        paths.append(to)
    return paths


def _noise_scores(name: str) -> tuple[list, list, list]:
    """Known-globals scores of scenario ``name`` without its noise and of each draw, and
    each draw's D by every cross route forced (:func:`_forced_routes`)."""
    src = _noise_free(name)
    clean = known_scores(src)
    base = src / "known-globals" / "batches"
    folders = sorted(p for p in base.iterdir() if (p / "batch.json").exists())
    noise = load_scenario(ROOT / "problems" / SCENARIOS[name])["noise"]
    draws, forced = [], []
    for k in range(NOISE_DRAWS):
        paths = _noise_draw(folders, noise, k, src / "draws" / f"draw-{k}")
        result = assess([(str(p), read_batch(p)) for p in paths], workers=2, globals_mode="off")
        scores = score(result, "carriage")
        draws.append([s for s in scores if s.damage_percent > 0 and s.D1 is not None])
        forced.append(_forced_routes(result))
    return clean, draws, forced


#: The routes the noise page forces, each on its own, beside the route rule's choice.
NOISE_ROUTES = ("cross", "cross-gls")


def _forced_routes(result) -> dict:
    """``{(batch, route): (D1, D1_ci95, D2, D2_ci95)}`` of an assessment's damaged batches
    with each of :data:`NOISE_ROUTES` forced, against the same baselines."""
    from railopt.damage import damage

    done = [b for b in result.batches if b.analysis is not None]
    healthy = [b.analysis.influence for b in done if b.analysis.batch.site.healthy]
    out = {}
    for b in done:
        if b.damage is None or b.analysis.batch.site.healthy:
            continue
        for route in NOISE_ROUTES:
            d = damage(b.analysis.influence, healthy, route=route)
            out[Path(b.path).name, route] = (d.D1_percent, d.D1_ci95, d.D2_percent, d.D2_ci95)
    return out


def _route_rows(name: str, clean: list, forced: list) -> list:
    """Per damaged batch, forced route and indicator: D's sd over the draws, the sd its
    intervals state, their ratio and how many hold the truth."""
    rows = []
    for s in clean:
        for route in NOISE_ROUTES:
            got = [f[s.batch, route] for f in forced]
            for j, (ind, true) in enumerate((("D1", s.d1_true), ("D2", s.d2_true))):
                d = np.array([g[2 * j] for g in got])
                sd, stated, held = _draw_spread(d, [g[2 * j + 1] for g in got], true)
                short = name.removeprefix("fleet-")
                rows.append([short, s.batch, route, ind, sd, stated, sd / stated, held])
    return rows


def _draw_spread(d, ci, true: float) -> tuple[float, float, str]:
    """D's sd over the draws (``d``), the sd their 95 % intervals ``ci`` state (median
    width / 3.92) and how many of those hold ``true``, as ``"k/n"``."""
    ci = np.asarray(ci, float)
    held = int(np.sum((ci[:, 0] <= true) & (true <= ci[:, 1])))
    return (
        float(np.std(d, ddof=1)),
        float(np.median(ci[:, 1] - ci[:, 0]) / 3.92),
        f"{held}/{len(d)}",
    )


def _same_batch(draws: list, batch: str) -> list:
    """Batch ``batch``'s score in each draw's scores."""
    return [next(x for x in d if x.batch == batch) for d in draws]


def _noise_rows(name: str, clean: list, draws: list) -> list:
    rows = []
    for s in clean:
        same = _same_batch(draws, s.batch)
        for ind, true in (("D1", s.d1_true), ("D2", s.d2_true)):
            d = np.array([getattr(x, ind) for x in same])
            sd, stated, held = _draw_spread(d, [getattr(x, f"{ind}_ci95") for x in same], true)
            shift = d - getattr(s, ind)
            rows.append([
                name.removeprefix("fleet-"), s.batch, ind, true, getattr(s, ind),
                f"{shift.mean():+.2f} ± {shift.std(ddof=1) / np.sqrt(len(d)):.2f}",
                sd, stated, held,
            ])  # fmt: skip
    return rows


def noise_figure(found: dict, path: Path) -> None:
    """Each draw's D with its interval against the truth and D without noise."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cases = [(n, s, i) for n, (clean, *_) in found.items() for s in clean for i in ("D1", "D2")]
    fig, ax = plt.subplots(figsize=(9, 4))
    for i, (name, s, ind) in enumerate(cases):
        same = _same_batch(found[name][1], s.batch)
        x = i + np.linspace(-0.3, 0.3, len(same))
        true = getattr(s, f"d{ind[1]}_true")
        d = np.array([getattr(v, ind) for v in same]) - true
        ci = np.array([getattr(v, f"{ind}_ci95") for v in same]) - true
        ax.errorbar(x, d, yerr=[d - ci[:, 0], ci[:, 1] - d], fmt="o", ms=3, color="C0",
                    elinewidth=0.8, label=None if i else "a draw of noise, 95 %")  # fmt: skip
        ax.plot([i - 0.35, i + 0.35], [getattr(s, ind) - true] * 2, color="C1", lw=2,
                label=None if i else "without noise")  # fmt: skip
    ax.axhline(0, color="k", lw=0.8)
    labels = [
        f"{n.removeprefix('fleet-culvert-')}\n{s.batch.split('_')[-1]} {ind}" for n, s, ind in cases
    ]
    ax.set_xticks(range(len(cases)), labels, fontsize=7)
    ax.set_ylabel("D − truth (points)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def page_noise(out: Path) -> None:
    t0 = time.perf_counter()
    found = {name: _noise_scores(name) for name in NOISE_SCENARIOS}
    rows = [r for name, (clean, draws, _) in found.items() for r in _noise_rows(name, clean, draws)]
    by_route = [r for name, (clean, _, f) in found.items() for r in _route_rows(name, clean, f)]
    head = ["scenario", "batch", "indicator", "truth", "D without noise", "noise shift",
            "sd over draws", "interval's sd", "held"]  # fmt: skip
    command = "python scripts/validate.py --pages noise"
    body = header("Sensor noise drawn afresh", command, time.perf_counter() - t0)
    body += NOISE_TEXT.format(draws=NOISE_DRAWS) + markdown_table(head, rows)
    body += f"\n\nNoise seed {NOISE_SEED}.\n\n![D per draw of noise](./noise.png)\n"
    head = ["scenario", "batch", "route", "indicator", "sd over draws", "interval's sd",
            "ratio", "held"]  # fmt: skip
    body += NOISE_ROUTES_TEXT + markdown_table(head, by_route)
    noise_figure(found, out / "noise.png")
    (out / "noise.md").write_text(body)
    (out / "noise.json").write_text(json.dumps({"rows": rows, "by_route": by_route}))


def page_coverage(out: Path) -> None:
    rows, held, n, found = [], 0, 0, {}
    for name in SCENARIOS:
        f = out / f"{name}.json"
        if f.exists():
            d = found[name] = json.loads(f.read_text())
            with_true = (
                [d["known_max_error"], f"{d['known_held']} / {d['known_n']}"]
                if "known_n" in d
                else ["—", "—"]
            )
            rows.append(
                [name, d["max_error"], f"{d['held']} / {d['n']}", d["median_width"], *with_true]
            )
            held, n = held + d["held"], n + d["n"]
    text = header(
        "Coverage of the 95 % intervals", "python scripts/validate.py --pages coverage", 0
    )
    text += (
        "The last two columns: the same batches with their true globals taken as exact "
        "(each page's last section): what the errors keep once the units' globals are "
        "known, and how often the intervals then left hold.\n\n"
    )
    text += markdown_table(["scenario", "largest |error|", "held", "median width",
                            "true globals: largest |error|", "held"], rows)  # fmt: skip
    if n:
        text += f"\n\nOver all: {held} of {n} damaged indicators ({100 * held / n:.0f} %).\n"
    k_held = sum(d.get("known_held", 0) for d in found.values())
    k_n = sum(d.get("known_n", 0) for d in found.values())
    if k_n:
        text += (
            f"With the true globals taken as exact: {k_held} of {k_n} "
            f"({100 * k_held / k_n:.0f} %).\n"
        )
    indicators = _indicators()
    if indicators:
        text += (
            f"Median width of the {len(indicators)} damaged indicators' intervals: "
            f"{np.median([v[3] for v in indicators]):.1f} points; where the batch and its "
            "baselines were one unit's (named or matched; the vehicles' share below "
            "`assess.VEHICLE_NOTE_SD_PERCENT`): "
            f"{np.median([v[3] for v in indicators if v[5]]):.1f} "
            f"({sum(v[5] for v in indicators)} indicators).\n"
        )
    known = {k: v for k, v in found.items() if v.get("known_rms_log") is not None}
    clean = [v["known_rms_log"] for v in known.values() if not v.get("noise")]
    if clean:
        text += (
            "\n## The method's floor in every interval\n\n"
            "What each scenario's errors keep with the batches' true globals taken as exact "
            "(RMS of ln((1 − D) / (1 − D_true)) over its damaged indicators whose interval is "
            f"at most {FLOOR_MAX_WIDTH:g} points wide, %; each page's last section): the "
            "separation of deck and track, the deck's dynamics and the runs' body masses, "
            "which no run bootstrap sees once the units' levels cancel (one unit). "
            "`railopt.damage.METHOD_SD_LOG` is their RMS over the clean scenarios: "
            f"{100 * np.sqrt(np.mean(np.square(clean))):.2f} %, set at "
            f"{100 * METHOD_SD_LOG:.2f} %. Beside it, what the errors keep after the load "
            "levels the batches' fits estimated (the pages' 'What the errors are made of', "
            "points).\n\n"
            + markdown_table(["scenario", "sensor noise", "true globals: RMS ln %",
                              "after the estimated levels (points)"],
                             [[k, v.get("noise"), 100 * v["known_rms_log"], v.get("left_rms")]
                              for k, v in known.items()])
            + "\n"
        )  # fmt: skip
    text += _wheelset_section(found, out)
    text += _line_sensitive_section(indicators) + _sigma_point_section()
    (out / "coverage.md").write_text(text)


def pooled_xy(found: dict) -> list:
    """``[scenario, track, ln c, ln(m_w,true / m_w)]`` of the clean scenarios' batches,
    each track's mean taken out of both."""
    out = []
    for name, d in found.items():
        if d.get("noise"):
            continue
        tracks: dict = {}
        for r in d.get("wheelsets", []):
            tracks.setdefault(r[0], []).append(r[1:3])
        for track, rows in tracks.items():
            a = np.array(rows) - np.mean(rows, axis=0)
            out += [[name, track, float(lc), float(lm)] for lc, lm in a]
    return out


def wheelset_experiment() -> tuple[float, float, float]:
    """The controlled experiment: one unit, then the same with 15 % heavier wheelsets
    (problems/wheelsets-*.toml), both analysed with the class reference's m_w. Returns
    the ratio of their refined off-bridge compliances, its slope on the wheelset ratio,
    and the ratio without the refinement (the mechanism: railopt.wheelsets)."""
    from railopt.calibration.globals import vehicle_band_hz
    from railopt.simulate.scenarios import simulate_scenario

    c, raw, m_w = {}, {}, {}
    for name in ("reference", "heavy"):
        out = ROOT / "out" / "validate" / "wheelsets" / name
        if not out.exists():
            simulate_scenario(ROOT / "problems" / f"wheelsets-{name}.toml", out, progress=False)
        folder = sorted(p for p in out.iterdir() if (p / "batch.json").exists())[0]
        meta = json.loads((folder / "batch.json").read_text())
        m_w[name] = _truth(folder)["global_actual"]["m_w"]
        meta["vehicle"]["global"]["m_w"] = m_w["reference"]  # the class reference's
        (folder / "batch.json").write_text(json.dumps(meta))
        b = assess([(str(folder), read_batch(folder))], workers=1).batches[0]
        c[name] = b.analysis.influence.vehicle.wheelset.compliance()
        # Unrefined, the flat part of c is the calibration's k_p error: given the true
        # globals (all but m_w: global_noise 0), what is left is the track's.
        kw = {"workers": 1, "refine": False, "globals_mode": "off"}
        a = assess([(str(folder), read_batch(folder))], **kw).batches[0].analysis
        L = a.batch.site.bridge_length_m
        ev = wheelset_evidence(a.profiles, L, m_w["reference"], vehicle_band_hz(a.batch))
        raw[name] = ev.compliance()
    ratio = c["heavy"] / c["reference"]
    slope = float(np.log(ratio) / np.log(m_w["heavy"] / m_w["reference"]))
    return ratio, slope, raw["heavy"] / raw["reference"]


def _track_deviations(records) -> list:
    """``[s, |deviation|]`` per batch: its ln c − ln(m_w,true / m_w) from its track's mean,
    scaled by √(n / (n − 1)) (n batches on the track), against its inertia share s."""
    out = []
    for rows in _by_track(records).values():
        if len(rows) > 1:
            e = np.array([r[0] for r in rows])
            dev = (e - e.mean()) * np.sqrt(len(e) / (len(e) - 1))
            out += [[r[2], abs(d)] for r, d in zip(rows, dev, strict=True)]
    return out


def wheelset_figure(found: dict, samples: list, path: Path) -> None:
    """Each batch's deviation of ln c from its track's against its inertia share, with
    the model's sd κ / √s (railopt.wheelsets)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    groups = [(n, d["wheelsets"]) for n, d in found.items() if not d.get("noise")]
    for name, records in [*groups, ("the samples", samples)]:
        pts = np.array(_track_deviations(records) or np.zeros((0, 2)))
        if len(pts):
            ax.loglog(100 * pts[:, 0], 100 * pts[:, 1], "o", ms=4, label=name)
    s = np.logspace(-2.3, 0.5, 50) / 100
    ax.loglog(100 * s, 100 * WHEELSET_MODEL_KAPPA / np.sqrt(s), "k-", label="κ / √s")
    ax.loglog(100 * s, 200 * WHEELSET_MODEL_KAPPA / np.sqrt(s), "k--", lw=0.8, label="2 κ / √s")
    ax.set_xlabel("wheelsets' inertia share s of the load difference (%)")
    ax.set_ylabel("|ln c − ln(m_w,true / m_w)| from its track's (%)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _seeds_kappa() -> str:
    """The κ of the seeds page's draws (docs/seeds.md) for the coverage page's text."""
    path = DOCS / "seeds.json"
    if not path.exists():
        return ""
    kappa, n = json.loads(path.read_text())["wheelset_kappa"]
    return (
        f", over the {n} batches of fresh draws of the fleet-variety scenarios "
        f"{1e3 * kappa:.2f} × 10⁻³ (docs/seeds.md)"
    )


def _wheelset_section(found: dict, out: Path) -> str:
    """The spread behind railopt.wheelsets.WHEELSET_MODEL_KAPPA, per clean scenario."""
    rows, pooled = [], []
    for name, d in found.items():
        if d.get("noise") or not d.get("wheelsets"):
            continue
        kappa, n = wheelset_kappa(d["wheelsets"])
        share = np.median([r[4] for r in d["wheelsets"]])
        rows.append([name, n, 100 * share, 100 * wheelset_spread(d["wheelsets"])[0], 1e3 * kappa])
        pooled += [[f"{name}:{r[0]}", *r[1:]] for r in d["wheelsets"]]
    if not rows:
        return ""
    kappa, n = wheelset_kappa(pooled)
    ratio, slope, raw = wheelset_experiment()
    x = np.array([r[3] for r in pooled_xy(found)])
    y = np.array([r[2] for r in pooled_xy(found)])
    pooled_slope, corr = float(x @ y / (x @ x)), float(np.corrcoef(x, y)[0, 1])
    share = float(np.median([r[4] for r in pooled]))
    fleet = DOCS / "fleet.json"
    samples = json.loads(fleet.read_text())["wheelsets"] if fleet.exists() else []
    s_kappa, s_n = wheelset_kappa(samples)
    s_share = float(np.median([r[4] for r in samples])) if samples else float("nan")
    rows.append(["the samples (docs/fleet.md)", s_n, 100 * s_share,
                 100 * wheelset_spread(samples)[0], 1e3 * s_kappa])  # fmt: skip
    # What the model makes of two batches' compliances at the median share (prior UNIT_SD
    # on ln m_w each): the part of their log-ratio it moves μ's difference by.
    sigma = WHEELSET_MODEL_KAPPA / np.sqrt(share)
    w = UNIT_SD**2 / (UNIT_SD**2 + sigma**2)
    wheelset_figure(found, samples, out / "coverage-wheelsets.png")
    lo, hi = min(rows[:-1], key=lambda r: r[3]), max(rows[:-1], key=lambda r: r[3])
    return (
        "\n## Wheelsets from the track\n\n"
        "railopt takes each batch's refined off-bridge compliance c as its track's times "
        "m_w,true / m_w of its analysis (`railopt.wheelsets`). Why: the within-bogie "
        "refinement frees k_p, whose compliance is in series with the track's, so the flat "
        "part of the fit goes to k_p and what only c explains is the wheelsets' inertia "
        "part of the loads, −m_w r̈, truly c m_w,true. Controlled (problems/wheelsets-*.toml: "
        "one unit, then the same with 15 % heavier wheelsets, every draw alike, both "
        f"analysed with the reference m_w): the refined c rises by {100 * (ratio - 1):.1f} %, "
        f"a slope of {slope:.2f}; without the refinement, given the true globals but m_w, it "
        f"moves by {100 * (raw - 1):.1f} %. "
        "The evidence is therefore only as strong as the inertia part: over the clean "
        "scenarios' batches the wheelsets make a median "
        f"{100 * share:.2f} % of the load difference's energy (s), and one sd for every "
        "batch (column 'sd %': within each track, sd of ln c − ln(m_w,true / m_w), less the "
        f"runs' jackknife) ranges from {lo[3]:.1f} % ({lo[0]}) to {hi[3]:.1f} % ({hi[0]}, "
        f"median s {hi[2]:.2f} %). With the sd κ / √s (REML over the tracks, the jackknife added) "
        f"κ is steady: pooled over the scenarios' {n} batches {1e3 * kappa:.2f} × 10⁻³, over "
        f"the independent samples' {s_n} {1e3 * s_kappa:.2f} × 10⁻³ (two pairs, one of them "
        f"one unit's whose c differ by 7 %){_seeds_kappa()}. "
        "`railopt.wheelsets.WHEELSET_MODEL_KAPPA` is set at the largest, rounded up: "
        f"{1e3 * WHEELSET_MODEL_KAPPA:.1f} × 10⁻³. At the median "
        f"s that is an sd of {100 * sigma:.1f} % per batch, and the model moves μ's "
        f"difference by {w:.2f} of the compliances' log-ratio. Within-track slope of ln c on "
        f"ln(m_w,true / m_w) over the scenarios' batches: {pooled_slope:.2f}, correlation "
        f"{corr:.2f}."
        "\n\n![Wheelset evidence: deviation against inertia share](./coverage-wheelsets.png)"
        "\n\n"
        + markdown_table(["scenario", "batches", "median s %", "sd %", "κ × 10³"], rows)
        + "\n"
    )


#: The batch whose line is followed along its posterior's axes (a noisy stiff culvert).
SIGMA_POINT_BATCH = ("fleet-culvert-8m-noisy", "profile-1_state-2")


def _sigma_point_section() -> str:
    """The cross line along each axis of one unrefined batch's posterior
    (``scripts/sigma_points.py``): is it linear out to ±1 sd, as the sigma points take?"""
    import sigma_points

    name, batch = SIGMA_POINT_BATCH
    path = ROOT / "out" / "validate" / name / "batches" / batch
    if not path.exists():
        return ""
    return (
        f"\n## The line at the sigma points\n\n`{name}`, batch `{batch}` (refinement "
        f"off), `python scripts/sigma_points.py out/validate/{name}/batches/{batch}`: "
        "per axis of its posterior of ln φ, its sd, its largest components, and the change "
        "of ln(mid) and ln(area) of its cross line at −1, −½, +½ and +1 sd (%). Where "
        "the four are proportional the line is linear there, which the sigma points "
        "assume:\n\n" + "\n".join(sigma_points.axes(path)) + "\n"
    )


def _indicators() -> list:
    """(scenario, sensitivities, held, width, |error|, one unit) of every damaged
    indicator of the scenario pages (their assessment.json and truth); one unit: the
    vehicles' share of its interval below the note's threshold (no ``vehicle_note``: the
    batch and its baselines one unit's, named or matched)."""
    out = []
    for name in SCENARIOS:
        f = ROOT / "out" / "validate" / name / "carriage" / "assessment.json"
        if not f.exists():
            continue
        for b in json.loads(f.read_text())["batches"]:
            if b.get("healthy") or b.get("D1_ci95") is None or "vehicle" not in b:
                continue
            t = _truth(Path(b["path"]))
            kind = b["vehicle"].get("sensitivity_from", "load")
            for k, tk in (("D1", "d1_true"), ("D2", "d2_true")):
                lo, hi = b[f"{k}_ci95"]
                err = abs(b[f"{k}_percent"] - t[tk])
                out.append((name, kind, lo <= t[tk] <= hi, hi - lo, err, "vehicle_note" not in b))
    return out


def _line_sensitive_section(indicators) -> str:
    """Per scenario: the damaged batches whose vehicle uncertainty took the line's own
    sensitivities (the within-bogie physics not shown), their coverage and widths, against the
    rest."""
    rows = []
    for name in SCENARIOS:
        for kind in ("load", "line"):
            vals = [v for v in indicators if v[0] == name and v[1] == kind]
            if vals:
                held = sum(v[2] for v in vals)
                rows.append([name, kind, f"{held} / {len(vals)}",
                             float(np.median([v[3] for v in vals])),
                             float(max(v[4] for v in vals))])  # fmt: skip
    if not rows:
        return ""
    return (
        "\n## Ratios not pinned: the line's own sensitivities\n\n"
        "Where the data do not show the within-bogie physics (sensor noise swamps the "
        "axles' off-bridge difference), the refinement is only its prior's update "
        "(`railopt/refine.py`, `prior_update`), and what the posterior leaves of the "
        "vehicle's ratios moves the line as well as the loads do: its interval then "
        "takes the line's sensitivities at the posterior's sigma points "
        "(`railopt/vehicle_uncertainty.py`, `line_gradient`; 'line' below) instead of the "
        "static loads' shares ('load'). Damaged indicators of each kind, their coverage, "
        "median width and largest error (points):\n\n"
        + markdown_table(
            ["scenario", "sensitivities", "held", "median width", "largest |error|"], rows
        )  # fmt: skip
        + "\n"
    )


#: The solver page's batches: (scenario, runs, methods).
SOLVER_BATCHES = (
    ("blind-test", 10, ("ipopt-constrained", "ipopt-condensed", "lsq", "ce")),
    ("blind-test", 50, ("ipopt-constrained", "ipopt-condensed", "lsq")),
    ("blind-test-coach", 10, ("ipopt-constrained", "ipopt-condensed", "lsq")),
    ("fleet-culvert-6m", 10, ("ipopt-constrained", "ipopt-condensed", "lsq")),
)

SOLVERS_INTRO = """\
Every method minimises the objective of `railopt/calibration/problem.py` (Eq 11 with
the priors). `ipopt-constrained`, which `--method ipopt` (the default) runs, poses it as
the Newmark-constrained CasADi NLP (`constrained.py`: multiple shooting, the body
states at nodes as variables, the Newmark steps between them composed in SX and their
continuity the constraints; the four B-spline taps of each grid point picked by index
in MX; the mean profile and the nuisance polynomials projected out; a Gauss-Newton
Hessian of the residuals plus the constraints' exact one); `ipopt-condensed` eliminates
the states (`condensed.py`: IPOPT on the runs' properties through numpy callbacks,
exact gradient, Gauss-Newton Hessian); `lsq` is scipy's `least_squares` on the
condensed residuals; `ce` the paper's Cross-Entropy. CPU seconds (`time.process_time`
of the whole `calibrate` call, the problem's build included, the least of three calls
(CE: one); one BLAS thread, railopt's default); errors: medians over the runs against `truth.json`.

"""

#: The constrained NLP's choices the solver page times: (segment, Gram BLAS, speed's
#: curvature in the Hessian).
SEGMENT_CHOICES = ((50, "classic", True), (100, "classic", True), (150, "classic", True),
                   (300, "classic", True), (10_000, "classic", True),
                   (150, "reference", True), (150, "classic", False))  # fmt: skip


def _choices(paths) -> str:
    """The constrained NLP's CPU seconds over its segment length, the Gram's BLAS and
    the speed's curvature."""
    from railopt.batch import read_batch
    from railopt.calibration import build_problem
    from railopt.calibration.constrained import ipopt_constrained

    rows = []
    for name, runs, path in paths:
        pb = build_problem(read_batch(path), "carriage")
        for segment, blas, curvature in SEGMENT_CHOICES:
            reps = [ipopt_constrained(pb, segment=segment, gram_blas=blas, curvature=curvature)[1]
                    for _ in range(3)]  # fmt: skip
            rep = min(reps, key=lambda r: r["cpu_seconds"])  # the least of three
            rows.append([name, runs, segment, rep["nodes"], blas, "yes" if curvature else "no",
                         f"{rep['cpu_seconds']:.2f}", rep["iterations"],
                         f"{rep['objective']:.7g}"])  # fmt: skip
    return markdown_table(
        ["batch", "runs", "segment", "nodes a run", "Gram BLAS", "speed's curvature",
         "CPU s (solve)", "iterations", "F"], rows)  # fmt: skip


def _where_time_goes(rows) -> str:
    """The constrained NLP's CPU split: build, derivative evaluations, IPOPT + MUMPS."""
    out = [
        "| batch | runs | total CPU s | build (template, derivatives, sparsity) | "
        "function + derivative evaluations | IPOPT incl. MUMPS (the KKT factorisations) |",
        "|---|---|---|---|---|---|",
    ]
    for name, runs, d in rows:
        fun = sum(v for k, v in (d.get("ipopt_timings") or {}).items() if "nlp" in k)
        build = d.get("build_cpu_seconds") or 0.0
        rest = d["cpu_seconds"] - build - fun
        out.append(
            f"| {name} | {runs} | {d['cpu_seconds']:.1f} | {build:.1f} | {fun:.1f} | {rest:.1f} |"
        )
    return "\n".join(out) + "\n"


def page_solvers(out: Path) -> None:
    sys.path.insert(0, str(ROOT / "scripts"))
    import compare_solvers as cs

    t0 = time.perf_counter()
    cache = Path("/tmp/railopt-compare-solvers")
    results, split, ratios, paths = [], [], [], []
    for name, runs, methods in SOLVER_BATCHES:
        path = cs.scenario_batch(ROOT / "problems" / f"{name}.toml", cache, runs)
        if (name, runs) in (("blind-test", 10), ("blind-test", 50), ("blind-test-coach", 10)):
            paths.append((name, runs, path))
        rec = cs.compare_batch(path, methods, ap=False)
        rec["scenario"] = name
        results.append(rec)
        ms = rec["methods"]
        split.append((name, runs, ms["ipopt-constrained"]))
        con, den = ms["ipopt-constrained"], ms["ipopt-condensed"]
        ratio = con["cpu_seconds"] / den["cpu_seconds"]
        gap = abs(con["objective"] / den["objective"] - 1)
        ratios.append(
            f"- {name}, {runs} runs: constrained / condensed CPU time {ratio:.2f}, "
            f"objectives {gap:.1e} apart (relative)"
        )
        if "ce" in ms:
            ratios.append(
                f"- {name}, {runs} runs: CE / condensed IPOPT CPU time "
                f"{ms['ce']['cpu_seconds'] / ms['ipopt-condensed']['cpu_seconds']:.0f}"
            )
    text = header(
        "The calibration's solvers",
        "python scripts/validate.py --pages solvers",
        time.perf_counter() - t0,
    )
    text += SOLVERS_INTRO + cs.table(results) + "\n" + "\n".join(ratios) + "\n\n"
    text += "## Where the constrained NLP's time goes\n\n" + _where_time_goes(split)
    text += (
        "\n## Its choices\n\n`SEGMENT_SAMPLES` (body samples between shooting "
        "nodes; 10000: one segment, no node), `GRAM_BLAS` (CasADi's BLAS plugin for the "
        "Gram matrix of the Hessian; `reference` is CasADi's own triple loop), both in "
        "`railopt/calibration/constrained.py`, and the speed's curvature in the Hessian "
        "(without it, Gauss-Newton alone converges linearly on a large-residual batch). "
        "Fewer nodes cost less (the Hessian is dense in every run's node states), and with "
        "none no constraint is left: single shooting, the condensed problem posed in "
        "CasADi; 150 samples keep one or two nodes on these records, and a run gets at "
        "most `MAX_NODES` (4) by default. "
        "CPU seconds of the solve alone (build included, the problem's not; the least of "
        "three):\n\n" + _choices(paths)
    )
    (out / "solvers.md").write_text(text)
    (out / "solvers.json").write_text(json.dumps(results, indent=1, default=float))


def page_solvers_all(out: Path) -> None:
    """The constrained NLP against the condensed problem on every scenario of problems/."""
    sys.path.insert(0, str(ROOT / "scripts"))
    import compare_solvers as cs

    t0 = time.perf_counter()
    cache = Path("/tmp/railopt-compare-solvers")
    files = sorted(p for p in (ROOT / "problems").glob("*.toml") if p.name not in cs.NOT_SCENARIOS)
    rows, worst = [], 0.0
    for f in files:
        rec = cs.compare_batch(cs.scenario_batch(f, cache, 10), SOLVER_PAIR, ap=False)
        con, den = (rec["methods"][m] for m in SOLVER_PAIR)
        d_theta = float(np.nanmax(np.abs(np.array(con["estimate"]) / den["estimate"] - 1)))
        worst = max(worst, d_theta)
        rows.append([f.stem, rec["runs"], f"{con['objective']:.7g}",
                     f"{con['objective'] / den['objective'] - 1:+.1e}", f"{d_theta:.1e}",
                     "yes" if con["converged"] and den["converged"] else "NO",
                     f"{con['iterations']} / {den['iterations']}",
                     f"{con['cpu_seconds']:.2f} / {den['cpu_seconds']:.2f}"])  # fmt: skip
    text = header(
        "The constrained NLP on every scenario",
        "python scripts/validate.py --pages solvers-all",
        time.perf_counter() - t0,
    )
    text += (
        "Each scenario of `problems/` (its first profile, healthy, 10 runs) calibrated by "
        "IPOPT on the Newmark-constrained NLP (`--method ipopt`) and on the condensed "
        "problem; F of the constrained NLP, the objectives' relative difference, the "
        "largest relative difference of any run's m_v, I_v or speed, and the CPU seconds "
        "of the `calibrate` call (least of three; both in one process):\n\n"
        + markdown_table(
            ["scenario", "runs", "F", "ΔF", "max Δθ", "both converged", "iterations", "CPU s"], rows
        )  # fmt: skip
        + f"\n- largest relative difference of any property over all scenarios: {worst:.1e}\n"
    )
    (out / "solvers-all.md").write_text(text)


#: The two formulations the every-scenario page compares.
SOLVER_PAIR = ("ipopt-constrained", "ipopt-condensed")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--pages",
        default=",".join(
            ["fleet", *SCENARIOS, "seeds", "noise", "solvers", "solvers-all", "coverage"]
        ),
    )
    args = ap.parse_args(argv)
    DOCS.mkdir(exist_ok=True)
    for page in args.pages.split(","):
        print(f"validate: {page}", file=sys.stderr)
        if page == "fleet":
            page_fleet(DOCS)
        elif page == "coverage":
            page_coverage(DOCS)
        elif page == "seeds":
            page_seeds(DOCS)
        elif page == "noise":
            page_noise(DOCS)
        elif page == "solvers":
            page_solvers(DOCS)
        elif page == "solvers-all":
            page_solvers_all(DOCS)
        elif page in SCENARIOS:
            page_scenario(DOCS, page)
        else:
            ap.error(f"unknown page {page!r}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
