"""Regenerate the measurement pages of ``docs/`` from the samples and ``problems/``.

    python scripts/validate.py                      # every page (about an hour here)
    python scripts/validate.py --pages samples      # the independent samples (~2 min)
    python scripts/validate.py --pages blind-test,fleet-culvert-6m

Pages:

- ``samples``: D on the independent samples in ``tests/data`` (the two batches of
  ``short-culvert`` come from two units; those of ``sample-bridge`` from one, assessed as
  given and with that unit named), each global's fit against the truth, and the
  sensitivities of the line to the vehicle (``docs/samples.md``).
- one page per scenario of :data:`SCENARIOS` (``docs/<name>.md``): the blind test on it
  with the default configuration, the Table 5 analogue and the intervals' coverage.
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
from railopt.blindtest import coverage, run_blind_test  # noqa: E402
from railopt.calibration import calibrate  # noqa: E402
from railopt.calibration.globals import GLOBAL_KEYS, UNIT_SD, calibrate_globals  # noqa: E402
from railopt.report import markdown_table  # noqa: E402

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
    "fleet-culvert-8m-noisy": "fleet-culvert-8m-noisy.toml",
}


def header(title: str, command: str, seconds: float) -> str:
    machine = f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"
    return (
        f"# {title}\n\nMeasured {date.today().isoformat()} on {machine} in {seconds:.0f} s.\n"
        f"Regenerate: `{command}`.\n\n"
    )


def _truth(path: Path) -> dict:
    return json.loads((path / "truth.json").read_text())


def _sample_rows(pairs, label):
    rows = []
    for b in assessment_json(assess(pairs, workers=2))["batches"]:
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


def _named(folder: Path, unit: str, tmp: Path) -> Path:
    """A copy of a batch folder whose batch.json names its unit."""
    import shutil

    dst = tmp / folder.parent.name / folder.name
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(folder, dst)
    meta = json.loads((dst / "batch.json").read_text())
    meta["vehicle"]["unit_id"] = unit
    (dst / "batch.json").write_text(json.dumps(meta))
    return dst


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


def page_samples(out: Path) -> None:
    t0 = time.perf_counter()
    tmp = ROOT / "out" / "validate"
    tmp.mkdir(parents=True, exist_ok=True)
    rows = []
    for site, label in (("short-culvert", "two units"), ("sample-bridge", "one unit, unnamed")):
        pairs = [(str(DATA / site / b), read_batch(DATA / site / b)) for b in ("healthy", "later")]
        rows += _sample_rows(pairs, f"{site} ({label})")
    named = [_named(DATA / "sample-bridge" / b, "unit-7", tmp) for b in ("healthy", "later")]
    rows += _sample_rows([(str(p), read_batch(p)) for p in named], "sample-bridge (unit named)")
    head = ["sample", "batch", "d1_true", "D1", "D1 95 %", "d2_true", "D2", "D2 95 %",
            "vehicle sd %"]  # fmt: skip
    g_rows = _globals_rows()
    spread = np.sqrt(np.mean([(r[2] / 100) ** 2 for r in g_rows if r[1] not in ("L_b", "L_v")]))
    text = header("The independent samples", "python scripts/validate.py --pages samples",
                  time.perf_counter() - t0)  # fmt: skip
    text += (
        "D against the truth (carriage, default configuration). 'vehicle sd' is the sd of "
        "ln(1 − D) that the vehicles' uncertainty adds (in the interval).\n\n"
        + markdown_table(head, rows)
        + "\n\n## Each batch's globals fitted on its own off-bridge records\n\n"
        "True and fitted deviation from the reference, and the fit's posterior sd (%). "
        "m_w is not in the fit (no bogie signal carries it): it stays at the reference "
        "with the prior's sd.\n\n"
        + markdown_table(["batch", "global", "true %", "fitted %", "posterior sd %"], g_rows)
        + f"\n\nRMS deviation of the samples' units from the reference over every global: "
        f"{100 * spread:.1f} % (`UNIT_SD` = {100 * UNIT_SD:.1f} %, the prior of the fit).\n"
    )
    (out / "samples.md").write_text(text)


def page_scenario(out: Path, name: str) -> None:
    t0 = time.perf_counter()
    problem = ROOT / "problems" / SCENARIOS[name]
    scores, text = run_blind_test(ROOT / "out" / "validate" / name, problem=problem,
                                  models=("carriage",))  # fmt: skip
    held, n, width = coverage(scores)
    body = header(f"Blind test: {name}", f"python scripts/validate.py --pages {name}",
                  time.perf_counter() - t0)  # fmt: skip
    body += f"Scenario `problems/{SCENARIOS[name]}`, carriage, default configuration.\n\n"
    (out / f"{name}.md").write_text(body + text + "\n")
    errs = [abs(x) for s in scores for x in (s.err1, s.err2) if x is not None]
    (out / f"{name}.json").write_text(
        json.dumps(
            {"held": held, "n": n, "median_width": width, "max_error": max(errs) if errs else None}
        )  # fmt: skip
    )


def page_coverage(out: Path) -> None:
    rows, held, n = [], 0, 0
    for name in SCENARIOS:
        f = out / f"{name}.json"
        if f.exists():
            d = json.loads(f.read_text())
            rows.append([name, d["max_error"], f"{d['held']} / {d['n']}", d["median_width"]])
            held, n = held + d["held"], n + d["n"]
    text = header(
        "Coverage of the 95 % intervals", "python scripts/validate.py --pages coverage", 0
    )
    text += markdown_table(["scenario", "largest |error|", "held", "median width"], rows)
    if n:
        text += f"\n\nOver all: {held} of {n} damaged indicators ({100 * held / n:.0f} %).\n"
    (out / "coverage.md").write_text(text)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pages", default=",".join(["samples", *SCENARIOS, "coverage"]))
    args = ap.parse_args(argv)
    DOCS.mkdir(exist_ok=True)
    for page in args.pages.split(","):
        print(f"validate: {page}", file=sys.stderr)
        if page == "samples":
            page_samples(DOCS)
        elif page == "coverage":
            page_coverage(DOCS)
        elif page in SCENARIOS:
            page_scenario(DOCS, page)
        else:
            ap.error(f"unknown page {page!r}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
