"""Damage indicators (Eq 24): profile bias, track-compliance bias and their removal."""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats
from test_influence import synthetic_batch

from railopt.damage import (
    GLS_ABOVE,
    NoBaselineError,
    baseline_variance,
    best_route,
    damage,
    eq24,
    few_runs,
    gls_margin,
    speed_slope,
)
from railopt.errors import InputError, RailoptError
from railopt.influence import mr_il
from railopt.influence.line import Line

L, EI = 15.0, 5e9


def pair(loss, n_runs=6, **kw):
    """MR-ILs of a healthy batch and of one with ``loss`` (fraction) of EI, same site."""
    h = synthetic_batch(n_runs=n_runs, L=L, EI=EI, seed=1, **kw)
    d = synthetic_batch(n_runs=n_runs, L=L, EI=EI * (1 - loss), seed=2, **kw)
    return (mr_il(b, L, site_id="s", n_boot=40) for b in (h, d))


def _coverage(n_runs: int, trials: int = 400, boot: int = 200, seed: int = 0):
    """Coverage of D's interval, raw percentile and :func:`few_runs`, where the statistic
    is the mean of n normal per-run values in the batch and in its baseline (true D 9.09 %)."""
    rng = np.random.default_rng(seed)
    true = float(eq24(1.0, 1.1))
    raw = fixed = 0
    for _ in range(trials):
        x, y = 1.1 + 0.05 * rng.standard_normal(n_runs), 1.0 + 0.05 * rng.standard_normal(n_runs)
        bx = x[rng.integers(0, n_runs, (boot, n_runs))].mean(axis=1)
        by = y[rng.integers(0, n_runs, (boot, n_runs))].mean(axis=1)
        reps = eq24(by, bx)
        ci = (np.percentile(reps, 2.5), np.percentile(reps, 97.5))
        raw += ci[0] <= true <= ci[1]
        lo, hi = few_runs(float(eq24(y.mean(), x.mean())), ci, bx, by, n_runs, [n_runs])
        fixed += lo <= true <= hi
    return raw / trials, fixed / trials


@pytest.mark.parametrize("n_runs", [5, 10])
def test_few_run_intervals_hold_95_percent(n_runs):
    """A percentile bootstrap over 5 runs holds the truth ~86 % of the time (its variance
    is (n − 1)/n of the mean's, its quantile normal); widened, the nominal 95 %."""
    raw, fixed = _coverage(n_runs)
    assert raw < fixed
    assert 0.92 <= fixed <= 0.98


@pytest.mark.parametrize(("n_runs", "k"), [(5, 2), (10, 3)])
def test_baseline_variance_is_that_of_the_pooled_mean(n_runs, k):
    """The shared part of D's error: the variance of the pooled baselines' statistic, a
    run-weighted mean of k batches of n normal runs (relative sd 5 %): 0.05² / (k n) on
    average over many baselines, from each one's bootstrap replicates."""
    rng = np.random.default_rng(4)
    got = []
    for _ in range(300):
        y = 1.0 + 0.05 * rng.standard_normal((k, n_runs))
        idx = rng.integers(0, n_runs, (400, k, n_runs))
        reps = np.take_along_axis(y[None].repeat(400, 0), idx, axis=2).mean(axis=(1, 2))
        got.append(baseline_variance(reps, [n_runs] * k))
    assert np.mean(got) == pytest.approx(0.05**2 / (k * n_runs), rel=0.12)
    assert baseline_variance(reps, [n_runs] * k, 1e-4) == pytest.approx(got[-1] + 1e-4)
    assert baseline_variance([], [n_runs] * k, 1e-4) == 1e-4  # no replicates: the floor


@settings(max_examples=20, deadline=None)
@given(st.integers(2, 60), st.integers(1, 5))
def test_gls_margin_shrinks_to_one_with_runs(n_runs, n_batches):
    """The F margin is above 1 and falls towards it as the runs behind the spreads grow."""
    group = [type("G", (), {"n_runs": n_runs})()] * n_batches
    more = [type("G", (), {"n_runs": 4 * n_runs})()] * n_batches
    assert gls_margin(group) > gls_margin(more) > 1.0


