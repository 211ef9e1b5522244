"""Common-mode error of an analysis without the carriage body (half-car): identification
off the bridge and removal, on synthetic quasi-static APs over a simply supported beam."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from test_influence import beam_G, synthetic_batch

from railopt.errors import InputError
from railopt.influence import common_mode, mr_il, remove_common_mode
from railopt.profiles import BatchProfiles

L, EI, D = 15.0, 5e9, 2.56


def with_common_mode(P: BatchProfiles, a: float) -> BatchProfiles:
    """Both axles' APs plus ``ε(t) = a s(t)``, s the bogie's true mean AP in time (the
    quasi-static secondary-suspension error of a half-car, ``a = −k_s / (2 k_p)``)."""
    runs = []
    for r in P.runs:
        s = 0.5 * (r.ap_time[0] + r.ap_time[1])
        runs.append(replace(r, ap_time=r.ap_time + a * s))
    return BatchProfiles(P.grid, tuple(runs), P.analysis)


@pytest.fixture(scope="module")
def batches():
    P = synthetic_batch(n_runs=6, L=L, EI=EI, d=D, profile_rms=1e-3, seed=4)
    return P, with_common_mode(P, -0.15)


def test_identifies_and_removes_the_quasi_static_common_mode(batches):
    P, Pc = batches
    cm = common_mode(Pc, L)
    # ε = a s_true = a / (1 + a) s_measured, since s_measured = (1 + a) s_true.
    assert cm.a == pytest.approx(-0.15 / 0.85, rel=1e-2)
    assert abs(cm.b) < 5e-3
    assert cm.explained > 0.99
    back = remove_common_mode(Pc, cm)
    for r0, r1 in zip(P.runs, back.runs, strict=True):
        assert np.max(abs(r1.ap_time - r0.ap_time)) < 1e-2 * np.max(abs(r0.ap_time))


def test_no_common_mode_identifies_nothing(batches):
    P, _ = batches
    cm = common_mode(P, L)
    assert abs(cm.a) < 5e-3 and abs(cm.b) < 5e-3


@pytest.mark.slow
def test_correction_restores_the_cross_mril_and_leaves_the_raw_route(batches):
    P, Pc = batches
    kw = dict(routes=("raw", "cross"), n_boot=0, solver="numpy")
    ref = mr_il(P, L, **kw)
    bad = mr_il(Pc, L, **kw)
    fixed = mr_il(Pc, L, body_correction=True, **kw)
    xg = fixed.cross_x
    g_true = beam_G(xg, xg - D, L, EI)
    scale = np.max(g_true)
    err_bad = np.max(abs(bad.cross - g_true)) / scale
    err_fixed = np.max(abs(fixed.cross - g_true)) / scale
    err_ref = np.max(abs(ref.cross - g_true)) / scale
    assert err_bad > 0.2  # the profile leaks into the profile-free difference
    assert err_fixed < max(2 * err_ref, 0.03)
    # Same-time differences of the two axles do not see a common-mode error.
    assert np.allclose(fixed.j0, bad.j0, rtol=0, atol=1e-6 * np.max(abs(ref.j0)))
    assert fixed.common_mode is not None and bad.common_mode is None
    assert fixed.analysis == "halfcar"


def test_run_misfit_removes_a_per_run_body_oscillation():
    """A per-run 1.2 Hz common-mode oscillation (random phase) with equal loads: the run
    misfit leaves only its batch mean, so the off-bridge cross error drops."""
    P = synthetic_batch(n_runs=8, L=L, EI=EI, d=D, profile_rms=1e-3, common_mode=3e-4, seed=5)
    runs = [replace(r, axle_loads_N=np.full(2, 110e3)) for r in P.runs]
    P = BatchProfiles(P.grid, tuple(runs), P.analysis)
    kw = dict(routes=("raw", "cross"), n_boot=0, solver="numpy")
    bad = mr_il(P, L, **kw)
    fixed = mr_il(P, L, body_correction="run_misfit", **kw)
    assert fixed.cross_error_ratio < 0.5 * bad.cross_error_ratio
    assert np.allclose(fixed.j0, bad.j0, rtol=0, atol=1e-6 * np.max(abs(bad.j0)))
    with pytest.raises(InputError):
        mr_il(P, L, body_correction="nonsense", **kw)


def test_removing_a_common_mode_keeps_what_the_profiles_say_of_their_model(batches):
    """A half-car standing for a carriage's bogie without its body force
    (``complete_model=False``) stays so after either correction: the route rule reads it."""
    from railopt.influence import common_mode as cm_of
    from railopt.influence.commonmode import remove_run_common_mode

    _, P = batches
    P = replace(P, complete_model=False)
    assert remove_common_mode(P, cm_of(P, L)).complete_model is False
    assert remove_run_common_mode(P).complete_model is False
