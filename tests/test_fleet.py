"""Batches of a fleet: each from another unit, whose globals differ from the reference.

Checks against physics and the independent samples: scaling every mass, stiffness and
damping of the vehicle leaves its accelerations unchanged, so the line moves as 1/(static
axle load) along that direction; the variance algebra of the intervals; and D on the two
independent samples, whose batches come from different units (short-culvert) or from one
(sample-bridge, said with ``unit_id``), with intervals that hold the truth.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import replace

import numpy as np
import pytest
from conftest import SAMPLES
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from railopt.batch import read_batch
from railopt.damage import METHOD_SD_LOG, widened
from railopt.errors import BatchError
from railopt.vehicle_uncertainty import (
    PHI_KEYS,
    VehicleUncertainty,
    pooled_variance,
    ratio_variance,
)

CULVERT = SAMPLES.parent / "short-culvert"


def _truth(folder):
    t = json.loads((folder / "truth.json").read_text())
    return t["d1_true"], t["d2_true"]


@pytest.fixture(scope="session")
def culvert_assessment():
    from railopt.assess import assess, assessment_json

    pairs = [(str(CULVERT / b), read_batch(CULVERT / b)) for b in ("healthy", "later")]
    return assessment_json(assess(pairs, workers=2))


@pytest.fixture(scope="session")
def one_unit_assessment(tmp_path_factory):
    """sample-bridge's two batches, which one unit recorded, saying so (``unit_id``)."""
    from railopt.assess import assess, assessment_json

    root = tmp_path_factory.mktemp("one-unit")
    pairs = []
    for b in ("healthy", "later"):
        shutil.copytree(SAMPLES / b, root / b)
        meta = json.loads((root / b / "batch.json").read_text())
        meta["vehicle"]["unit_id"] = "unit-7"
        (root / b / "batch.json").write_text(json.dumps(meta))
        pairs.append((str(root / b), read_batch(root / b)))
    return assessment_json(assess(pairs, workers=2))


@pytest.mark.slow
def test_other_units_intervals_hold_the_truth_and_say_why(culvert_assessment):
    """short-culvert: two units, no unit_id, the later one's wheelsets 15 % heavier. The
    track both ran on measures the wheelsets against each other (railopt.wheelsets): the
    later ones come out heavier, and D moves toward the truth (13.26 / 13.03 without, 1.95
    / 1.92 high). The rest of the units' load levels comes from the priors, so the
    interval must be wide enough to hold the truth, and assessment.json says so."""
    later = culvert_assessment["batches"][1]
    d1, d2 = _truth(CULVERT / "later")
    assert later["D1_ci95"][0] <= d1 <= later["D1_ci95"][1]
    assert later["D2_ci95"][0] <= d2 <= later["D2_ci95"][1]
    assert 0 < later["D1_percent"] - d1 < 1.5 and 0 < later["D2_percent"] - d2 < 1.5
    wheels = later["wheelsets"]
    # True: the later unit's wheelsets are 14.9 % heavier; the prior keeps most of it back,
    # the evidence being as uncertain as fresh units show (docs/seeds.md).
    assert wheels["applied"] and wheels["batch_percent"] - wheels["baselines_percent"][0] > 3
    assert "vehicle_note" in later and later["vehicle_sd_percent"][0] > 1.0
    assert later["vehicle"]["unit"] is None


@pytest.mark.slow
def test_one_named_unit_cancels_its_load_level(one_unit_assessment):
    """sample-bridge with unit_id: the unit's globals are fitted on both batches, so its
    load level cancels in D: within 0.5 points of the truth with a narrow interval, the
    method's floor (±1.96 METHOD_SD_LOG) and at most 1.5 points from the runs (6 a batch,
    the two batches resampled independently)."""
    later = one_unit_assessment["batches"][1]
    d1, d2 = _truth(SAMPLES / "later")
    assert abs(later["D1_percent"] - d1) < 0.5 and abs(later["D2_percent"] - d2) < 0.5
    assert later["D1_ci95"][0] <= d1 <= later["D1_ci95"][1]
    assert later["D2_ci95"][0] <= d2 <= later["D2_ci95"][1]
    floor = 2 * 1.96 * 100 * METHOD_SD_LOG * (1 - d1 / 100)
    assert floor < later["D1_ci95"][1] - later["D1_ci95"][0] < floor + 1.5
    assert later["vehicle"]["unit"] == "unit-7"


