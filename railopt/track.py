"""Track condition from the off-bridge apparent profiles of a batch (EN 13848 D1 band)."""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from .apparent_profile import bandpass
from .errors import InputError
from .profiles import BatchProfiles

#: Longitudinal level band D1 of EN 13848: wavelengths 3 m to 25 m.
D1_BAND_M = (3.0, 25.0)


class TrackTooShort(InputError):
    """Too little common off-bridge track for the D1 band (the assessment goes on without it)."""


@dataclass(frozen=True, eq=False)
class TrackCondition:
    """Batch-mean off-bridge AP and its standard deviation in the D1 band.

    Attributes
    ----------
    grid : ndarray (K,)  positions before the bridge, m
    mean_ap : ndarray (K,)  batch mean AP over runs and axles, m
    mean_ap_d1 : ndarray (K,)  the same, band-passed to 3-25 m, m
    sd_d1_mm : float  its standard deviation, mm
    run_spread_mm : float  RMS spread between runs of the band-passed AP, mm
    """

    grid: np.ndarray
    mean_ap: np.ndarray
    mean_ap_d1: np.ndarray
    sd_d1_mm: float
    run_spread_mm: float


def track_condition(profiles: BatchProfiles, band=D1_BAND_M) -> TrackCondition:
    """Standard deviation of the off-bridge batch-mean AP in the 3-25 m band.

    Uses the stretch before the bridge where every run and axle has data; it must hold
    two of the band's longest wavelengths.

    Raises
    ------
    TrackTooShort
        When that stretch is shorter than ``2 * band[1]``.
    """
    stack = profiles.stack  # (runs, axles, K)
    off = profiles.grid < 0
    ok = off & np.all(np.isfinite(stack), axis=(0, 1))
    dx = float(profiles.grid[1] - profiles.grid[0])
    length = ok.sum() * dx
    if length < 2 * band[1]:
        raise TrackTooShort(
            f"no track condition: only {length:.1f} m of off-bridge track common to every "
            f"run and axle, {2 * band[1]:g} m needed for the {band[0]:g}-{band[1]:g} m band"
        )
    idx = np.flatnonzero(ok)  # contiguous: every run covers one interval of the grid
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        per_run = stack[:, :, idx]
        per_run_bp = bandpass(per_run, dx, *band)
    mean_bp = per_run_bp.mean(axis=(0, 1))
    trim = int(band[1] / dx)  # filter edge effects
    core = slice(trim, len(idx) - trim) if len(idx) > 4 * trim else slice(None)
    spread = np.sqrt(np.mean((per_run_bp - mean_bp)[..., core] ** 2))
    return TrackCondition(
        grid=profiles.grid[idx],
        mean_ap=per_run.mean(axis=(0, 1)),
        mean_ap_d1=mean_bp,
        sd_d1_mm=float(np.std(mean_bp[core]) * 1e3),
        run_spread_mm=float(spread * 1e3),
    )
