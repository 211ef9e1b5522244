"""Common-mode error of an analysis model without the carriage body (the half-car).

Identified off the bridge (:func:`common_mode`) and removed from both axles of the bogie
before the MR-IL routes are fitted (:func:`remove_common_mode`,
:func:`remove_run_common_mode`; ``body_correction`` of :func:`railopt.influence.mr_il`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..profiles import BatchProfiles, RunProfile
from .constants import DX_TARGET_M, NUISANCE_DEGREE
from .design import _nuisance
from .references import axle_spacing


@dataclass(frozen=True)
class CommonMode:
    """Identified common-mode error of a bogie's APs, ``ε(t) ≈ a s(t) + b τ ṡ(t)``.

    Attributes
    ----------
    a, b : float
        Coefficients (dimensionless) of the bogie's mean AP ``s(t) = (r_A(t) + r_B(t))/2``
        and of its rate scaled by ``τ = d / v̄`` (s).
    tau_s : float
        The time scale τ, s.
    explained : float
        Fraction of the off-bridge variance of ``r_A(x) − r_B(x)`` (nuisance removed)
        that ε explains.
    n_samples : int
        Off-bridge samples used.
    """

    a: float
    b: float
    tau_s: float
    explained: float
    n_samples: int


def _offbridge_cross(run: RunProfile, a: int, b: int, d: float, dx: float, L: float):
    """Positions off the bridge, both sides, where both axles have data, and the times
    at which axle A and axle B pass them."""
    x0 = max(run.x[a].min(), run.x[b].min())
    x1 = min(run.x[a].max(), run.x[b].max())
    xs = np.arange(np.ceil(x0 / dx) * dx, x1, dx)
    xs = xs[(xs < -d - 1.0) | (xs > L + 1.0)]
    return xs, np.interp(xs, run.x[a], run.t), np.interp(xs, run.x[b], run.t)


def common_mode(
    profiles: BatchProfiles,
    bridge_length_m: float,
    bogie: int = 1,
    dx: float = DX_TARGET_M,
    degree: int = NUISANCE_DEGREE,
) -> CommonMode:
    """Identify the error common to both axles of a bogie in time, off the bridge.

    A half-car analysis of a bogie of a carriage leaves out the force of the carriage
    body through the secondary suspension. That force acts at the bogie centre with no
    moment, so it only enters the bounce equation: both axles' APs carry the same error
    ``ε(t) = H_p[F_s(t)/2]`` in time (the pitch-derived difference is exact). With the
    secondary suspension ``F_s = k_s (z_b − z_v) + c_s (ż_b − ż_v)`` and the bogie
    following the track (``z_b ≈ s``, the bogie's mean AP), ε holds ``−(k_s s + c_s ṡ)
    / (2 k_p)``: a part of the track's own signal, profile included, which the two
    axles see at different times, so it no longer cancels in the profile-free
    difference ``r_A(x) − r_B(x)``. Off the bridge that difference is ε(t_A) − ε(t_B)
    alone (the profile cancels, no deflection), which identifies ``a`` and ``b`` of
    ``ε ≈ a s + b τ ṡ`` by least squares over all runs (each run's quadratic in x, the
    drift left by the detrending, as nuisance), without the body's properties. The
    body's own slow motion (``z_v``, ≈ 1 Hz) is left as noise.
    """
    L = float(bridge_length_m)
    a_ix, b_ix = 2 * (bogie - 1), 2 * (bogie - 1) + 1
    d = axle_spacing(profiles.runs[0], bogie)
    tau = d / float(np.mean([r.speed_mps for r in profiles.runs]))
    rows_u, rows_y = [], []
    for run in profiles.runs:
        xs, ta, tb = _offbridge_cross(run, a_ix, b_ix, d, dx, L)
        if len(xs) < 50:
            continue
        s = 0.5 * (run.ap_time[a_ix] + run.ap_time[b_ix])
        sd = np.gradient(s, run.t) * tau
        y = np.interp(xs, run.x[a_ix], run.ap_time[a_ix]) - np.interp(
            xs, run.x[b_ix], run.ap_time[b_ix]
        )
        U = np.column_stack([np.interp(ta, run.t, f) - np.interp(tb, run.t, f) for f in (s, sd)])
        # Each side of the bridge its own nuisance (the drift differs after the bridge).
        for side in (xs < 0, xs > L):
            if side.sum() < 50:
                continue
            N = _nuisance(xs[side], L, degree)
            Qn, _ = np.linalg.qr(N)
            rows_u.append(U[side] - Qn @ (Qn.T @ U[side]))
            rows_y.append(y[side] - Qn @ (Qn.T @ y[side]))
    if not rows_u:
        raise InputError("too little off-bridge track to identify the half-car's common mode")
    U, y = np.vstack(rows_u), np.concatenate(rows_y)
    coef, *_ = np.linalg.lstsq(U, y, rcond=None)
    res = y - U @ coef
    explained = 1.0 - float(res @ res) / max(float(y @ y), 1e-300)
    return CommonMode(float(coef[0]), float(coef[1]), tau, explained, len(y))


def remove_common_mode(profiles: BatchProfiles, cm: CommonMode, bogie: int = 1) -> BatchProfiles:
    """The APs with ``ε = a s + b τ ṡ`` (:func:`common_mode`) removed from both axles of
    the bogie, in time; the other axles and the grid APs are left as they are."""
    from dataclasses import replace

    a_ix, b_ix = 2 * (bogie - 1), 2 * (bogie - 1) + 1
    runs = []
    for run in profiles.runs:
        s = 0.5 * (run.ap_time[a_ix] + run.ap_time[b_ix])
        eps = cm.a * s + cm.b * cm.tau_s * np.gradient(s, run.t)
        ap = run.ap_time.copy()
        ap[a_ix] -= eps
        ap[b_ix] -= eps
        runs.append(replace(run, ap_time=ap))
    return replace(profiles, runs=tuple(runs))  # complete_model and the rest kept


def remove_run_common_mode(profiles: BatchProfiles, bogie: int = 1) -> BatchProfiles:
    """Each run's common-mode misfit to the batch-mean AP removed from both axles, in time.

    ``m(t) = ½ Σ_h [r_h(t) − r̄_h(x_h(t))]`` (r̄_h: batch mean of axle h in position) holds
    the run's own common-mode error ε(t) less its batch mean, on the bridge too when the
    analysis gives every run the same axle loads (site-mean masses: the deflections then
    differ between runs only by the actual loads' spread, which this also removes). What is
    left is the batch mean of ε in position, which the runs' spread of speeds only partly
    averages out. The pitch-derived difference of the two axles is unchanged.
    """
    from dataclasses import replace

    a_ix, b_ix = 2 * (bogie - 1), 2 * (bogie - 1) + 1
    mean = profiles.mean
    runs = []
    for run in profiles.runs:
        m = 0.5 * sum(
            run.ap_time[h] - np.interp(run.x[h], profiles.grid, mean[h]) for h in (a_ix, b_ix)
        )
        m = np.where(np.isfinite(m), m, 0.0)
        ap = run.ap_time.copy()
        ap[a_ix] -= m
        ap[b_ix] -= m
        runs.append(replace(run, ap_time=ap))
    return replace(profiles, runs=tuple(runs))  # complete_model and the rest kept