@settings(max_examples=20, deadline=None)
@given(st.floats(1e-10, 1e-7), st.floats(0.0, 0.5))
def test_eq24_is_the_loss_of_stiffness_for_a_scaled_line(j, loss):
    assert eq24(j, j / (1 - loss)) == pytest.approx(100 * loss, abs=1e-9)


@pytest.mark.slow
def test_profile_bias_and_its_removal():
    """A 1 mm RMS profile makes the paper's D wrong by many points; the profile-free
    cross MR-IL gives the loss of EI within half a point."""
    h, d = pair(0.10, profile_rms=1e-3)
    res = damage(d, [h])
    assert res.route == "cross"
    assert abs(res.D1_percent - 10) < 0.5 and abs(res.D2_percent - 10) < 0.5
    paper_err = max(abs(res.D1_paper_percent - 10), abs(res.D2_paper_percent - 10))
    assert paper_err > 2 and paper_err > 5 * max(abs(res.D1_percent - 10), 0.1)
    assert res.D1_ci95[0] <= res.D1_percent <= res.D1_ci95[1]


@pytest.mark.slow
def test_paper_indicators_right_without_profile():
    h, d = pair(0.05)
    res = damage(d, [h])
    assert res.D1_paper_percent == pytest.approx(5, abs=0.5)
    assert res.D2_paper_percent == pytest.approx(5, abs=0.5)
    assert res.by_route["bridge"][0] == pytest.approx(5, abs=0.5)


def test_track_compliance_bias_and_its_removal():
    """Compliance under the wheel (not scaled by EI) shrinks the paper's D by the share
    it has of J⁰; the bridge part (compliance removed) and the cross route do not."""
    c_t = 4.7e-9
    h, d = pair(0.10, compliance=c_t)
    res = damage(d, [h])
    jm = L**3 / (48 * EI)
    expected_paper = 100 * (1 - (jm + c_t) / (jm / 0.9 + c_t))
    assert res.D1_paper_percent == pytest.approx(expected_paper, abs=0.7)
    assert res.D1_paper_percent < 8.5
    for route in ("bridge", "cross"):
        d1, d2 = res.by_route[route]
        assert d1 == pytest.approx(10, abs=1.0) and d2 == pytest.approx(10, abs=1.0)


def test_healthy_against_itself_and_pooled_baselines():
    h, d = pair(0.05, noise=2e-6)
    res = damage(h, [h])
    assert abs(res.D1_percent) < 1e-9 and abs(res.D2_percent) < 1e-9
    res2 = damage(d, [h, h])
    assert res2.D1_percent == pytest.approx(damage(d, [h]).D1_percent)
    assert res2.n_baseline_runs == 2 * h.n_runs
    lo, hi = res2.D2_ci95
    assert lo < res2.D2_percent < hi and hi - lo > 0


def test_no_baseline_is_a_clear_error():
    il = mr_il(synthetic_batch(n_runs=2), L, site_id="culvert-A", n_boot=0, routes=("raw",))
    with pytest.raises(NoBaselineError) as exc:
        damage(il, [])
    msg = str(exc.value)
    assert isinstance(exc.value, RailoptError) and exc.value.exit_status == 2
    assert "culvert-A" in msg and "baseline" in msg and "\n" not in msg


def test_baseline_of_another_site_or_span_is_refused():
    # the checks come before any route is used: the raw line is enough
    a = mr_il(synthetic_batch(n_runs=2), L, site_id="A", n_boot=0, routes=("raw",))
    b = dataclasses.replace(a, site_id="B")
    with pytest.raises(InputError, match="site"):
        damage(a, [b])
    c = mr_il(synthetic_batch(n_runs=2, L=12.0), 12.0, site_id="A", n_boot=0, routes=("raw",))
    with pytest.raises(InputError, match="span"):
        damage(a, [c])


def test_best_route_rule_uses_bridge_part_without_a_cross_line():
    il = mr_il(synthetic_batch(n_runs=2, L=20.0, d=17.0, pre=40), 20.0, n_boot=0, routes=("raw",))
    assert best_route(il) == "bridge"
    assert np.isfinite(damage(il, [il]).D1_percent)


