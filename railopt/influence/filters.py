"""Zero-phase low-pass in space (Table 3's filter) for the MR-IL lines and the track
signature, and the vehicle's band for the off-bridge differences."""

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


#: Odd extension of each stretch in :func:`band_limited_rows`, in decay lengths of the
#: filter's slowest pole: its edge then reaches the stretch at e^-20 of its size.
_EXTENSION_DECAYS = 20.0


def band_limited_rows(rows) -> list:
    """Each row's ``values`` (..., n) at positions ``x`` (n, a uniform grid with gaps)
    low-passed at its ``wavelength`` along the last axis, every stretch without a gap on
    its own: the response of a zero-phase (forward-backward) digital Butterworth of order
    4, ``1 / (1 + (tan(π k h) / tan(π k_c h))⁸)`` at wavenumber k, applied in one FFT to
    all stretches, each oddly extended; a row is unchanged where its wavelength is None or
    its stretch too short.

    Why one FFT: the refinement filters some eighty stretches at each of its trials, and
    a filter call per stretch was a fifth of a batch's assessment (docs/network.md,
    "Cost of a batch"). Why the band: the vehicle's errors, which the off-bridge
    differences exist to show, live in its own band (its natural frequencies at the run's
    speed); sensor noise that the inverse passes straight into the AP (the bogie's
    inertia) fills the band above it (docs/coverage.md).

    Parameters
    ----------
    rows : sequence of (values, x, wavelength)
        ``values`` array (..., n); ``x`` positions (n,), m; ``wavelength`` m or None.

    Returns
    -------
    list of ndarray  the filtered values, one per row
    """
    from scipy.fft import next_fast_len

    out = [np.array(v, dtype=float) for v, _, _ in rows]
    jobs = []  # (row, stretch, cut-off in cycles per sample, extension)
    for i, (_, x, wavelength) in enumerate(rows):
        x = np.asarray(x, float)
        if wavelength is None or len(x) < 2:
            continue
        h = float(np.min(np.diff(x)))
        if wavelength <= 2 * h:
            continue
        fc = h / wavelength
        decay = 2 * np.pi * fc * np.sin(np.pi / 8)  # per sample, the slowest pole's
        cuts = np.flatnonzero(np.diff(x) > 1.5 * h) + 1
        for piece in np.split(np.arange(len(x)), cuts):
            if len(piece) > 15:
                jobs.append((i, piece, fc, min(len(piece) - 1, int(_EXTENSION_DECAYS / decay))))
    # one FFT per transform length: the stretches before a bridge are long, those after
    # it often short
    groups: dict = {}
    for job in jobs:
        groups.setdefault(next_fast_len(len(job[1]) + 2 * job[3]), []).append(job)
    for n_fft, group in groups.items():
        _filter_group(out, group, n_fft)
    return out


def _filter_group(out: list, jobs: list, n_fft: int) -> None:
    """:func:`band_limited_rows` on stretches of one transform length, in place."""
    from scipy.fft import irfft, rfft

    from ..zerophase import _odd_ext

    sizes = [int(np.prod(out[i].shape[:-1], dtype=int)) for i, *_ in jobs]
    z = np.zeros((sum(sizes), n_fft))
    cutoffs, row = [], 0
    for (i, piece, fc, e), k in zip(jobs, sizes, strict=True):
        n = len(piece)
        v = out[i][..., piece[0] : piece[-1] + 1].reshape(k, n)
        z[row : row + k, : n + 2 * e] = _odd_ext(v, e)
        cutoffs += [fc] * k
        row += k
    fcs, which = np.unique(cutoffs, return_inverse=True)  # a few speeds, many stretches
    # the digital Butterworth's (bilinear) frequency axis: tan(π f) / tan(π f_c)
    warped = np.tan(np.pi * np.minimum(np.fft.rfftfreq(n_fft), 0.4999999))
    k2 = (warped[None, :] / np.tan(np.pi * fcs)[:, None]) ** 2
    z = irfft(rfft(z, axis=1) / (1.0 + (k2 * k2) ** 2)[which], n_fft, axis=1)
    row = 0
    for (i, piece, _, e), k in zip(jobs, sizes, strict=True):
        stretch = slice(piece[0], piece[-1] + 1)
        out[i][..., stretch] = z[row : row + k, e : e + len(piece)].reshape(
            out[i][..., stretch].shape
        )
        row += k


def band_limited(values, x, wavelength_m) -> np.ndarray:
    """One row of :func:`band_limited_rows`: ``values`` (..., n) at positions ``x``
    low-passed at ``wavelength_m`` (m; None: unchanged)."""
    return band_limited_rows([(values, x, wavelength_m)])[0]
