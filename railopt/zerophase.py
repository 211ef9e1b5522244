"""Zero-phase filtering: :func:`scipy.signal.sosfiltfilt`, with its initial conditions
designed once per filter.

``scipy.signal.sosfiltfilt`` designs the steady-state initial conditions of its filter
(:func:`scipy.signal.sosfilt_zi`, a linear solve per section) on every call, which is
about half its time on the short records here; the globals' fit and the MR-IL filter
thousands of records with a few filters. :func:`sosfiltfilt` is the same arithmetic in
the same order (odd extension of ``3 × taps`` samples, forward pass, backward pass),
so its output is scipy's to the last bit (``tests/test_zerophase.py``); only its
default padding (``padtype="odd"``, ``padlen=None``) is offered.
"""

from __future__ import annotations

import numpy as np
from scipy.signal import sosfilt, sosfilt_zi

from .memo import Memo, content_key, read_only

#: Initial conditions of recent filters, by their coefficients.
_ZI = Memo(64)


def _zi(sos: np.ndarray) -> np.ndarray:
    return _ZI.get(content_key(sos), lambda: read_only(sosfilt_zi(sos))[0])


def sosfiltfilt(sos, x, axis: int = -1) -> np.ndarray:
    """A forward-backward filter of ``x`` along ``axis`` by second-order sections
    ``sos``: :func:`scipy.signal.sosfiltfilt` with its default odd padding.

    Parameters
    ----------
    sos : array (n_sections, 6)
    x : array
        The signal(s); float.
    axis : int

    Returns
    -------
    ndarray
        As ``scipy.signal.sosfiltfilt(sos, x, axis=axis)``.
    """
    sos = np.atleast_2d(np.asarray(sos, dtype=float))
    if sos.ndim != 2 or sos.shape[1] != 6:
        raise ValueError("sos array must be shape (n_sections, 6)")
    x = np.asarray(x)
    if not np.issubdtype(x.dtype, np.floating):
        x = x.astype(float)
    n_sections = sos.shape[0]
    ntaps = 2 * n_sections + 1 - min((sos[:, 2] == 0).sum(), (sos[:, 5] == 0).sum())
    edge = 3 * ntaps
    x = np.moveaxis(x, axis, -1)
    if x.shape[-1] <= edge:
        raise ValueError(
            f"The length of the input vector x must be greater than padlen, which is {edge}."
        )
    ext = _odd_ext(x, edge) if edge > 0 else x
    zi = _zi(sos).reshape([n_sections] + [1] * (x.ndim - 1) + [2])
    y, _ = sosfilt(sos, ext, axis=-1, zi=zi * ext[..., :1])
    y, _ = sosfilt(sos, y[..., ::-1], axis=-1, zi=zi * y[..., -1:])
    y = y[..., ::-1]
    if edge > 0:
        y = y[..., edge:-edge]
    return np.moveaxis(y, -1, axis)


def _odd_ext(x: np.ndarray, n: int) -> np.ndarray:
    """Odd extension of ``x`` by ``n`` samples at each end of its last axis (as
    ``scipy.signal``'s)."""
    left_end, right_end = x[..., :1], x[..., -1:]
    left = 2 * left_end - x[..., n:0:-1]
    right = 2 * right_end - x[..., -2 : -(n + 2) : -1]
    return np.concatenate((left, x, right), axis=-1)


__all__ = ["sosfiltfilt"]