@pytest.mark.slow
def test_uniform_vehicle_scaling_moves_the_line_as_one_over_the_static_load():
    """Scaling every mass, stiffness and damping by one factor leaves the bogie signals
    unchanged, so the APs are too, and the line (deflection / static load) scales as the
    inverse of the load's part that scales: a step of ln(1.02) in every key but m_w moves
    ln(line) by −(1 − m_w / P) times it, and one in m_w alone by −m_w / P, with
    P = m_v/4 + m_b/2 + m_w per axle (the model of the intervals, ``load_gradient``)."""
    from railopt.calibration import calibrate
    from railopt.influence import mr_il
    from railopt.profiles import profile_batch
    from railopt.vehicle_uncertainty import load_gradient, perturbed

    batch = read_batch(SAMPLES / "healthy")
    props = calibrate(batch, method="lsq").properties
    L = batch.site.bridge_length_m

    def line(p, lam=None):  # without the dynamic loads' compliance term (held, it would not scale)
        return mr_il(profile_batch(batch, p, "carriage"), L, routes=("cross",), n_boot=0,
                     dynamic_loads=False, lam=lam)  # fmt: skip

    il = line(props)
    lam = {k: il.lam[k] for k in ("cross", "raw")}
    s0 = np.array([il.lines["cross"].mid, il.lines["cross"].area])
    model = load_gradient(props)["mid"]
    for keys in ([k for k in PHI_KEYS if k != "m_w"], ["m_w"]):
        step = np.array([0.02 if k in keys else 0.0 for k in PHI_KEYS])
        moved = line(perturbed(props, step), lam).lines["cross"]
        change = np.log(np.array([moved.mid, moved.area]) / s0) / 0.02
        expect = float(model @ (step / 0.02))
        assert change == pytest.approx([expect, expect], abs=0.01)


def _vu(cov, g, unit=None, member=None):
    return VehicleUncertainty(cov, unit, member, {"mid": g, "area": g})


#: A factor of a 9 × 9 covariance and a sensitivity vector (ln φ of PHI_KEYS).
FACTOR = arrays(np.float64, (9, 9), elements=st.floats(-1, 1))
GRADIENT = arrays(np.float64, 9, elements=st.floats(-3, 3))


@settings(max_examples=30, deadline=None)
@given(FACTOR, GRADIENT, GRADIENT)
def test_ratio_variance_algebra(a, g_d, g_h):
    """Independent units add their variances; a batch against itself cancels; a batch
    against a baseline of its own unit with the same sensitivities cancels the shared
    globals."""
    cov = a @ a.T * 1e-4
    d, h = _vu(cov, g_d), _vu(cov, g_h)
    expect = g_d @ cov @ g_d + g_h @ cov @ g_h
    assert ratio_variance(d, [h], [10], "mid") == pytest.approx(expect, rel=1e-9, abs=1e-15)
    assert ratio_variance(d, [d], [10], "mid") == pytest.approx(0.0, abs=1e-15)
    # one unit, batches outside its fit: the globals (first seven) shared
    du, hu = _vu(cov, g_d, "u"), _vu(cov, g_d, "u")
    shared = g_d[:7] @ cov[:7, :7] @ g_d[:7]
    assert ratio_variance(du, [hu], [10], "mid") == pytest.approx(
        max(2 * (g_d @ cov @ g_d - shared), 0.0), rel=1e-9, abs=1e-12
    )
    assert ratio_variance(d, [None], [10], "mid") is None
    # the baselines' own part: what is left of the ratio without the batch's vehicle
    assert pooled_variance([h], [10], "mid") == pytest.approx(g_h @ cov @ g_h, rel=1e-9, abs=1e-15)
    two = pooled_variance([h, _vu(cov, g_h)], [10, 30], "mid")
    assert two == pytest.approx((0.25**2 + 0.75**2) * (g_h @ cov @ g_h), rel=1e-9, abs=1e-15)
    # another unit's batch cancels nothing of it; one of the baseline's own unit its globals
    assert pooled_variance([h], [10], "mid", d) == pytest.approx(g_h @ cov @ g_h, abs=1e-15)
    own = pooled_variance([hu], [10], "mid", du)
    assert own == pytest.approx(max(g_d @ cov @ g_d - shared, 0.0), rel=1e-9, abs=1e-12)


