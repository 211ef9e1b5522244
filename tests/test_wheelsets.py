"""The wheelsets' mass from the track the batches share (railopt.wheelsets).

Round trip on a synthetic record whose axles ride one profile on a track of known
compliance (r = profile + c ΔQ): the off-bridge fit returns c, and an analysis whose
dynamic loads are the true ones over κ returns κ c (the fit is linear in the loads). The
posterior against closed forms: two batches with equal priors and evidence split the
measured log-ratio, shrunk by the prior's share; a common factor on every compliance (a
stiffer track) moves nothing; one named unit's batches are moved alike; a track that
changed is refused.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from railopt.profiles import BatchProfiles, RunProfile
from railopt.vehicle_uncertainty import PHI_KEYS, VehicleUncertainty
from railopt.wheelsets import (
    MAX_PRIOR_Z,
    WHEELSET_MODEL_KAPPA,
    WheelsetEvidence,
    wheelset_evidence,
    wheelset_levels,
)

L, V, FS = 10.0, 25.0, 500.0
OFFSETS = np.array([0.0, 2.5, 19.0, 21.5])  # axles behind the first, m
MW = PHI_KEYS.index("m_w")


def _smooth(rng, t, f_lo, f_hi, n=40):
    f = rng.uniform(f_lo, f_hi, n)
    a, ph = rng.standard_normal(n), rng.uniform(0, 2 * np.pi, n)
    return (a[:, None] * np.sin(2 * np.pi * f[:, None] * t + ph[:, None])).sum(0)


def _profiles(c: float, kappa: float = 1.0, runs: int = 6, seed: int = 0) -> BatchProfiles:
    """Runs over one track (profile and compliance ``c``, m/N); the loads given to the
    analysis are the true ones over ``kappa``."""
    rng = np.random.default_rng(seed)
    xs = np.linspace(-80, 120, 4001)
    profile = 1e-3 * np.interp(xs, xs, _smooth(rng, xs / V, 0.3, 8.0) / 6)
    out = []
    for i in range(runs):
        t = np.arange(0, (60 + 2 * 40 + L) / V, 1 / FS)
        x = np.array([V * t - 40 - o for o in OFFSETS])
        dq = np.array([2e3 * _smooth(rng, t, 0.5, 15.0) for _ in OFFSETS])
        ap = np.interp(x, xs, profile) + c * dq
        out.append(
            RunProfile(f"run_{i:03d}.csv", t, x, ap, 0 * ap, ap, V, np.full(4, 1e5), dq / kappa)
        )
    return BatchProfiles(xs, tuple(out), "carriage")


def test_offbridge_fit_returns_the_tracks_compliance_and_scales_with_the_loads():
    c = 1.2e-8
    ev = wheelset_evidence(_profiles(c), L, 1800.0, band_hz=None)
    assert ev.compliance() == pytest.approx(c, rel=1e-6)
    assert ev.r2() == pytest.approx(1.0, abs=1e-9)
    heavy = wheelset_evidence(_profiles(c, kappa=1.1), L, 1800.0, band_hz=None)
    assert heavy.compliance() == pytest.approx(1.1 * c, rel=1e-6)


def _vehicle(c: float, sd=0.065, unit=None, jack=0.0, m_w=1800.0, share=0.005):
    """A batch's vehicle whose evidence has compliance ``c`` in every run, a jackknife
    variance near ``jack`` and its wheelsets' inertia ``share`` of the loads' energy."""
    cov = np.zeros((9, 9))
    cov[MW, MW] = sd**2
    n = 10
    eps = np.sqrt(jack * n / (n - 1)) * np.r_[np.ones(n // 2), -np.ones(n // 2)] if jack else 0
    sums = np.c_[np.ones(n), c * (1 + eps) * np.ones(n), np.ones(n), share * np.ones(n)]
    g = np.zeros(9)
    g[MW] = -m_w / (8000.0 + 1300.0 + m_w)  # the line as 1 / static load (load_gradient)
    return VehicleUncertainty(
        cov, unit, None, {"mid": g, "area": g},
        load_parts={"m_v": 8000.0, "m_b": 1300.0, "m_w": m_w},
        wheelset=WheelsetEvidence(sums),
    )  # fmt: skip


@settings(max_examples=40, deadline=None)
@given(st.floats(-0.15, 0.15), st.floats(0.02, 0.1), st.floats(0.2, 5.0), st.floats(1e-3, 0.05))
def test_two_batches_split_the_measured_ratio_shrunk_by_the_prior(r, sd, track, share):
    """ln c₁ − ln c₀ = r: with γ flat only the difference is measured, δ = μ₁ − μ₀ has
    prior variance 2 sd² and noise 2 σ² (σ = κ / √share), so E δ = r · 2sd² / (2sd² +
    2σ²), split evenly; a common factor on both compliances (the track) changes nothing."""
    c0 = 1e-8 * track
    wl = wheelset_levels([_vehicle(c0, sd, share=share), _vehicle(c0 * np.exp(r), sd, share=share)])
    s2 = WHEELSET_MODEL_KAPPA**2 / share
    delta = r * sd**2 / (sd**2 + s2)
    assert wl.mu == pytest.approx([-delta / 2, delta / 2], abs=1e-9)
    assert wl.cov[1, 1] - 2 * wl.cov[0, 1] + wl.cov[0, 0] == pytest.approx(
        2 * sd**2 * 2 * s2 / (2 * sd**2 + 2 * s2), rel=1e-6
    )
    # Applied unless the ratio is more than MAX_PRIOR_Z of its sds (2 sd² + 2 σ²): a
    # firm measurement and a tight prior refuse a large ratio (the track changed).
    assert wl.applied == (abs(r) <= MAX_PRIOR_Z * np.sqrt(2 * sd**2 + 2 * s2))
    P = 8000 + 1300 + 1800
    moved = P / (P + 1800 * (np.exp(delta / 2) - 1)) if wl.applied else 1.0
    assert wl.factors[1] == pytest.approx(moved, rel=1e-8)


def test_one_named_unit_is_moved_alike():
    """Two batches of one named unit share its m_w: whatever their compliances say, their
    wheelsets move together and D's ratio keeps none of it."""
    wl = wheelset_levels([_vehicle(1e-8, unit="u1"), _vehicle(1.1e-8, unit="u1")])
    assert wl.mu[0] == pytest.approx(wl.mu[1], abs=1e-6)
    assert wl.factors[0] == pytest.approx(wl.factors[1], rel=1e-6)
    assert wl.var_log([10]) == pytest.approx(0.0, abs=1e-10)


