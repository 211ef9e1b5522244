"""The report's figures drawn elsewhere (a worker) are the ones drawn in place."""

from __future__ import annotations

from pathlib import Path

from conftest import SAMPLES

from railopt.assess import Assessment, BatchAssessment, analyse_batch
from railopt.batch import read_batch
from railopt.damage import damage
from railopt.report import analysis_figures, write_assessment


def _files(folder: Path) -> dict:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def test_figures_drawn_by_a_worker_give_the_same_artefacts(tmp_path):
    path = SAMPLES / "healthy"
    a = analyse_batch(str(path), read_batch(path), refine=False)
    result = Assessment(
        "carriage", "lsq", (BatchAssessment(a, a.path, damage(a.influence, [a.influence])),)
    )
    write_assessment(tmp_path / "here", result)
    drawn = analysis_figures(result)
    # D enters only the best route's two figures: the worker draws all the others.
    assert "best_mr_il.png" not in drawn and {"mean_mr_il.png", "ap_bridge.png"} <= set(drawn)
    write_assessment(tmp_path / "there", result, rendered=drawn)
    here, there = _files(tmp_path / "here"), _files(tmp_path / "there")
    assert set(here) == set(there) and "figures/best_mr_il.png" in here
    assert [k for k in here if here[k] != there[k]] == []
