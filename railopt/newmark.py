"""Newmark-β time integration (average acceleration by default) and its filter form.

With β = 1/4, γ = 1/2 the Newmark scheme is the trapezoidal rule applied to the
first-order form of ``M ü + C u̇ + K u = F``, i.e. the bilinear (Tustin) transform of the
continuous system. For fixed matrices it is therefore a linear time-invariant recursion,
and the single-DOF case is a second-order IIR filter: :func:`sdof_filters` gives its
coefficients so that whole records run through :func:`scipy.signal.lfilter`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .vehicles import LinearVehicle


@dataclass(frozen=True)
class Newmark:
    """Integration constants a0..a7 of the Newmark-β method (paper Eqs 9-10, A1-A14)."""

    dt: float
    beta: float = 0.25
    gamma: float = 0.5

    @property
    def a(self) -> tuple[float, ...]:
        dt, b, g = self.dt, self.beta, self.gamma
        return (
            1 / (b * dt**2),
            g / (b * dt),
            1 / (b * dt),
            1 / (2 * b) - 1,
            g / b - 1,
            dt / 2 * (g / b - 2),
            dt * (1 - g),
            g * dt,
        )


def integrate(M, C, K, F, dt, *, beta=0.25, gamma=0.5):
    """Forward Newmark-β from rest: ``M ü + C u̇ + K u = F(t)``.

    Parameters
    ----------
    M, C, K : ndarray (n, n)
        Mass, damping and stiffness matrices (SI).
    F : ndarray (N, n)
        Force at every time step, N.
    dt : float
        Time step, s.

    Returns
    -------
    u, v, a : ndarray (N, n)
        Displacement (m), velocity (m/s), acceleration (m/s²); ``u = v = 0`` at step 0.
    """
    a0, a1, a2, a3, a4, a5, a6, a7 = Newmark(dt, beta, gamma).a
    F = np.asarray(F, dtype=float)
    N, n = F.shape
    Keff_inv = np.linalg.inv(K + a0 * M + a1 * C)
    # One step as x_{k+1} = A x_k + B F_{k+1} with x = (u, v, a).
    P = np.hstack([a0 * M + a1 * C, a2 * M + a4 * C, a3 * M + a5 * C])  # p = F + P x
    A_u = Keff_inv @ P
    B_u = Keff_inv
    I = np.eye(n)
    # a_{k+1} = a0 (u_{k+1} - u_k) - a2 v_k - a3 a_k ; v_{k+1} = v_k + a6 a_k + a7 a_{k+1}
    Sel_u = np.hstack([I, 0 * I, 0 * I])
    A_a = a0 * (A_u - Sel_u) - np.hstack([0 * I, a2 * I, a3 * I])
    B_a = a0 * B_u
    A_v = np.hstack([0 * I, I, a6 * I]) + a7 * A_a
    B_v = a7 * B_a
    A = np.vstack([A_u, A_v, A_a])
    B = np.vstack([B_u, B_v, B_a])
    x = np.zeros((N, 3 * n))
    x[0, 2 * n :] = np.linalg.solve(M, F[0])
    BF = F @ B.T
    At = A.T
    for k in range(N - 1):
        x[k + 1] = x[k] @ At + BF[k + 1]
    return x[:, :n], x[:, n : 2 * n], x[:, 2 * n :]


def sdof_filters(m, c, k, dt):
    """Average-acceleration Newmark of ``m ü + c u̇ + k u = f`` as IIR filters.

    Returns the common denominator and the numerators from force ``f`` to
    displacement, velocity and acceleration, in powers of z⁻¹, for
    :func:`scipy.signal.lfilter`. Starting from rest with ``f[0] = 0`` it reproduces
    :func:`integrate` exactly. ``m`` may be an array (one filter per value).
    """
    m = np.asarray(m, dtype=float)
    h2 = dt * dt / 4
    den = np.stack(
        [m + c * dt / 2 + k * h2, -2 * m + 2 * k * h2 + 0 * m, m - c * dt / 2 + k * h2], axis=-1
    )
    num_u = np.array([h2, 2 * h2, h2])
    num_v = np.array([dt / 2, 0.0, -dt / 2])
    num_a = np.array([1.0, -2.0, 1.0])
    return den, num_u, num_v, num_a


def lfilter_rows(num, den, x):
    """``lfilter(num, den[r], x[r])`` from rest for every series r, each with its own
    denominator, in one banded triangular solve.

    The recursion ``den₀ y_k + den₁ y_{k−1} + den₂ y_{k−2} = Σ_i num_i x_{k−i}`` of every
    series is one lower-triangular system of bandwidth 2; the series are stacked into one
    block-diagonal system and solved by LAPACK's forward substitution (``?tbtrs``), every
    numerator a right-hand side of the same solve. Why: the per-sample Python loop it
    replaces cost 4 ms per call on a 10-run batch (0.3 ms now), and one ``lfilter`` per
    series does not scale to the cross-entropy populations (thousands of series; as fast
    as that loop there).

    Parameters
    ----------
    num : array (n_num,) or (n_out, n_num)
        Numerator(s) in powers of z⁻¹, shared by every series.
    den : ndarray (..., 3)
        Each series' second-order denominator (``den₀ ≠ 0``).
    x : ndarray (..., N)
        Inputs; the leading axes broadcast against those of ``den``.

    Returns
    -------
    ndarray (..., N), or (n_out, ..., N) for a 2-D ``num``
        The outputs, in the broadcast shape (the units of ``num × x / den``).
    """
    from scipy.linalg.lapack import dtbtrs

    num = np.asarray(num, dtype=float)
    nums = np.atleast_2d(num)
    den = np.asarray(den, dtype=float)
    x = np.asarray(x, dtype=float)
    N = x.shape[-1]
    shape = np.broadcast_shapes(den.shape[:-1], x.shape[:-1])
    d = np.broadcast_to(den, shape + (3,)).reshape(-1, 3)
    rows = len(d)
    ab = np.zeros((3, rows, N))  # LAPACK's band storage: diagonal, then sub-diagonals
    ab[0] = d[:, 0, None]
    ab[1, :, : N - 1] = d[:, 1, None]  # zero across the end of a series: no coupling
    ab[2, :, : N - 2] = d[:, 2, None]
    fir = np.zeros((len(nums),) + x.shape)  # the FIR part, zero before the record
    for i in range(nums.shape[1]):
        fir[..., i:] += nums[:, i].reshape((-1,) + (1,) * x.ndim) * x[..., : N - i]
    b = np.empty((len(nums), rows * N))  # each numerator a column (Fortran order)
    b.reshape((len(nums),) + shape + (N,))[...] = fir.reshape(
        (len(nums),) + (1,) * (len(shape) + 1 - x.ndim) + x.shape
    )
    y, info = dtbtrs(ab.reshape(3, -1), b.T, uplo="L", overwrite_b=1)
    if info != 0:
        raise ValueError(f"lfilter_rows: a denominator has den₀ = 0 (LAPACK info {info})")
    y = y.T.reshape((len(nums),) + shape + (N,))
    return y if num.ndim == 2 else y[0]


def forward_signals(vehicle: LinearVehicle, r, r_dot, dt):
    """Bogie signals of a vehicle whose wheels follow the profile ``r`` (Newmark-β).

    Parameters
    ----------
    vehicle : LinearVehicle
    r, r_dot : ndarray (N, n_axles)
        Wheel displacement (m, positive downward) and its time derivative (m/s),
        measured from the static position at t = 0.
    dt : float
        Time step, s.

    Returns
    -------
    dict of str to ndarray (N,)
        ``bogieB_acc`` (m/s², gravity removed) and ``bogieB_pitch_rate`` (rad/s), and
        the states ``u``, ``v``, ``a`` (N, n) under the key ``"states"``.
    """
    r = np.asarray(r, dtype=float)
    r_dot = np.asarray(r_dot, dtype=float)
    F = (vehicle.k_p * r + vehicle.c_p * r_dot) @ vehicle.S.T
    u, v, a = integrate(vehicle.M, vehicle.C, vehicle.K, F, dt)
    out = {}
    for b, (ia, ir) in enumerate(zip(vehicle.acc_dofs, vehicle.rate_dofs, strict=True)):
        out[f"bogie{b + 1}_acc"] = a[:, ia]
        out[f"bogie{b + 1}_pitch_rate"] = v[:, ir]
    out["states"] = (u, v, a)
    return out