@settings(max_examples=50, deadline=None)
@given(
    st.floats(-20, 40),
    st.floats(0.01, 5),
    st.floats(0.01, 5),
    st.floats(0, 0.01),
)
def test_widened_interval_holds_the_bootstrap_one(d, lo, hi, var):
    """Adding the vehicle's variance never narrows an interval, and none leaves it as is."""
    ci = (d - lo, d + hi)
    w = widened(d, ci, var)
    assert w[0] <= ci[0] + 1e-9 and w[1] >= ci[1] - 1e-9
    assert widened(d, ci, None) == ci and widened(d, ci, 0.0) == ci


def test_unit_id_is_read_and_checked(tmp_path):
    """``vehicle.unit_id`` (FORMAT.md): read as a string; an empty or non-string one is a
    one-line error naming batch.json."""
    shutil.copytree(SAMPLES / "healthy", tmp_path / "b")
    path = tmp_path / "b" / "batch.json"
    meta = json.loads(path.read_text())
    assert read_batch(tmp_path / "b").vehicle.unit_id is None
    for value, ok in (("unit-3", "unit-3"), (12, "12"), ("", None), ([1], None), (True, None)):
        meta["vehicle"]["unit_id"] = value
        path.write_text(json.dumps(meta))
        if ok is None:
            with pytest.raises(BatchError, match="batch.json.*unit_id"):
                read_batch(tmp_path / "b")
        else:
            assert read_batch(tmp_path / "b").vehicle.unit_id == ok


def test_a_failed_unit_fit_is_said_not_swallowed(monkeypatch, capsys):
    """When a unit's joint calibration fails its batches fall back to their own fits, and
    stderr says so (it used to go on with the reference globals without a word)."""
    import railopt.calibration.globals as glob
    from railopt.assess import fleet_globals_or_empty
    from railopt.calibration.problem import CalibrationError

    def fail(*a, **k):
        raise CalibrationError("no off-bridge track to calibrate on")

    monkeypatch.setattr(glob, "calibrate_fleet_globals", fail)
    batch = read_batch(SAMPLES / "healthy")
    batch = replace(batch, vehicle=replace(batch.vehicle, unit_id="u1"))
    pairs = [("a", batch), ("b", batch)]
    monkeypatch.setattr(
        "railopt.calibration.calibrate", lambda b, **k: type("C", (), {"properties": None})()
    )
    assert fleet_globals_or_empty(pairs) == {}
    err = capsys.readouterr().err
    assert "joint calibration failed" in err and "no off-bridge track" in err
    assert len(err.strip().splitlines()) == 1


def _unit_vu(log_globals, parts):
    return VehicleUncertainty(
        np.zeros((9, 9)), None, 0, {}, log_globals=dict(log_globals), load_parts=dict(parts)
    )


_GLOBALS = {"k_p": 2.5e6, "c_p": 7e3, "k_s": 8.5e5, "c_s": 1.6e4, "m_b": 2.6e3, "I_b": 1.4e3}


