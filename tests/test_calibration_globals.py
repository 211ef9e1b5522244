"""Batch-level calibration of the global properties (railopt.calibration.globals).

A synthetic rigid-track carriage batch on a broadband profile (1-40 m) whose true
globals are 5 % off the batch.json reference (alternating signs), four runs at different
speeds and body masses: the joint fit must recover the globals much closer than the
reference is.
"""

from dataclasses import replace

import numpy as np
import pytest
from conftest import carriage_meta, random_profile, wheel_inputs
from hypothesis import given, settings
from hypothesis import strategies as st

from railopt.batch import read_batch, write_batch
from railopt.calibration.globals import (
    GLOBAL_BAND_FACTOR,
    calibrate_globals,
    global_band_options,
    rebuild,
)
from railopt.calibration.problem import ProblemOptions
from railopt.calibration.transcription import build_problem
from railopt.newmark import forward_signals
from railopt.vehicles import HalfCar, parameter_sets

KEYS = ("k_p", "c_p", "k_s", "c_s", "m_b", "I_b")
FACTORS = dict(zip(KEYS, (1.05, 0.95, 1.05, 0.95, 1.05, 0.95), strict=True))


def _profile(x, start=-120.0, ramp=20.0):
    """Random profile with a smooth lead-in from zero (every run starts at rest)."""
    p, dp = random_profile(x, lam_min=1.0, lam_max=40.0, seed=3)
    s = np.clip((x - start) / ramp, 0.0, 1.0)
    w, dw = s * s * (3 - 2 * s), 6 * s * (1 - s) / ramp
    return p * w, dp * w + p * dw


def _batch(folder, fs=200.0, start=-120.0, after_s=1.5):
    ref = parameter_sets()["table4"]
    true = replace(ref, **{k: getattr(ref, k) * f for k, f in FACTORS.items()})
    runs, meta_runs, loc = {}, [], []
    for i, (v, dm) in enumerate(
        zip((15.0, 21.0, 27.0, 33.0), (0.95, 1.04, 1.0, 0.97), strict=True)
    ):
        veh = replace(true, m_v=ref.m_v * dm, I_v=ref.I_v * dm)
        sysm = veh.system()
        entry = -start / v  # every run starts at the same place, on zero profile
        t = np.arange(int((entry + after_s) * fs)) / fs
        r, rd = wheel_inputs(sysm, _profile, t, v, start)
        sig = forward_signals(sysm, r, rd, 1 / fs)
        fname = f"run_{i:03d}.csv"
        runs[fname] = {"time_s": t} | {c: sig[c] for c in sysm.channels}
        meta_runs.append({"file": fname, "speed_gps_mps": v, "bridge_entry_time_s": entry})
        loc.append((veh.m_v, veh.I_v, v))
    meta = carriage_meta(ref, fs, meta_runs)
    write_batch(folder, meta, runs)
    return read_batch(folder), true, np.array(loc)


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    batch, true, loc = _batch(tmp_path_factory.mktemp("glob") / "batch")
    props, info = calibrate_globals(batch)
    return batch, true, loc, props, info


def test_rebuild_with_reference_globals_is_the_built_problem(tmp_path):
    batch, _, _ = _batch(tmp_path / "b")
    prob = build_problem(batch)
    again = rebuild(prob, batch, dict(batch.vehicle.global_))
    th = prob.start()
    np.testing.assert_allclose(again.residuals(th), prob.residuals(th), rtol=1e-10, atol=1e-12)


def test_globals_recovered(fitted):
    batch, true, _, props, info = fitted
    # The reference is 5 % off every key. On a broadband profile (1-40 m) the band of the
    # global fit (twice the bogie pitch frequency) holds the bogie's modes: stiffnesses and
    # the bogie mass and inertia within 2 %, the dampers within 5 %, and much closer than
    # the reference.
    for k in KEYS:
        err = props.global_[k] / getattr(true, k) - 1
        tol = 0.05 if k in ("c_p", "c_s") else 0.02
        assert abs(err) < tol, (k, err, info)
        if k not in ("c_p", "c_s"):
            assert abs(err) < 0.5 * abs(1 / FACTORS[k] - 1)
    # geometry and the unfitted m_w are untouched
    for k in ("L_b", "L_v", "m_w"):
        assert props.global_[k] == batch.vehicle.global_[k]
    assert info["objective"] < info["objective_start"]


def test_the_local_band_misses_the_bogie_mass(fitted):
    """The local calibration's band (2 m) stops below the bogie modes: there the fit
    trades m_b and I_b for the others (why the global fit has its own band)."""
    batch, true, _, _, _ = fitted
    props, _ = calibrate_globals(batch, problem_options=ProblemOptions())
    err = [abs(props.global_[k] / getattr(true, k) - 1) for k in ("m_b", "I_b")]
    assert max(err) > 0.04


def test_locals_and_speeds_after_global_fit(fitted):
    _, _, loc, props, _ = fitted
    th = np.array([[r.local["m_v"], r.local["I_v"], r.speed_mps] for r in props.runs])
    np.testing.assert_allclose(th[:, 2], loc[:, 2], rtol=2e-3)
    np.testing.assert_allclose(th[:, 0], loc[:, 0], rtol=0.03)


@given(
    m_s=st.floats(500.0, 5000.0),
    I_s=st.floats(200.0, 5000.0),
    K=st.floats(1e5, 1e7),
    D=st.floats(0.5, 2.0),
)
@settings(max_examples=25, deadline=None)
def test_natural_frequencies_of_a_half_car_are_the_closed_form(m_s, I_s, K, D):
    """Bounce √(2K/m) and pitch √(2K D²/I) of a rigid body on two springs."""
    f = HalfCar(m_s=m_s, I_s=I_s, K=K, C=0.0, D=D).system().natural_frequencies_hz()
    expected = np.sort([np.sqrt(2 * K / m_s), np.sqrt(2 * K * D**2 / I_s)]) / (2 * np.pi)
    np.testing.assert_allclose(f, expected, rtol=1e-9)


def test_global_band_reaches_twice_the_highest_mode(tmp_path):
    """The globals' objective holds the bogie modes: cut-off 2 × the highest natural
    frequency at the slowest speed, never narrower than the local calibration's."""
    batch = _batch(tmp_path / "b")[0]
    opt = global_band_options([batch])
    f_max = parameter_sets()["table4"].system().natural_frequencies_hz()[-1]
    v_min = min(r.speed_gps_mps for r in batch.runs)
    assert f_max > 10.0  # Table 4's bogie pitch
    assert v_min / opt.min_wavelength_m == pytest.approx(GLOBAL_BAND_FACTOR * f_max, rel=1e-9)
    assert opt.min_wavelength_m <= ProblemOptions().min_wavelength_m
