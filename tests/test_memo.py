"""The content-keyed memos: a changed input is computed afresh, the same one is served,
and the zero-phase filter is scipy's to the last bit."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal as ss
from conftest import SAMPLES
from hypothesis import given, settings
from hypothesis import strategies as st

from railopt.apparent_profile import _STATES, measured_states
from railopt.memo import Memo, content_key
from railopt.vehicles import parameter_sets
from railopt.zerophase import sosfiltfilt


def test_content_key_sees_every_change():
    a = np.arange(6.0)
    k = content_key(a, 1.0, "x")
    assert k == content_key(a.copy(), 1.0, "x")
    b = a.copy()
    b[3] += 1e-15 * 3
    assert content_key(b, 1.0, "x") != k  # one bit of one sample
    assert content_key(a.reshape(2, 3), 1.0, "x") != k  # the shape
    assert content_key(a.astype(np.float32), 1.0, "x") != k  # the dtype
    assert content_key(a, 1.0 + 1e-12, "x") != k
    assert content_key(a, 1.0, "y") != k
    with pytest.raises(TypeError):
        content_key(object())


def test_memo_is_bounded_and_recomputes_what_it_dropped():
    calls = []
    memo = Memo(2)

    def f(v):
        return lambda: calls.append(v) or v

    assert [memo.get(k, f(k)) for k in ("a", "b", "a", "c", "b")] == list("abacb")
    assert calls == ["a", "b", "c", "b"]  # "a" served once; "b" was dropped by "c"
    assert len(memo) == 2


def _signals(seed, n=400):
    rng = np.random.default_rng(seed)
    return {f"bogie{b}_{c}": rng.standard_normal(n) for b in (1, 2) for c in ("acc", "pitch_rate")}


def test_measured_states_change_with_the_signals():
    veh = parameter_sets()["table4"].system()
    sig = _signals(1)
    _STATES.clear()
    _, u1, v1, a1 = measured_states(veh, sig, 1e-3)
    _, u2, *_ = measured_states(veh, {k: x.copy() for k, x in sig.items()}, 1e-3)
    assert u2 is u1 and len(_STATES) == 1  # same content: served
    assert not u1.flags.writeable
    sig["bogie2_pitch_rate"][200] += 1e-9  # one sample of one channel
    _, u3, *_ = measured_states(veh, sig, 1e-3)
    assert u3 is not u1 and not np.array_equal(u3, u1) and len(_STATES) == 2
    _, u4, *_ = measured_states(veh, sig, 2e-3)  # another dt
    assert not np.array_equal(u4, u3)


def test_run_speeds_change_with_the_properties():
    from dataclasses import replace

    from railopt.batch import read_batch
    from railopt.calibration.speed import run_speeds
    from railopt.properties import default_properties

    batch = read_batch(SAMPLES / "healthy")
    props = default_properties(batch)
    first = run_speeds(batch, props, 0)
    assert run_speeds(batch, props, 0) == first
    g = dict(props.global_) | {"L_b": props.global_["L_b"] * 1.1}
    other = run_speeds(batch, replace(props, global_=g), 0)
    assert other["axles"].baseline_m != first["axles"].baseline_m  # the axle spacing
    run = replace(batch.runs[0], speed_gps_mps=batch.runs[0].speed_gps_mps * 1.05)
    moved = replace(batch, runs=(run,) + tuple(batch.runs[1:]))
    assert run_speeds(moved, props, 0) != first  # the GPS speed sets the search


@settings(max_examples=30, deadline=None)
@given(
    order=st.integers(1, 6),
    wn=st.floats(0.01, 0.9),
    n=st.integers(60, 600),
    rows=st.integers(1, 3),
    seed=st.integers(0, 2**16),
)
def test_sosfiltfilt_is_scipys_to_the_bit(order, wn, n, rows, seed):
    sos = ss.butter(order, wn, output="sos")
    x = np.random.default_rng(seed).standard_normal((rows, n))
    assert np.array_equal(sosfiltfilt(sos, x), ss.sosfiltfilt(sos, x))
    assert np.array_equal(sosfiltfilt(sos, x.T, axis=0), ss.sosfiltfilt(sos, x.T, axis=0))
