"""The house: what a fresh clone relies on (dependencies, data inside the repository)."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _requirements():
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    return meta["dependencies"] + [r for g in meta["optional-dependencies"].values() for r in g]


def test_every_dependency_is_bounded_to_tested_versions():
    """A lower and an upper bound on every requirement; NumPy from 2.0 on, since the code
    calls ``np.trapezoid`` (on 1.26 the MR-IL stopped with an AttributeError)."""
    for req in _requirements():
        assert re.search(r">=", req) and re.search(r"<", req), req
    numpy = next(r for r in _requirements() if re.match(r"numpy\b", r))
    lower = re.search(r">=\s*([\d.]+)", numpy).group(1)
    assert int(lower.split(".")[0]) >= 2, numpy
    uses = [p for p in (ROOT / "railopt").rglob("*.py") if "np.trapezoid" in p.read_text()]
    assert uses  # the reason for the bound still holds


def test_tests_read_data_inside_the_repository():
    """No test reads from an absolute path outside the clone (CI has only the clone)."""
    pattern = re.compile(r"[\"'](/work|/home|/tmp/|\.\./shared)")
    offenders = [p.name for p in (ROOT / "tests").glob("*.py") if pattern.search(p.read_text())]
    assert offenders == []
