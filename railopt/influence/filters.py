"""Zero-phase low-pass in space (Table 3's filter) for the MR-IL lines and the track
signature."""

from __future__ import annotations

import functools

import numpy as np


@functools.lru_cache(maxsize=64)
def _butter_lowpass(order: int, wn: float) -> np.ndarray:
    """Second-order sections of a Butterworth low-pass, designed once per cut-off (the
    bootstrap filters hundreds of lines with the same one); callers take a copy."""
    from scipy.signal import butter

    return butter(order, wn, output="sos")


def lowpass(values, dx, cutoff_wavelength_m, order=4):
    """Zero-phase Butterworth low-pass in space (Table 3's filter), zero-padded ends.

    Parameters
    ----------
    values : ndarray (..., n)
        A line sampled every ``dx`` m (or lines, along the last axis).
    cutoff_wavelength_m : float
        Wavelengths shorter than this are removed, m.
    """
    from ..zerophase import sosfiltfilt

    nyq_wavelength = 2 * dx
    if cutoff_wavelength_m <= nyq_wavelength:
        return np.asarray(values, float)
    sos = _butter_lowpass(order, nyq_wavelength / cutoff_wavelength_m).copy()
    values = np.asarray(values, float)
    pad = values.shape[-1]
    z = np.pad(values, [(0, 0)] * (values.ndim - 1) + [(pad, pad)])
    return sosfiltfilt(sos, z)[..., pad:-pad]