@settings(max_examples=40, deadline=None)
@given(st.floats(-0.05, 0.05), st.floats(0.6, 1.6), st.floats(2e4, 4.5e4), st.floats(2e4, 4.5e4))
def test_one_unit_at_two_levels_compares_deflections(ln_s, ratio, mv_d, mv_h):
    """A batch whose fit is its baseline's vehicle scaled by s (every global, the body
    masses with it; the wheelsets the prior's in both) is taken as one unit, and after
    the level match the ratio of the two lines is that of the deflections (line × P): s
    is gone, whatever the body masses of the two batches."""
    from railopt.unit_match import UNIT_KEYS, match_levels

    logs = {k: float(np.log(_GLOBALS[k])) for k in UNIT_KEYS}
    m_w = 1800.0
    h = _unit_vu(logs, {"m_v": mv_h / 4, "m_b": _GLOBALS["m_b"] / 2, "m_w": m_w})
    s = np.exp(ln_s)
    d = _unit_vu({k: v + ln_s for k, v in logs.items()},
                 {"m_v": s * mv_d / 4, "m_b": s * _GLOBALS["m_b"] / 2, "m_w": m_w})  # fmt: skip
    match = match_levels(d, [h], [10, 8])
    assert match is not None and match.rms == pytest.approx(0.0, abs=1e-12)
    # true deflections δ; the fits' lines are δ / P_fit; the true loads are one unit's
    p_true_d, p_true_h = mv_d / 4 + _GLOBALS["m_b"] / 2 + m_w, mv_h / 4 + _GLOBALS["m_b"] / 2 + m_w
    line_d = ratio * p_true_d / sum(d.load_parts.values())
    line_h = 1.0 * p_true_h / sum(h.load_parts.values())
    corrected = (line_d * match.factors[0]) / (line_h * match.factors[1])
    # What is left: the common level's error (the baseline's fit, moved by the batch's
    # share of the runs) acts on both lines, but not on their wheelsets, whose share of
    # the load differs with the body masses.
    share = [(p - m_w) / p for p in (p_true_d, p_true_h)]
    bound = 10 / 18 * abs(ln_s) * abs(share[0] - share[1]) * 1.05 + 1e-12
    assert abs(np.log(corrected / ratio)) <= bound


@settings(max_examples=40, deadline=None)
@given(arrays(np.float64, 6, elements=st.floats(-1.0, 1.0)))
def test_two_units_are_not_one(eps):
    """Two units whose globals differ property by property by a few per cent (an RMS of
    2 % or more about their common factor) are never taken as one; named units never."""
    from railopt.unit_match import SAME_UNIT_RMS, UNIT_KEYS, level_gap, match_levels

    dev = eps - eps.mean()
    if np.sqrt(np.mean(dev**2)) < 1e-3:
        return
    dev = 0.02 * dev / np.sqrt(np.mean(dev**2))
    logs = {k: float(np.log(_GLOBALS[k])) for k in UNIT_KEYS}
    other = {k: logs[k] + 0.01 + float(e) for k, e in zip(UNIT_KEYS, dev, strict=True)}
    parts = {"m_v": 8000.0, "m_b": 1300.0, "m_w": 1800.0}
    u, rho = level_gap(other, logs)
    assert u == pytest.approx(0.01, abs=1e-12) and rho == pytest.approx(0.02, rel=1e-9)
    assert (
        rho > SAME_UNIT_RMS
        and match_levels(_unit_vu(other, parts), [_unit_vu(logs, parts)], [5, 5]) is None
    )
    named = replace(_unit_vu(logs, parts), unit="u1")
    assert match_levels(named, [_unit_vu(logs, parts)], [5, 5]) is None


