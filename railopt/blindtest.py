"""The paper's blind test (Section 6, Table 5) end to end: simulate, assess, compare.

The simulator plays the independent laboratory: the analysis sees only the batches; the
truth is read afterwards, here, to score it.
"""

from __future__ import annotations

import hashlib
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path

from .batch import read_batch, read_truth, write_json
from .report import interval, markdown_table, write_assessment

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_PROBLEM = ROOT / "problems" / "blind-test.toml"
#: The blind test's analyses: name → (analysis model, the half-car's body masses). The
#: half-car of Section 6.2 keeps the site means; its second line takes the carriage
#: calibration's masses, which shows what the site means cost.
ANALYSES = {
    "carriage": ("carriage", "site-mean"),
    "halfcar": ("halfcar", "site-mean"),
    "halfcar-calibrated-masses": ("halfcar", "calibrated"),
}
MODELS = tuple(ANALYSES)


@dataclass(frozen=True)
class Score:
    """One batch of the blind test: estimates against the truth (percentage points)."""

    model: str
    batch: str
    profile_id: str
    damage_percent: float
    d1_true: float
    d2_true: float
    D1: float | None
    D2: float | None
    D1_ci95: tuple | None
    D2_ci95: tuple | None
    D1_paper: float | None
    D2_paper: float | None
    error: str | None = None
    converged: bool = True

    @property
    def err1(self):
        return None if self.D1 is None else self.D1 - self.d1_true

    @property
    def err2(self):
        return None if self.D2 is None else self.D2 - self.d2_true


def _fingerprint(problem: Path, runs, seed) -> str:
    """Hash of the merged scenario (``extends`` followed) and the overrides."""
    from .simulate.scenarios import load_scenario

    cfg = load_scenario(problem)
    h = hashlib.sha256(json.dumps([cfg, runs, seed], sort_keys=True, default=str).encode())
    return h.hexdigest()[:16]


def simulate_cached(problem: Path, folder: Path, runs=None, seed=None) -> list[Path]:
    """Simulate the scenario into ``folder`` unless the same scenario is already there."""
    from .simulate.scenarios import simulate_scenario

    stamp = folder / "scenario.json"
    fp = _fingerprint(problem, runs, seed)
    if stamp.exists():
        info = json.loads(stamp.read_text())
        if info.get("fingerprint") == fp and all((folder / b).is_dir() for b in info["batches"]):
            print(f"blind-test: using the cached simulation in {folder}", file=sys.stderr)
            return [folder / b for b in info["batches"]]
    folder.mkdir(parents=True, exist_ok=True)
    paths = simulate_scenario(problem, folder, runs=runs, seed=seed)
    write_json(
        stamp,
        {
            "fingerprint": fp,
            "problem": str(problem),
            "runs": runs,
            "seed": seed,
            "batches": [p.name for p in paths],
        },
    )
    return paths


def score(result, model: str) -> list[Score]:
    """Compare each assessed batch with its truth."""
    out = []
    for b in result.batches:
        truth = read_truth(b.path) or {}
        dmg = b.damage
        out.append(
            Score(
                model=model,
                batch=Path(b.path).name,
                profile_id=str(truth.get("profile_id")),
                damage_percent=float(truth.get("damage_percent", float("nan"))),
                d1_true=float(truth.get("d1_true", float("nan"))),
                d2_true=float(truth.get("d2_true", float("nan"))),
                D1=getattr(dmg, "D1_percent", None),
                D2=getattr(dmg, "D2_percent", None),
                D1_ci95=getattr(dmg, "D1_ci95", None),
                D2_ci95=getattr(dmg, "D2_ci95", None),
                D1_paper=getattr(dmg, "D1_paper_percent", None),
                D2_paper=getattr(dmg, "D2_paper_percent", None),
                error=b.error,
                converged=b.converged,
            )
        )
    return out


def coverage(scores: list[Score]) -> tuple[int, int, float]:
    """How many of the damaged states' D1 and D2 intervals hold the truth, of how many,
    and their median width (points)."""
    held, widths = [], []
    for s in scores:
        if not s.damage_percent > 0:
            continue
        for ci, true in ((s.D1_ci95, s.d1_true), (s.D2_ci95, s.d2_true)):
            if ci is None or not all(map(math.isfinite, ci)):
                held.append(False)
                continue
            held.append(ci[0] <= true <= ci[1])
            widths.append(ci[1] - ci[0])
    width = float(sorted(widths)[len(widths) // 2]) if widths else float("nan")
    return sum(held), len(held), width


def table5(scores: list[Score]) -> str:
    """The analogue of the paper's Table 5 as Markdown."""

    rows = []
    for s in sorted(scores, key=lambda s: (s.model, s.profile_id, s.damage_percent, s.batch)):
        rows.append(
            [
                s.model,
                s.profile_id,
                s.batch,
                s.damage_percent,
                s.d1_true,
                s.D1,
                interval(s.D1_ci95, 1),
                s.err1,
                s.d2_true,
                s.D2,
                interval(s.D2_ci95, 1),
                s.err2,
                s.D1_paper,
                s.D2_paper,
            ]
        )
    header = [
        "model",
        "profile",
        "batch",
        "damage %",
        "d1_true",
        "D1",
        "D1 95 %",
        "D1 err",
        "d2_true",
        "D2",
        "D2 95 %",
        "D2 err",
        "D1 paper",
        "D2 paper",
    ]
    lines = [markdown_table(header, rows), ""]
    for m in sorted({s.model for s in scores}):
        held, n, width = coverage([s for s in scores if s.model == m])
        if n:
            lines.append(
                f"- {m}: the 95 % intervals hold the truth for {held} of {n} damaged "
                f"indicators ({100 * held / n:.0f} %), median width {width:.2f} points"
            )
        e = [abs(x) for s in scores if s.model == m for x in (s.err1, s.err2) if x is not None]
        if e:
            lines.append(
                f"- {m}: largest |error| {max(e):.2f} points, mean {sum(e) / len(e):.2f}"
                f" over {len(e)} indicators"
            )
    return "\n".join(lines)


def run_blind_test(
    out: Path,
    runs=None,
    seed=None,
    problem: Path = DEFAULT_PROBLEM,
    method: str = "ipopt",
    models=MODELS,
    progress=None,
    on_result=None,
    executor=None,
) -> tuple[list, str]:
    """Simulate (cached), assess with every analysis of ``models`` (names of
    :data:`ANALYSES`), score; writes the reports under ``out/<name>``.

    The units' globals depend on the batches and the method only: calibrated once, for
    every model. ``on_result(name, assessment)``, if given, sees each analysis' result.
    ``executor`` runs the batches (:func:`railopt.assess.assess`; e.g. a Dask cluster's).
    """
    from .assess import assess, fleet_globals_or_empty

    paths = simulate_cached(problem, out / "batches", runs, seed)
    batches = [(str(p), read_batch(p)) for p in paths]
    fleet = fleet_globals_or_empty(batches, method)
    scores = []
    for name in models:
        model, halfcar_masses = ANALYSES[name]
        result = assess(
            batches,
            model=model,
            method=method,
            progress=progress(f"assess {name}") if progress else None,
            fleet=fleet,
            halfcar_masses=halfcar_masses,
            executor=executor,
        )
        if on_result is not None:
            on_result(name, result)
        truths = {b.path: read_truth(b.path) for b in result.batches}
        write_assessment(out / name, result, truths)
        scores += score(result, name)
    text = table5(scores)
    (out / "table5.md").write_text("# Blind test (Table 5 analogue)\n\n" + text + "\n")
    return scores, text
