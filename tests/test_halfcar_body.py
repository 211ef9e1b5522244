"""Half-car analysis of a carriage's bogie 1: the body force from the delayed record."""

import numpy as np
import pytest
from conftest import make_batch, random_profile, wheel_inputs

from railopt.apparent_profile import band_relative_error
from railopt.batch import read_batch
from railopt.profiles import profile_batch, trailing_from_leading
from railopt.properties import default_properties
from railopt.vehicles import parameter_sets

#: Longest wavelength compared, m: shorter than the body modes' v/f (1.2-1.4 Hz at
#: 30 m/s: 21-25 m), where the delayed copy of bogie 1 is not bogie 2.
LAM_MAX = 10.0


def _errors(tmp_path, body):
    folder = make_batch(tmp_path / body, n_runs=1, seconds=6.0, fs=500.0, seed=3)
    batch = read_batch(folder)
    prof = profile_batch(batch, default_properties(batch), "halfcar", halfcar_body=body)
    run = prof.runs[0]
    # The wheel inputs make_batch drove the carriage with (run 0: 30 m/s from x = 0).
    carriage = parameter_sets()["table4"].system()
    r, _ = wheel_inputs(carriage, lambda x: random_profile(x, seed=3), run.t, 30.0, 0.0)
    # In time at 30 m/s, uniform: 1 m to LAM_MAX, past the start where bogie 2's copy is
    # still empty.
    dx = 30.0 / batch.sample_rate_hz
    late = run.t > 2.0
    err = [band_relative_error(r[late, h], run.ap_time[h, late], dx, 1.0, LAM_MAX) for h in (0, 1)]
    return prof, max(err)


def test_delayed_body_recovers_the_profile_the_bare_half_car_misses(tmp_path):
    """Forward carriage over a known profile (rigid track), inverse with the half-car of
    bogie 1: the bare 2-DOF half-car (paper, Table 6) misses the body's force on the
    bogie; the body driven by bogie 1's record and its delayed copy puts it back."""
    bare, e_bare = _errors(tmp_path, "none")
    delayed, e_delayed = _errors(tmp_path, "delayed")
    assert not bare.complete_model and delayed.complete_model
    assert bare.runs[0].ap_time.shape[0] == delayed.runs[0].ap_time.shape[0] == 2
    assert e_bare > 0.05  # the missing body force is no small error...
    assert e_delayed < 0.1 * e_bare  # ...and the delayed body removes nearly all of it


def test_trailing_from_leading_is_a_pure_delay():
    t = np.arange(1000) / 100.0
    sig = {"bogie1_acc": np.sin(t), "bogie1_pitch_rate": np.cos(t)}
    out = trailing_from_leading(sig, t, 0.5)
    assert out["bogie2_acc"][t < 0.5] == pytest.approx(0.0)
    late = t >= 0.5
    assert out["bogie2_acc"][late] == pytest.approx(np.sin(t[late] - 0.5), abs=1e-3)
    assert out["bogie2_pitch_rate"][late] == pytest.approx(np.cos(t[late] - 0.5), abs=1e-3)
    assert out["bogie1_acc"] is sig["bogie1_acc"]