def test_a_halfcar_standing_for_a_carriage_is_never_put_at_one_level():
    """for_batch without ``matchable`` (a half-car analysing a carriage's bogie: its own
    model error is several points) carries no log-globals, so no level match."""
    from railopt.properties import Properties, RunProperties
    from railopt.unit_match import match_levels
    from railopt.vehicle_uncertainty import for_batch

    glob = dict(_GLOBALS, m_w=1800.0)
    props = Properties("carriage", glob, (RunProperties("r", {"m_v": 3.2e4, "I_v": 2e6}, 30.0),))
    a, b = (for_batch(np.zeros((9, 9)), None, 0, props, matchable=m) for m in (True, False))
    assert a.log_globals and not b.log_globals and a.load_parts == b.load_parts
    assert match_levels(a, [a], [5, 5]) is not None and match_levels(b, [a], [5, 5]) is None


@settings(max_examples=40, deadline=None)
@given(FACTOR, GRADIENT, GRADIENT)
def test_sigma_points_recover_a_linear_lines_gradient(a, g_mid, g_area):
    """For a line whose ln s is linear in ln φ, the sigma points give its gradient back
    (a full-rank posterior) and so the posterior's variance of ln s, gᵀ Σ g, exactly."""
    from railopt.vehicle_uncertainty import line_gradient

    cov = 1e-3 * (a @ a.T + 0.1 * np.eye(9))
    calls = []

    def stats_at(step):
        calls.append(step)
        return {"mid": -2e-9 * np.exp(g_mid @ step), "area": 3e-8 * np.exp(g_area @ step)}

    grad = line_gradient(stats_at, cov)
    assert len(calls) == 18  # ± along each of the nine axes
    for g, want in ((grad["mid"], g_mid), (grad["area"], g_area)):
        assert g == pytest.approx(want, abs=1e-8)
        assert g @ cov @ g == pytest.approx(want @ cov @ want, rel=1e-9, abs=1e-15)


def test_unrefined_batch_takes_the_lines_own_sensitivities():
    """With the refinement off, a batch is analysed with its fit's own properties: its
    vehicle uncertainty then carries the line's sigma-point sensitivities, not only the
    static loads' shares (finite, with a positive variance of each statistic)."""
    from railopt.assess import analyse_batch

    path = CULVERT / "later"
    an = analyse_batch(str(path), read_batch(path), calibrate_globals=True, refine=False)
    vu = an.influence.vehicle
    assert vu.sensitivity == "line"
    assert vu.to_json()["sensitivity_from"] == "line"
    for what in ("mid", "area"):
        g = vu.grad[what]
        assert np.all(np.isfinite(g))
        assert g @ vu.cov @ g > 0


def test_no_line_sensitivities_without_a_posterior_or_a_cross_line():
    """A failed fit's covariance (NaN) or a batch without a cross line keeps the loads'
    model: nothing is evaluated, the uncertainty is returned as it was."""
    from types import SimpleNamespace

    from railopt.vehicle_uncertainty import line_sensitivities

    g = np.full(9, -0.1)
    nan = _vu(np.full((9, 9), np.nan), g)
    finite = _vu(np.eye(9) * 1e-4, g)
    with_cross = SimpleNamespace(lines={"cross": None}, lam={})
    without = SimpleNamespace(lines={"bridge": None}, lam={})
    assert line_sensitivities(None, None, with_cross, nan) is nan
    assert line_sensitivities(None, None, without, finite) is finite


def _halfcar_with_the_carriages_masses_within(folder, points, masses="calibrated"):
    """Assess a sample's two batches with the half-car and the carriage's masses (or
    ``masses``); check its later batch's D1, D2 within ``points`` of the truth and its
    intervals holding it; the result and the later batch's row of assessment.json."""
    from railopt.assess import assess, assessment_json

    pairs = [(str(folder / b), read_batch(folder / b)) for b in ("healthy", "later")]
    result = assess(pairs, model="halfcar", halfcar_masses=masses, workers=2)
    later = assessment_json(result)["batches"][1]
    d1, d2 = _truth(folder / "later")
    assert abs(later["D1_percent"] - d1) < points and abs(later["D2_percent"] - d2) < points
    assert later["D1_ci95"][0] <= d1 <= later["D1_ci95"][1]
    assert later["D2_ci95"][0] <= d2 <= later["D2_ci95"][1]
    return result, later


