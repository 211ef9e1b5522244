"""The alarm rule (railopt/monitor.py): its limit, run lengths, delays, the chart."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from railopt import monitor as m

Z90 = 1.281552  # the normal 90 % quantile


def test_limit_gives_the_stated_arl0_by_markov_chain():
    h = m.limit_for_arl(m.LAMBDA, m.ARL0)
    assert m.arl(m.LAMBDA, h) == pytest.approx(m.ARL0, rel=1e-4)
    # the chain has converged in its number of states
    assert m.arl(m.LAMBDA, h, states=800) == pytest.approx(m.ARL0, rel=2e-3)
    assert h == pytest.approx(0.921, abs=2e-3)


def test_limit_gives_the_stated_arl0_by_monte_carlo():
    """4000 simulated in-control histories: the mean run length is 370 within 3
    standard errors (about 6 batches each)."""
    mean, se = m.average_run_length(0.0, n_sims=4000, seed=1)
    assert abs(mean - m.ARL0) < 3 * se
    assert 4 < se < 8


@pytest.mark.parametrize("shift", [1.0, 2.0])
def test_monte_carlo_agrees_with_the_chain_out_of_control(shift):
    mean, se = m.average_run_length(shift, n_sims=4000, seed=2)
    assert abs(mean - m.arl(m.LAMBDA, m.limit_for_arl(), shift)) < 4 * se


@pytest.mark.parametrize("offset", [0.5, 1.0])
def test_shifted_limit_holds_arl0_at_the_offset(offset):
    """The limit set for a shared offset: by the chain and by Monte Carlo, a site whose
    baselines are that far off still waits ARL0 batches on average; below it longer."""
    h = m.limit_for_arl(m.LAMBDA, m.ARL0, offset)
    assert h > m.limit_for_arl()
    assert m.arl(m.LAMBDA, h, offset) == pytest.approx(m.ARL0, rel=1e-4)
    mean, se = m.average_run_length(offset, n_sims=3000, h=h, seed=5)
    assert abs(mean - m.ARL0) < 3 * se
    assert m.arl(m.LAMBDA, h, 0.0) > 3 * m.ARL0


def test_shared_offset_and_its_limit_in_false_alarms():
    """A shared offset of the baselines raises a healthy site's false alarms over a year
    far above the nominal chart's; the limit set for it brings them back below that of
    the chart with no shared error."""
    nominal = m.false_alarm_probability(52, n_sims=3000, seed=6)
    rho = 0.6
    naive = m.false_alarm_probability(52, n_sims=3000, seed=6, offset_sd=rho)
    h = m.limit_for_arl(m.LAMBDA, m.ARL0, Z90 * rho)
    set_for_it = m.false_alarm_probability(52, n_sims=3000, seed=6, h=h, offset_sd=rho)
    assert naive > 2 * nominal
    assert set_for_it < nominal


@pytest.mark.parametrize("h", [0.921, 1.6])
def test_detectable_step_is_seen_within_four_batches(h):
    """The step the status reports as seen within 4 batches: 4 by the chain, by Monte
    Carlo within its error; a wider limit needs a larger step."""
    shift = m.detectable_shift(h)
    assert m.arl(m.LAMBDA, h, shift) == pytest.approx(m.DETECT_BATCHES, rel=1e-6)
    mean, se = m.average_run_length(shift, n_sims=4000, h=h, seed=7)
    assert abs(mean - m.DETECT_BATCHES) < 4 * se + 0.05
    assert m.detectable_shift(h + 0.3) > shift


@pytest.mark.parametrize(("h", "offset_sd", "batches"), [(0.921, 0.0, 52), (1.6, 0.6, 26)])
def test_false_alarm_chance_is_the_run_length_distribution(h, offset_sd, batches):
    """The chain's chance of an alarm within n batches, over the baselines' offset by
    quadrature, against Monte Carlo of the same histories (its 4 standard errors); it
    grows with n, and with no offset it is near the geometric 1 − (1 − 1/ARL)ⁿ (the
    chart starts at Z = 0, so a little below it)."""
    chance = m.false_alarm_chance(h, offset_sd, batches)
    mc = m.false_alarm_probability(batches, 20000, h=h, offset_sd=offset_sd, seed=3)
    assert abs(chance - mc) < 4 * np.sqrt(mc * (1 - mc) / 20000)
    assert m.false_alarm_chance(h, offset_sd, 2 * batches) > chance
    if offset_sd == 0:
        geometric = 1 - (1 - 1 / m.arl(m.LAMBDA, h)) ** batches
        assert 0.8 * geometric < chance < geometric


def test_chart_splits_the_shared_part():
    """With τ of a batch's total σ shared, z is on the independent part
    √(σ² − τ²), and the limit is set for the offset z₀.₉ · τ / σ_ind; a higher guarantee
    sets it higher."""
    base = m.in_control([0.0, 0.5, -0.5])
    ci = [(-5.0 * m.Z95, 5.0 * m.Z95)] * 4  # σ 5 points
    c = m.chart([0.0, 4.0, 0.0, 8.0], ci, base, baseline_sd=[3.0, 3.0, None, 3.0])
    assert c.shared_sd_percent == 3.0
    assert c.sd_percent == pytest.approx([4.0] * 4)
    assert c.z == pytest.approx([0.0, 1.0, 0.0, 2.0])
    assert c.offset == pytest.approx(Z90 * 0.75)
    strict = m.chart([0.0, 4.0, 0.0, 8.0], ci, base, [3.0] * 4, guarantee=0.99)
    assert strict.offset == pytest.approx(2.326348 * 0.75) and strict.limit > c.limit
    assert c.limit == pytest.approx(m.limit_for_arl(m.LAMBDA, m.ARL0, c.offset), abs=1e-5)
    assert c.detectable_percent == pytest.approx(4.0 * m.detectable_shift(round(c.limit, 4)))
    assert m.chart([], [], base).detectable_percent is None
    assert c.false_alarm_chance(52) == pytest.approx(
        m.false_alarm_chance(c.limit, 0.75, 52), abs=1e-3
    )
    assert m.chart([], [], base).false_alarm_chance() is None
    # a batch's shared part is at most its whole sd (then it has only the floor of its own)
    most = m.chart([1.0], [(-1.0, 1.0)], base, baseline_sd=[9.0])
    assert most.shared_sd_percent == pytest.approx(base.batch_sd((-1.0, 1.0)))
    assert most.sd_percent == pytest.approx([m.SD_FLOOR_PERCENT])
    # no shared part known: the baselines' own scatter s / √n stands for it
    plain = m.chart([0.0], [None], base)
    assert plain.shared_sd_percent == pytest.approx(0.5 / np.sqrt(3))


@settings(max_examples=40, deadline=None)
@given(
    st.lists(st.floats(-10, 10), min_size=2, max_size=4),
    st.lists(
        st.tuples(st.floats(-20, 20), st.floats(0.0, 10.0), st.none() | st.floats(0.0, 8.0)),
        min_size=1,
        max_size=12,
    ),
)
def test_chart_parts_are_bounded(healthy, batches):
    """Whatever the intervals and shared parts: each batch's own sd is between the floor
    and its whole sd, the shared part between 0 and the largest whole sd, the limit at
    least the nominal one."""
    base = m.in_control(healthy)
    d1 = [d for d, _, _ in batches]
    ci = [(d - w, d + w) for d, w, _ in batches]
    c = m.chart(d1, ci, base, [t for _, _, t in batches])
    whole = np.array([base.batch_sd(x) for x in ci])
    assert np.all(c.sd_percent >= m.SD_FLOOR_PERCENT - 1e-12)
    assert np.all(c.sd_percent <= whole + 1e-9)
    assert 0.0 <= c.shared_sd_percent <= whole.max() + 1e-9
    assert c.limit >= m.limit_for_arl() - 1e-6 and np.all(np.isfinite(c.z))


def test_detection_delay_and_false_alarms():
    """A sudden 6-point loss at σ = 1 point is caught at once (but for the few histories
    with a false alarm in the 10 batches before it); at σ = 3 points within a few
    batches; a healthy 52-week history alarms about 1 − exp(−52/370) of the time."""
    loss = m.loss_history(30, 10, "sudden", 6.0)
    fast = m.detection_delays(loss, 1.0, n_sims=1000)
    assert np.mean(fast == 0) > 0.9 and np.mean(fast < 0) < 0.05 and fast.max() <= 1
    slow = m.detection_delays(loss, 3.0, n_sims=2000)
    assert 1 <= np.median(slow) <= 4
    p = m.false_alarm_probability(52, n_sims=4000, seed=3)
    assert p == pytest.approx(1 - np.exp(-52 / m.ARL0), abs=0.03)


def test_loss_history_kinds():
    assert list(m.loss_history(5, 2, "gradual", 1.5)) == [0, 0, 1.5, 3.0, 4.5]
    assert list(m.loss_history(4, 1, "sudden", 5.0)) == [0, 5, 5, 5]
    with pytest.raises(ValueError):
        m.loss_history(4, 1, "sideways", 1.0)


def test_batch_sd_takes_the_largest_part():
    base = m.in_control([0.4, -0.4])
    assert base.n == 2 and base.mean_percent == 0.0
    s = base.sd_percent * np.sqrt(1.5)
    assert base.batch_sd(None) == pytest.approx(s)
    assert base.batch_sd((0.0, 10 * m.Z95)) == pytest.approx(5.0)  # the interval wins
    one = m.in_control([0.0])  # one baseline: no scatter; the floor or the interval
    assert one.sd_percent is None and one.batch_sd(None) == m.SD_FLOOR_PERCENT


def test_chart_alarms_and_stays_on():
    base = m.in_control([0.0, 0.0, 0.0])
    d1 = [0.1, -0.2, 0.0, 4.0, 4.2, 0.0]
    c = m.chart(d1, [(x - 1.0, x + 1.0) for x in d1], base)
    assert c.alarm_index == 3  # 4 points at σ 0.51: z 7.8, Z 1.57 > h
    assert c.statistic[3] > c.limit
    quiet = m.chart([0.1, -0.2, 0.3], [None] * 3, base)
    assert quiet.alarm_index is None
    assert m.chart([], [], base).alarm_index is None
