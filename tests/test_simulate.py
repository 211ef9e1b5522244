"""Physics of the train–track–bridge simulator against closed forms and the vehicle model."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from railopt.newmark import forward_signals
from railopt.simulate.bridge import (
    BridgeParams,
    build_structure,
    deck_rigidity,
    eigenfrequencies,
    static_deflection,
    static_mril,
)
from railopt.simulate.coupled import StructureSolver, simulate_run, static_state
from railopt.simulate.fe import BandedSPD
from railopt.simulate.irregularity import Profile, spectrum, synthesize
from railopt.simulate.track import TrackParams, track_fields
from railopt.vehicles import HalfCar, parameter_sets

L20, EI20, M20 = 20.0, 35e9 * 0.33, 9.6e3


def bare_beam(span=L20, EI=EI20, mass=M20, element=0.25, deck_EI=None):
    br = BridgeParams(span=span, EI=EI, mass=mass, element=element, soil=None)
    ei = np.full(br.n_elements, EI) if deck_EI is None else deck_EI
    return br, build_structure(br, ei)


def track_bridge(x_min=-40.0, x_max=40.0, gp_sd=0.05, per_bay=2, element=0.3, seed=0, ei=None):
    br = BridgeParams(span=10.2, EI=6e9, mass=1.2e4, element=element)
    tr = TrackParams(gp_sd=gp_sd, elements_per_bay=per_bay)
    fields = track_fields(tr, x_min, x_max, np.random.default_rng(seed))
    deck = np.full(br.n_elements, br.EI) if ei is None else ei
    return br, build_structure(br, deck, tr, fields)


def unit_load_deflection(span, EI_el, x_load, x_out, n_gauss=5):
    """Deflection at x_out under a unit load at x_load by the unit-load theorem: ∫ M m / EI."""
    n = len(EI_el)
    le = span / n
    g, w = np.polynomial.legendre.leggauss(n_gauss)

    def moment(x, a):  # bending moment of a simply supported beam under a unit load at a
        return np.where(x <= a, x * (span - a) / span, a * (span - x) / span)

    total = 0.0
    for e in range(n):
        # Split at the kinks so that the Gauss rule integrates exact polynomials.
        cuts = sorted(
            {e * le, (e + 1) * le} | {c for c in (x_load, x_out) if e * le < c < (e + 1) * le}
        )
        for a, b in zip(cuts[:-1], cuts[1:], strict=False):
            x = 0.5 * (a + b) + 0.5 * (b - a) * g
            total += 0.5 * (b - a) * np.sum(w * moment(x, x_load) * moment(x, x_out)) / EI_el[e]
    return total


def test_bare_beam_point_load_closed_form():
    _, s = bare_beam()
    d = static_deflection(s, s.deck, L20 / 2, 1e5, L20 / 2)[0]
    assert d == pytest.approx(1e5 * L20**3 / (48 * EI20), rel=5e-3)


@settings(max_examples=15, deadline=None)
@given(
    damage=st.floats(0.0, 20.0),
    seed=st.integers(0, 10_000),
    a=st.floats(0.1, 0.9),
)
def test_damaged_deck_deflection_unit_load_theorem(damage, seed, a):
    """A deck with scattered element EI deflects as ∫ M m / EI (exact for beam elements)."""
    br = BridgeParams(span=10.2, EI=6e9, mass=1.2e4, element=0.3, soil=None)
    ei = deck_rigidity(br, damage, 0.05, np.random.default_rng(seed))
    s = build_structure(br, ei)
    x = a * br.span
    d = static_deflection(s, s.deck, x, 1.0, br.span / 2)[0]
    assert d == pytest.approx(unit_load_deflection(br.span, ei, x, br.span / 2), rel=5e-3)


def test_bridge_deck_in_track_model_is_the_beam():
    """With the track on it the deck still deflects as a simply supported beam (the track
    is no structural member: it changes the deck's deflection by well under 1 %)."""
    br, s = track_bridge(gp_sd=0.0)
    closed = 1e5 * br.span**3 / (48 * br.EI)
    d = static_deflection(s, s.deck, br.span / 2, 1e5, br.span / 2)[0]
    assert d == pytest.approx(closed, rel=1e-2)
    assert d < closed


def test_first_frequency_of_the_20m_beam():
    br, s = bare_beam()
    f1 = eigenfrequencies(s, 1)[0]
    assert f1 == pytest.approx(4.31, rel=1e-2)
    assert f1 == pytest.approx(br.first_frequency_hz(), rel=1e-3)


def test_bare_beam_mril_closed_form():
    _, s = bare_beam()
    m = static_mril(s, 101)
    x = m.x
    closed = x**2 * (L20 - x) ** 2 / (3 * EI20 * L20)
    assert np.max(np.abs(m.total - closed)) < 5e-3 * closed.max()
    assert m.mid() == pytest.approx(L20**3 / (48 * EI20), rel=5e-3)
    assert m.area() == pytest.approx(L20**4 / (90 * EI20), rel=5e-3)
    np.testing.assert_allclose(m.deck, m.total)


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 10_000), damage=st.floats(1.0, 15.0))
def test_damaged_mril_unit_load_theorem(seed, damage):
    br = BridgeParams(span=12.0, EI=8e9, mass=1e4, element=0.4, soil=None)
    ei = deck_rigidity(br, damage, 0.05, np.random.default_rng(seed))
    m = static_mril(build_structure(br, ei), 25)
    ref = np.array([unit_load_deflection(br.span, ei, x, x) for x in m.x])
    assert np.max(np.abs(m.total - ref)) < 5e-3 * ref.max()