@pytest.mark.slow
def test_halfcar_with_the_carriages_masses_on_one_unnamed_unit():
    """sample-bridge as given (one unit, not named): its batches are taken as one unit by
    their fits and share one joint fit, so the half-car standing for the carriage's bogie
    with the carriage's masses reads within 2 points (issue 16's target; measured 8.30 /
    8.53 against 9.27 / 9.05; each batch its own fit: 6.35 / 5.53), its interval holding
    the truth."""
    from railopt.assess import INFERRED_UNIT

    result, later = _halfcar_with_the_carriages_masses_within(SAMPLES, 2.0)
    assert result.batches[1].analysis.batch.vehicle.unit_id.startswith(INFERRED_UNIT)
    assert "one_unit" in later


@settings(max_examples=40, deadline=None)
@given(
    st.lists(st.floats(-0.05, 0.05), min_size=2, max_size=4),
    arrays(np.float64, 6, elements=st.floats(-1.0, 1.0)),
)
def test_one_units_batches_at_any_levels_are_grouped_two_units_apart(levels, eps):
    """Batches of one unit, each at its own load level (every global scaled by one factor),
    form one group; a second unit whose globals differ from the first's by a few per cent
    property by property forms its own; a lone batch none."""
    from railopt.unit_match import UNIT_KEYS, infer_units

    # a second unit: 3 % up and down property by property, and up to 1 % more each
    dev = 0.03 * np.array([1, -1, 1, -1, 1, -1]) + 0.01 * eps
    other = {k: _GLOBALS[k] * float(np.exp(e)) for k, e in zip(UNIT_KEYS, dev, strict=True)}
    members = [(f"a{i}", {k: v * float(np.exp(u)) for k, v in _GLOBALS.items()})
               for i, u in enumerate(levels)]  # fmt: skip
    lone = {k: v * (1.03 if k == "k_p" else 0.97) for k, v in _GLOBALS.items()}
    members += [("b0", other), ("b1", {k: 1.01 * v for k, v in other.items()}), ("c", lone)]
    groups = infer_units(members)
    assert tuple(f"a{i}" for i in range(len(levels))) in groups
    assert ("b0", "b1") in groups
    assert all("c" not in g for g in groups)


def test_halfcar_with_the_carriages_masses_across_two_units():
    """short-culvert (its later batch from another unit): the half-car standing for the
    carriage's bogie, with the carriage's masses and its refined ratios, reads within 2
    points (issue 16's target; measured 12.09 / 11.68 against 11.31 / 11.11; with the
    fit's unrefined ratios 14.43 / 14.72), its interval holding the truth, and the
    refinement is reported for it."""
    later = _halfcar_with_the_carriages_masses_within(CULVERT, 2.0)[1]
    assert later["refinement"]["applied"] and later["refinement"]["shown"]


@pytest.mark.slow
@pytest.mark.parametrize("folder", [SAMPLES, CULVERT], ids=["sample-bridge", "short-culvert"])
def test_site_mean_halfcar_within_the_papers_four_points(folder):
    """The paper's half-car (Section 6.2: the site's mean body masses) with its unit's
    globals and the ratios the carriage's two bogies pin: within the paper's 4 points
    on both samples, its interval holding the truth (measured: sample-bridge 11.21 /
    11.57 against 9.27 / 9.05; short-culvert 12.84 / 11.94 against 11.31 / 11.11, 15.15
    / 15.66 with the unrefined ratios)."""
    _halfcar_with_the_carriages_masses_within(folder, 4.0, masses="site-mean")