def test_a_changed_track_is_refused():
    """A compliance tripled (frozen ballast, a renewal) is no fleet's wheelsets: nothing is
    moved and the note says why. (Doubled is within MAX_PRIOR_Z of the sds the model gives
    two units' evidence at this inertia share: taken as wheelsets.)"""
    wl = wheelset_levels([_vehicle(1e-8), _vehicle(3e-8)])
    assert not wl.applied and wl.factors == (1.0, 1.0)
    assert "track changed" in wl.note


def test_the_batchs_own_runs_scatter_weakens_its_evidence():
    """A batch whose runs disagree (jackknife variance) is moved less."""
    firm = wheelset_levels([_vehicle(1e-8), _vehicle(1.1e-8)])
    loose = wheelset_levels([_vehicle(1e-8), _vehicle(1.1e-8, jack=0.05**2)])
    assert abs(loose.mu[1] - loose.mu[0]) < abs(firm.mu[1] - firm.mu[0])


def test_small_wheelset_inertia_is_weak_evidence():
    """The evidence is the inertia part of the loads: a batch whose wheelsets make a
    hundredth of a per cent of them (a slow train) is hardly moved by a 10 % ratio."""
    fast = wheelset_levels([_vehicle(1e-8), _vehicle(1.1e-8)])
    slow = wheelset_levels([_vehicle(1e-8, share=1e-4), _vehicle(1.1e-8, share=1e-4)])
    assert abs(slow.mu[1] - slow.mu[0]) < 0.25 * abs(fast.mu[1] - fast.mu[0])
    assert slow.applied  # weak, not refused, and said: κ / √s
    assert slow.evidence_sd == pytest.approx((WHEELSET_MODEL_KAPPA / 1e-2,) * 2, rel=1e-9)


def test_no_evidence_no_levels():
    v = _vehicle(1e-8)
    bare = VehicleUncertainty(v.joint, None, None, v.grad, load_parts=v.load_parts)
    assert wheelset_levels([v, bare]) is None
    assert wheelset_levels([v]) is None


def test_wheelset_masses_given_per_unit_stand():
    """Batches whose batch.json give their units' own wheelset masses (their analyses'
    m_w differ) are not moved: the given masses stand."""
    wl = wheelset_levels([_vehicle(1e-8, m_w=1800.0), _vehicle(1.1e-8, m_w=2000.0)])
    assert not wl.applied and wl.factors == (1.0, 1.0)
    assert "stand" in wl.note


def test_damage_moves_by_the_wheelsets_load_factors():
    """D of a batch against a baseline of another unit on its own track, whose compliance
    is 10 % lower: the lines move by P / P' of each (the posterior's μ), Eq 24 on them,
    and the interval narrows where the prior's m_w term is replaced by the posterior's.
    On another track nothing is moved."""
    from dataclasses import replace

    from test_damage import EI, L
    from test_influence import synthetic_batch

    from railopt.damage import damage
    from railopt.influence import mr_il

    h, d = (
        mr_il(synthetic_batch(n_runs=6, L=L, EI=EI * k, seed=s, profile_rms=1e-3,
                              profile_seed=7), L, site_id="s", n_boot=40)
        for k, s in ((1.0, 1), (0.92, 2))
    )  # fmt: skip
    vb, vh = _vehicle(1.1e-8), _vehicle(1.0e-8)
    plain = damage(d, [h])
    res = damage(replace(d, vehicle=vb), [replace(h, vehicle=vh)])
    wl = wheelset_levels([vb, vh])
    expect = 100 * (1 - (1 - plain.D1_percent / 100) * wl.factors[1] / wl.factors[0])
    # (to the equal-speed-parameter iteration's dependence on D itself)
    assert res.D1_percent == pytest.approx(expect, abs=1e-3)
    assert res.wheelsets["applied"] and res.wheelsets["batch_percent"] > 0
    w = res.wheelsets  # equal priors and evidence: μ split evenly
    assert np.log1p(w["baselines_percent"][0] / 100) == pytest.approx(
        -np.log1p(w["batch_percent"] / 100)
    )
    prior = damage(replace(d, vehicle=replace(vb, wheelset=None)), [replace(h, vehicle=vh)])
    width = lambda r: r.D1_ci95[1] - r.D1_ci95[0]  # noqa: E731
    assert width(res) < width(prior)
    elsewhere = replace(h, track_ap=-h.track_ap, vehicle=vh)  # another track's signature
    assert damage(replace(d, vehicle=vb), [elsewhere]).wheelsets is None


def test_a_track_that_does_not_deflect_gives_no_evidence():
    """A rigid track (c = 0: the axles' off-bridge APs agree) or loads that disagree in sign
    leave no positive compliance, so no evidence (never a NaN in D)."""
    assert wheelset_evidence(_profiles(0.0), L, 1800.0, band_hz=None) is None
