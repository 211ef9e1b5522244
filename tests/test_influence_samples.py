"""MR-IL and damage on the independent sample batches (15 m span, 6 runs each).

Six runs check correctness, not accuracy limits: the profile-free route must land near
the truth's deck-only loss of stiffness, the paper's raw route must show the profile
bias the issue describes, and the analysis must not depend on the sign conventions
being flipped (a healthy batch is 0 against itself).
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import SAMPLES

from railopt.batch import LOCAL_KEYS, read_batch, read_truth
from railopt.damage import damage
from railopt.influence import mr_il
from railopt.profiles import profile_batch
from railopt.properties import Properties, RunProperties

pytestmark = pytest.mark.skipif(not SAMPLES.exists(), reason="sample batches not found")


def true_properties(batch, truth):
    keys = LOCAL_KEYS[batch.vehicle.model]
    runs = tuple(
        RunProperties(r.file, {k: t[k] for k in keys}, t["speed_mps"])
        for r, t in zip(batch.runs, truth["runs"], strict=True)
    )
    return Properties(batch.vehicle.model, dict(truth["global_actual"]), runs)


@pytest.fixture(scope="module")
def sample_ils():
    out = {}
    for state in ("healthy", "later"):
        b, t = read_batch(SAMPLES / state), read_truth(SAMPLES / state)
        prof = profile_batch(b, true_properties(b, t))
        out[state] = (mr_il(prof, b.site.bridge_length_m, site_id=b.site.id), t)
    return out


def test_sample_cross_route_near_truth_and_paper_route_biased(sample_ils):
    (h, _), (d, t) = sample_ils["healthy"], sample_ils["later"]
    res = damage(d, [h])
    assert res.route == "cross"
    assert res.D1_percent == pytest.approx(t["d1_true"], abs=2.0)
    assert res.D2_percent == pytest.approx(t["d2_true"], abs=2.0)
    # Six runs: the bootstrap interval (which leaves out the speed-slope uncertainty)
    # must bracket the estimate and come within a point of the truth.
    for key, tk in (("D1", "d1_true"), ("D2", "d2_true")):
        lo, hi = getattr(res, f"{key}_ci95")
        assert lo < getattr(res, f"{key}_percent") < hi
        assert lo - 1.0 <= t[tk] <= hi + 1.0
    # The raw J⁰ carries the 1 mm profile: the paper's indicators are far off.
    worst = max(abs(res.D1_paper_percent - t["d1_true"]), abs(res.D2_paper_percent - t["d2_true"]))
    assert worst > 10


def test_sample_cross_mril_is_a_deflection_line(sample_ils):
    """The cross MR-IL is positive (downward) between the abutments, vanishes at the
    ends and is of the order of the truth's deck deflection (J¹ < J⁰ at mid-span)."""
    for il, t in sample_ils.values():
        g, x = il.cross, il.cross_x
        L, d = il.bridge_length_m, il.spacing_m
        inner = (x > d + 1.5) & (x < L - 1.5)
        assert np.all(g[inner] > 0)
        assert abs(g[0]) < 1e-3 * g.max() and abs(g[-1]) < 1e-3 * g.max()
        assert 0.5 * t["j0_mid"] < g.max() < t["j0_mid"]
        assert np.argmax(g) == pytest.approx(np.argmin(abs(x - (L + d) / 2)), abs=40)