def test_plain_track_static_deflection_beam_on_elastic_foundation():
    """Rail on discrete supports vs the continuous Winkler beam, P β / (2 k)."""
    tr = TrackParams(gp_sd=0.0)
    s = build_structure(None, None, tr, track_fields(tr, -30, 30, np.random.default_rng(0)))
    k_sup = 1 / (1 / tr.pad_k + 1 / tr.ballast_k + 1 / tr.subballast_k) / tr.sleeper_spacing
    beta = (k_sup / (4 * tr.rail_EI)) ** 0.25
    P = 1e5
    closed = P * beta / (2 * k_sup)
    on_sleeper = static_deflection(s, s.contact, 0.0, P, 0.0)[0]
    mid_bay = static_deflection(s, s.contact, 0.3, P, 0.3)[0]
    assert 0.5 * (on_sleeper + mid_bay) == pytest.approx(closed, rel=0.03)
    assert mid_bay > on_sleeper


def test_banded_solver_matches_dense():
    _, s = track_bridge(x_min=-10, x_max=20)
    A = s.K + 1e6 * s.M
    b = np.random.default_rng(1).standard_normal(s.n)
    x = BandedSPD(A).solve(b)
    np.testing.assert_allclose(A @ x, b, rtol=0, atol=1e-9 * np.abs(b).max())


def test_static_state_on_rigid_ground_carries_the_axle_loads():
    veh = parameter_sets()["table4"].system()
    _, s = bare_beam()
    q, u, z, P = static_state(
        StructureSolver(s, 1e-3), veh, [-30, -32.56, -49, -51.56], Profile.flat()
    )
    np.testing.assert_allclose(P, veh.axle_loads(), rtol=1e-12)
    np.testing.assert_allclose(z, 0.0, atol=1e-15)
    assert np.abs(q).max() == 0.0


def halfcar_table2():
    return HalfCar(m_s=32e3, I_s=61.6 * 32e3, K=0.73e6, C=7.5e3, D=8.5)


def quasi_static_line(solver, vehicle, x1, profile):
    return np.array(
        [static_state(solver, vehicle, x - vehicle.axle_offsets_m, profile)[2] for x in x1]
    )


def test_slow_crossing_of_the_bare_beam_follows_the_static_line():
    _, s = bare_beam()
    veh = halfcar_table2().system()
    solver = StructureSolver(s, 1e-3)
    x0, speed = -2.0, 1.0
    n_out = int((L20 + 17 + 4) / speed * 1000)
    rec = simulate_run(solver, veh, Profile.flat(), speed, x0, n_out, substeps=1)
    k = np.arange(0, n_out, 500)
    ref = quasi_static_line(solver, veh, x0 + speed * rec.time_s[k], Profile.flat())
    assert np.max(np.abs(rec.wheel_m[k] - ref)) < 0.02 * np.abs(ref).max()
    assert np.abs(ref).max() > 1e-3  # the beam does deflect (about 9 mm)


@pytest.mark.slow
def test_slow_crossing_of_track_and_bridge_follows_the_static_line():
    veh = parameter_sets()["table4"].system()
    L = float(veh.axle_offsets_m[-1])
    x0 = -6.0
    _, s = track_bridge(x_min=x0 - L - 8, x_max=10.2 + L + 10)
    solver = StructureSolver(s, 1e-3)
    prof = synthesize(x0 - L - 10, 10.2 + L + 12, np.random.default_rng(3))
    speed = 1.0
    n_out = int((10.2 + L + 8) / speed * 1000)
    rec = simulate_run(solver, veh, prof, speed, x0, n_out, substeps=1)
    k = np.arange(0, n_out, 400)
    ref = quasi_static_line(solver, veh, x0 + speed * rec.time_s[k], prof)
    assert np.max(np.abs(rec.wheel_m[k] - ref)) < 0.02 * np.abs(ref).max()


