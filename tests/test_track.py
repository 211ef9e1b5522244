"""Track condition (EN 13848 D1 band) against closed-form values of sinusoidal profiles."""

from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from railopt.profiles import BatchProfiles
from railopt.track import TrackTooShort, track_condition

DX = 0.05


def _profiles(grid, per_run_axle) -> BatchProfiles:
    """BatchProfiles of runs whose AP on ``grid`` is ``per_run_axle(r, a)`` (NaN on the bridge)."""
    runs = []
    for r in range(4):
        ap = np.array([per_run_axle(r, a) for a in range(2)])
        ap[:, grid >= 0] = np.nan
        runs.append(SimpleNamespace(ap=ap))
    return BatchProfiles(grid=grid, runs=tuple(runs), analysis="carriage")


@settings(max_examples=15, deadline=None)
@given(
    amp=st.floats(0.2e-3, 3e-3),
    wavelength=st.floats(5.0, 15.0),
    phase=st.floats(0.0, 2 * np.pi),
)
def test_sd_is_that_of_the_in_band_sinusoid(amp, wavelength, phase):
    """A sinusoid inside 3-25 m has SD amp/√2; one at 1.2 m and one at 70 m (each larger)
    are outside the band and do not count."""
    grid = np.arange(-250.0, 12.0, DX)

    def ap(r, a):
        return (
            amp * np.sin(2 * np.pi * grid / wavelength + phase)
            + 2 * amp * np.sin(2 * np.pi * grid / 1.2)
            + 5 * amp * np.sin(2 * np.pi * grid / 70.0 + 1.0)
        )

    tc = track_condition(_profiles(grid, ap))
    assert tc.sd_d1_mm == pytest.approx(amp / np.sqrt(2) * 1e3, rel=0.03)
    assert tc.run_spread_mm == pytest.approx(0.0, abs=1e-9)
    assert tc.grid.max() < 0 and tc.grid.min() == pytest.approx(-250.0)


def test_run_spread_is_the_rms_of_what_differs_between_runs():
    """Runs that differ by ±b sin(2πx/8) (half each way): the batch mean keeps only the
    common 12 m wave, the spread between runs is b/√2."""
    grid = np.arange(-200.0, 12.0, DX)
    a_common, b = 1e-3, 0.4e-3

    def ap(r, a):
        sign = 1.0 if r % 2 else -1.0
        return a_common * np.sin(2 * np.pi * grid / 12.0) + sign * b * np.sin(2 * np.pi * grid / 8)

    tc = track_condition(_profiles(grid, ap))
    assert tc.sd_d1_mm == pytest.approx(a_common / np.sqrt(2) * 1e3, rel=0.03)
    assert tc.run_spread_mm == pytest.approx(b / np.sqrt(2) * 1e3, rel=0.03)


def test_too_short_a_stretch_is_said_so():
    """45 m before the bridge cannot hold two 25 m waves: no number, a reason."""
    grid = np.arange(-45.0, 12.0, DX)
    with pytest.raises(TrackTooShort, match=r"only 45\.0 m .* 50 m needed"):
        track_condition(_profiles(grid, lambda r, a: 1e-3 * np.sin(grid)))