@settings(max_examples=25, deadline=None)
@given(st.floats(0.0, 0.3), st.floats(0.0, 0.02), st.floats(5.0, 40.0))
def test_equal_speed_parameter_recovers_the_static_loss(loss, beta, v):
    """If the statistic grows with the speed parameter α = v / (2 f₁ L) along a line,
    s(α) = s₀ (1 + b α), and f₁ ∝ √EI, a damaged bridge at speed v reads like the healthy
    one at v / √(1 − D), scaled by 1/(1 − D): the comparison at equal α undoes it."""
    from railopt.damage import _equal_alpha

    s0 = 1e-8
    h = s0 * (1 + beta * v)
    d = s0 / (1 - loss) * (1 + beta * v / np.sqrt(1 - loss))
    rel_slope = beta / (1 + beta * v)  # per m/s, relative to the statistic at v
    assert float(_equal_alpha(h, d, rel_slope, v)) == pytest.approx(100 * loss, abs=1e-6)
    assert float(_equal_alpha(h, d, 0.0, v)) == pytest.approx(float(eq24(h, d)))


def test_baselines_on_another_track_are_set_aside():
    """Two healthy baselines, one on the batch's own track: only that one is used."""
    from railopt.damage import same_track

    own = synthetic_batch(n_runs=3, L=L, EI=EI, seed=1, profile_rms=1e-3, profile_seed=7)
    other = synthetic_batch(n_runs=3, L=L, EI=EI, seed=3, profile_rms=1e-3, profile_seed=8)
    dam = synthetic_batch(
        n_runs=3, L=L, EI=EI * 0.9, seed=2, profile_rms=1e-3, profile_seed=7, compliance=0.0
    )
    i_own, i_other, i_dam = (mr_il(b, L, site_id="s", n_boot=20) for b in (own, other, dam))
    assert same_track(i_own, i_dam) is True
    assert same_track(i_other, i_dam) is False
    res = damage(i_dam, [i_other, i_own])
    assert res.same_track_baselines is True
    assert res.n_baseline_runs == i_own.n_runs


@pytest.mark.slow
def test_common_mode_error_switches_to_gls_cross_route():
    """An error common to both axles (a half-car analysis's missing body force) ruins the
    profile-free route by ordinary least squares; weighted by the off-bridge error
    covariance (GLS) it does not, nor does the weights route, which separates the 1 mm
    profile from the deflection by the runs' load spread. The route rule sees the error
    (ratio above GLS_ABOVE) and switches to the GLS cross route."""
    kw = dict(profile_rms=1e-3, common_mode=3e-4, n_runs=8)
    h = synthetic_batch(L=L, EI=EI, seed=1, **kw)
    d = synthetic_batch(L=L, EI=EI * 0.9, seed=2, **kw)
    ih, idd = (mr_il(b, L, site_id="s", n_boot=20) for b in (h, d))
    assert idd.cross_error_ratio > GLS_ABOVE
    res = damage(idd, [ih])
    assert res.route == "cross-gls"
    assert res.D1_percent == pytest.approx(10, abs=1.0)
    assert res.D2_percent == pytest.approx(10, abs=1.0)
    assert res.by_route["weights"][0] == pytest.approx(10, abs=1.0)
    assert abs(res.by_route["cross"][1] - 10) > 3 * abs(res.D2_percent - 10)


@pytest.mark.parametrize("span", [4.0, 6.0])
def test_short_span_keeps_the_profile_free_route(span):
    """A culvert shorter than twice the bogie's axle spacing (L − d < L/2): the cross
    MR-IL still exists and is free of the 1 mm profile, which the weights and bridge
    lines are not; the rule keeps it and D is the loss of EI. (On simulated 3-5 m spans
    the earlier rule, which required L − d ≥ L/2, fell to the weights route: 6-19
    points off, against 0.3-3.9 by the cross route.)"""
    kw = dict(n_runs=6, L=span, profile_rms=1e-3, noise=2e-6)
    EI_s = 1.0e9
    h = synthetic_batch(EI=EI_s, seed=1, **kw)
    d = synthetic_batch(EI=EI_s * 0.9, seed=2, **kw)
    ih, idd = (mr_il(b, span, site_id="s", n_boot=40) for b in (h, d))
    res = damage(idd, [ih])
    assert res.route in ("cross", "cross-gls")
    assert res.D1_percent == pytest.approx(10, abs=1.0)
    assert res.D2_percent == pytest.approx(10, abs=1.0)