def run_short(per_bay=2, element=0.3, substeps=2, seconds=1.6, speed=30.0):
    veh = parameter_sets()["table4"].system()
    L = float(veh.axle_offsets_m[-1])
    x0 = -25.0
    _, s = track_bridge(
        x_min=x0 - L - 10, x_max=x0 + speed * seconds + 10, per_bay=per_bay, element=element, seed=4
    )
    solver = StructureSolver(s, 1e-3 / substeps)
    prof = synthesize(x0 - L - 15, x0 + speed * seconds + 15, np.random.default_rng(5))
    return veh, simulate_run(solver, veh, prof, speed, x0, int(seconds * 1000) + 1, substeps)


def rel_rms(a, b):
    return np.sqrt(np.mean((a - b) ** 2)) / np.sqrt(np.mean(b**2))


def test_signals_follow_from_the_wheel_displacements():
    """The forward model of the sprung vehicle over the wheel displacements gives the
    simulated bogie signals: exactly with the simulator's wheel rates, within 1 % RMS
    with rates by finite differences of the 1 kHz record (as an analysis would)."""
    veh, rec = run_short(seconds=1.0)
    r = rec.wheel_m - rec.wheel_m[0]
    exact = forward_signals(veh, r, rec.wheel_rate, 1e-3)
    approx = forward_signals(veh, r, np.gradient(r, 1e-3, axis=0), 1e-3)
    for c in veh.channels:
        assert rel_rms(exact[c], rec.signals[c]) < 0.01
        assert rel_rms(approx[c], rec.signals[c]) < 0.01


def test_convergence_in_time_step_and_element_length():
    _, base = run_short()
    _, fine = run_short(per_bay=4, element=0.15, substeps=4)
    for c, x in base.signals.items():
        assert rel_rms(fine.signals[c], x) < 0.02, c
    assert rel_rms(fine.wheel_m, base.wheel_m) < 0.02


def test_record_starts_in_static_equilibrium():
    veh, rec = run_short(seconds=0.2)
    assert rec.signals["bogie1_pitch_rate"][0] == 0.0
    assert rec.signals["bogie2_pitch_rate"][0] == 0.0
    np.testing.assert_allclose(rec.contact_N[0], veh.axle_loads(), rtol=0.01)


def test_spectrum_shapes_and_band_rms():
    om = np.array([0.1, 1.0, 5.0])
    s = spectrum("german-low", om)
    assert np.all(np.diff(s) < 0)
    assert spectrum("german-high", om)[0] / s[0] == pytest.approx(1.080e-6 / 4.032e-7)
    rms = [synthesize(0, 3000, np.random.default_rng(i), rms=1e-3).r.std() for i in range(8)]
    assert np.mean(rms) == pytest.approx(1e-3, rel=0.1)


def test_profile_band_limits():
    p = synthesize(0, 2000, np.random.default_rng(0), wavelength_min=2.0, wavelength_max=20.0)
    f = np.fft.rfftfreq(len(p.r), p.x[1] - p.x[0])
    power = np.abs(np.fft.rfft(p.r)) ** 2
    outside = (f > 1 / 1.9) | ((f < 1 / 21) & (f > 0))
    assert power[outside].sum() < 1e-20 * power.sum() + 1e-30
    assert Profile.flat()(np.array([3.0, 7.0])).tolist() == [0.0, 0.0]


def test_gaussian_process_covariance():
    from railopt.simulate.track import gaussian_process

    x = np.arange(300) * 0.6
    g = np.array([gaussian_process(x, 0.05, 6.0, np.random.default_rng(i)) for i in range(1500)])
    assert g.std() == pytest.approx(0.05, rel=0.05)
    lag = 10  # 6 m: one correlation length
    rho = np.mean([np.corrcoef(g[:, i], g[:, i + lag])[0, 1] for i in (50, 150, 250)])
    assert rho == pytest.approx(np.exp(-0.5), abs=0.05)


def test_window_of_track_around_the_vehicle_is_exact_enough():
    """Holding the track more than 10 m from the vehicle changes nothing that matters."""
    veh = parameter_sets()["table4"].system()
    L = float(veh.axle_offsets_m[-1])
    x0, speed, seconds = -70.0, 35.0, 3.0
    _, s = track_bridge(x_min=x0 - L - 10, x_max=x0 + speed * seconds + 10, seed=6)
    prof = synthesize(x0 - L - 15, x0 + speed * seconds + 15, np.random.default_rng(7))
    n_out = int(seconds * 1000) + 1
    windowed = StructureSolver(s, 5e-4)
    whole = StructureSolver(s, 5e-4, pad=1e4)
    a = simulate_run(windowed, veh, prof, speed, x0, n_out, 2)
    b = simulate_run(whole, veh, prof, speed, x0, n_out, 2)
    assert len(windowed._windows) > 3 and len(whole._windows) == 1
    for c in veh.channels:
        assert rel_rms(a.signals[c], b.signals[c]) < 1e-3
    assert np.abs(a.wheel_m - b.wheel_m).max() < 1e-7