def test_baselines_of_the_batchs_own_unit_are_used_at_its_load_level():
    """Two baselines, one recorded by the batch's unit (its fit at another load level:
    every global and the body masses 1.5 % higher) and one by another unit: only the
    first is used, and the batch's line is moved by the ratio of its static axle loads
    at one level (railopt.unit_match), nothing else."""
    from dataclasses import replace

    from railopt.unit_match import UNIT_KEYS
    from railopt.vehicle_uncertainty import VehicleUncertainty

    h, d = pair(0.08)
    base = {"k_p": 2.5e6, "c_p": 7e3, "k_s": 8.5e5, "c_s": 1.6e4, "m_b": 2.6e3, "I_b": 1.4e3}
    rng = np.random.default_rng(3)

    def vu(logs, parts):
        grad = {"mid": np.zeros(9), "area": np.zeros(9)}
        return VehicleUncertainty(np.zeros((9, 9)), None, 0, grad, log_globals=logs,
                                  load_parts=parts)  # fmt: skip

    logs_a = {k: float(np.log(base[k])) for k in UNIT_KEYS}
    logs_b = {k: v + 0.05 * rng.standard_normal() for k, v in logs_a.items()}
    parts = {"m_v": 8000.0, "m_b": 1300.0, "m_w": 1800.0}
    s = 1.015
    d_parts = {"m_v": s * 8000.0, "m_b": s * 1300.0, "m_w": 1800.0}
    d_vu = vu({k: v + np.log(s) for k, v in logs_a.items()}, d_parts)
    own, other = replace(h, vehicle=vu(logs_a, parts)), replace(h, vehicle=vu(logs_b, parts))
    res = damage(replace(d, vehicle=d_vu), [other, own])
    assert res.n_baseline_runs == h.n_runs and res.one_unit_rms_percent == pytest.approx(
        0, abs=1e-9
    )
    plain = damage(d, [h])
    # at one level (the run-weighted mean: equal runs, half way) the batch's loads are
    # s^½ (m_v + m_b) + m_w and the baseline's s^½ (...) + m_w: the lines' ratio moves by
    f_d = sum(d_parts.values()) / (np.sqrt(s) * 9300.0 + 1800.0)
    f_h = sum(parts.values()) / (np.sqrt(s) * 9300.0 + 1800.0)
    expect = 100 * (1 - (1 - plain.D1_percent / 100) * f_h / f_d)
    assert res.D1_percent == pytest.approx(expect, abs=0.05)
    assert abs(res.D1_percent - plain.D1_percent) > 0.5  # the correction is there


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31), st.integers(4, 30), st.floats(-0.02, 0.02))
def test_speed_slope_and_its_error_are_one_batchs_regression(seed, n, beta):
    """One batch: the slope of its runs' relative statistic on speed and its standard
    error are ordinary linear regression's (scipy.stats.linregress, n − 2 dof)."""
    rng = np.random.default_rng(seed)
    v = rng.uniform(20.0, 40.0, n)
    y = 1e-9 * (1 + beta * (v - v.mean()) + 0.03 * rng.standard_normal(n))
    z = np.zeros(0)
    line = Line(np.zeros(1), np.zeros(1), 1e-9, 1e-9, z, z, run_mid=y, run_area=y)
    b, se = speed_slope([SimpleNamespace(lines={"cross": line}, speeds_mps=v)], "cross", "mid")
    ref = stats.linregress(v, y / y.mean() - 1.0)
    assert b == pytest.approx(ref.slope, rel=1e-9, abs=1e-12)
    assert se == pytest.approx(ref.stderr, rel=1e-9)
