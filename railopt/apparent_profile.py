"""Inverse Newmark-β (paper Section 3, Appendix A): bogie signals → apparent profile.

Steps, for any :class:`~railopt.vehicles.LinearVehicle`:

1. The measured DOFs (bogie bounce from acceleration, bogie pitch from pitch rate) are
   integrated with the Newmark relations (A1-A8). For average acceleration these are the
   trapezoidal rule, so displacement and velocity are cumulative trapezoid sums and the
   pitch acceleration is the recursion θ̈ₖ₊₁ = 2(θ̇ₖ₊₁ − θ̇ₖ)/Δt − θ̈ₖ.
2. The unmeasured DOFs (carriage body bounce and pitch) follow from their own equations
   of motion (A9-A16) driven by the bogie motion: a forward Newmark of a damped system,
   hence stable. For the carriage they are two single-DOF filters.
3. The wheel forces G = k_p r + c_p r′ follow from the bogie rows of Eq 1 (A17-A21).
4. Each wheel's first-order equation c_p r′ + k_p r = G is integrated with the
   trapezoidal rule. Why: it is A-stable for any Δt (the paper's Runge-Kutta is only
   conditionally stable and needs G between samples), second-order accurate, the same
   rule Newmark itself uses, and its zero at the Nyquist frequency removes exactly the
   (−1)ᵏ mode that the pitch-acceleration recursion of step 1 leaves when the initial
   pitch acceleration is unknown.

Everything is linear and time-invariant for fixed properties, so the whole record runs
as :func:`scipy.signal.lfilter` calls. :class:`ProfileOperator` precomputes every part
that does not depend on the unmeasured masses (body ``m_v``, ``I_v``), so a trial set of
masses costs one second-order filter per body DOF (used by the calibration).

The result is the profile relative to the static position at t = 0 (each axle's own
offset is unknown) and carries the drift of double integration; see :func:`detrend`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from scipy.signal import lfilter

from .memo import Memo, content_key, read_only
from .newmark import sdof_filters
from .vehicles import LinearVehicle


def trapezoid_cumulative(y, dt, axis=-1):
    """Cumulative trapezoid integral from 0 (the Newmark velocity / displacement rule)."""
    y = np.moveaxis(np.asarray(y, dtype=float), axis, -1)
    out = lfilter([dt / 2, dt / 2], [1.0, -1.0], y, axis=-1) - dt / 2 * y[..., :1]
    return np.moveaxis(out, -1, axis)


def trapezoid_derivative(y, dt, axis=-1):
    """Inverse of :func:`trapezoid_cumulative` (Eq A5): rate → acceleration.

    The initial acceleration is unknown and taken as 0; its error is a (−1)ᵏ sequence.
    """
    y = np.moveaxis(np.asarray(y, dtype=float), axis, -1)
    out = lfilter([2 / dt, -2 / dt], [1.0, 1.0], y - y[..., :1], axis=-1)
    return np.moveaxis(out, -1, axis)


def first_order_filter(k, c, dt):
    """Trapezoidal rule for ``c r′ + k r = G``: (b, a) of the filter G → r."""
    alpha = k * dt / (2 * c)
    g = dt / (2 * c) / (1 + alpha)
    return np.array([g, g]), np.array([1.0, -(1 - alpha) / (1 + alpha)])


#: Measured states of recent records, by the content of their signals (the refinement and
#: the globals' fit rebuild the inverse of one record for tens of trial properties; the
#: states depend on the signals alone). 64 records cover the 4 batches of a unit's fit.
_STATES = Memo(64)


def measured_states(vehicle: LinearVehicle, signals: Mapping[str, np.ndarray], dt):
    """Displacement, velocity and acceleration of the measured DOFs (A1-A8).

    Remembered for the last 64 records by the content of their signals
    (:mod:`railopt.memo`: a changed signal is computed afresh); the arrays are read-only.

    Returns
    -------
    idx : list of int
        The measured DOFs, in the order of the rows below.
    u, v, a : ndarray (n_measured, N)
    """
    channels = [
        np.asarray(signals[f"bogie{b + 1}_{c}"], dtype=float)
        for b in range(len(vehicle.acc_dofs))
        for c in ("acc", "pitch_rate")
    ]
    key = content_key(channels, tuple(vehicle.acc_dofs), tuple(vehicle.rate_dofs), float(dt))
    idx, u, v, a = _STATES.get(key, lambda: _measured_states(vehicle, channels, dt))
    return list(idx), u, v, a


def _measured_states(vehicle: LinearVehicle, channels, dt) -> tuple:
    """:func:`measured_states` computed (``channels``: acc and pitch rate per bogie)."""
    idx, us, vs, as_ = [], [], [], []
    for b, (ia, ir) in enumerate(zip(vehicle.acc_dofs, vehicle.rate_dofs, strict=True)):
        acc, rate = channels[2 * b], channels[2 * b + 1]
        vel = trapezoid_cumulative(acc, dt)
        idx += [ia, ir]
        us += [trapezoid_cumulative(vel, dt), trapezoid_cumulative(rate, dt)]
        vs += [vel, rate]
        as_ += [acc, trapezoid_derivative(rate, dt)]
    return (tuple(idx), *read_only(np.array(us), np.array(vs), np.array(as_)))


def body_forcing(vehicle: LinearVehicle, m_idx, um, vm):
    """The unmeasured (body) DOFs and their forcing by the measured ones (A9-A16).

    Body DOF j obeys ``m_j ü_j + c_j u̇_j + k_j u_j = q_j = −(C_jm u̇_m + K_jm u_m)``.

    Returns
    -------
    b_idx : list of int
    q : ndarray (n_body, N)  forcing, N (N m for a pitch DOF)
    """
    b_idx = [i for i in range(vehicle.M.shape[0]) if i not in m_idx]
    q = -(vehicle.C[np.ix_(b_idx, m_idx)] @ vm + vehicle.K[np.ix_(b_idx, m_idx)] @ um)
    return b_idx, q


@dataclass(frozen=True, eq=False)
class ProfileOperator:
    """Apparent profile of one run as a function of the unmeasured (body) masses.

    ``r(masses) = base + Σ_j lfilter(1, den_j(mass_j), w_j)``, with ``base`` and ``w``
    precomputed from the signals and the vehicle's other properties.

    Attributes
    ----------
    base : ndarray (n_axles, N)
        Profile part that does not depend on the body masses, m.
    w : ndarray (n_body, n_axles, N)
        Filtered inputs of each body DOF, to be divided by its mass-dependent denominator.
    body_c, body_k : ndarray (n_body,)
        Damping and stiffness on the diagonal of each body DOF.
    dt : float
    """

    base: np.ndarray
    w: np.ndarray
    body_c: np.ndarray
    body_k: np.ndarray
    dt: float

    @classmethod
    def build(
        cls, vehicle: LinearVehicle, signals: Mapping[str, np.ndarray], dt: float, states=None
    ):
        """Precompute the operator of one run for a vehicle's global properties
        (``states``: :func:`measured_states` of the signals, if the caller holds them)."""
        M, C, K, S = vehicle.M, vehicle.C, vehicle.K, vehicle.S
        m_idx, um, vm, am = states or measured_states(vehicle, signals, dt)
        b_idx, q = body_forcing(vehicle, m_idx, um, vm)
        sub = np.ix_(b_idx, b_idx)
        for A in (M, C, K):
            if np.any(A[sub] != np.diag(np.diag(A[sub]))):
                raise ValueError("body DOFs must be uncoupled (symmetric vehicle)")
        if np.any(M[np.ix_(m_idx, b_idx)] != 0) or np.any(S[b_idx] != 0):
            raise ValueError("body DOFs must carry no wheel input and no mass coupling")
        Sm_inv = np.linalg.inv(S[m_idx])  # wheels ← forces on the measured DOFs
        bp, ap = first_order_filter(vehicle.k_p, vehicle.c_p, dt)
        mi = np.ix_(m_idx, m_idx)
        F0 = M[mi] @ am + C[mi] @ vm + K[mi] @ um
        base = lfilter(bp, ap, Sm_inv @ F0, axis=-1)
        if not b_idx:
            return cls(base, np.zeros((0,) + base.shape), np.zeros(0), np.zeros(0), dt)
        _, num_u, num_v, _ = sdof_filters(1.0, 0.0, 0.0, dt)
        Pc = Sm_inv @ C[np.ix_(m_idx, b_idx)]  # (n_axles, n_body)
        Pk = Sm_inv @ K[np.ix_(m_idx, b_idx)]
        w = []
        for j in range(len(b_idx)):
            num = Pc[:, j, None] * num_v + Pk[:, j, None] * num_u  # (n_axles, 3)
            wj = _fir_rows(num, q[j])
            w.append(lfilter(bp, ap, wj, axis=-1))
        diagC = np.diag(C[sub]).copy()
        diagK = np.diag(K[sub]).copy()
        return cls(base, np.array(w), diagC, diagK, dt)

    def __call__(self, masses) -> np.ndarray:
        """Apparent profile for trial body masses.

        Parameters
        ----------
        masses : array (n_body,) or (P, n_body)
            Body masses / inertias (carriage: ``m_v`` kg, ``I_v`` kg m²).

        Returns
        -------
        ndarray (n_axles, N) or (P, n_axles, N)
            Wheel displacements, m, positive downward, from the static position at t=0.
        """
        masses = np.asarray(masses, dtype=float)
        single = masses.ndim == 1
        masses = np.atleast_2d(masses)
        out = np.broadcast_to(self.base, (len(masses),) + self.base.shape).copy()
        for p, mp in enumerate(masses):
            for j in range(len(self.body_c)):
                den = sdof_filters(mp[j], self.body_c[j], self.body_k[j], self.dt)[0]
                out[p] += lfilter([1.0], den, self.w[j], axis=-1)
        return out[0] if single else out


def _fir_rows(num: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``lfilter(num[h], [1.0], x)`` for every row h of ``num``, each distinct row filtered
    once (a symmetric vehicle's axles share a body DOF's coupling)."""
    done: dict = {}
    rows = []
    for h in range(num.shape[0]):
        key = num[h].tobytes()
        if key not in done:
            done[key] = lfilter(num[h], [1.0], x)
        rows.append(done[key])
    return np.array(rows)


def dynamic_wheel_loads(
    vehicle: LinearVehicle, signals: Mapping[str, np.ndarray], dt, r, states=None
):
    """Dynamic part of each wheel's load on the rail, from the bogie signals and the AP.

    The primary suspensions carry what the bogie's inertia and its secondary suspension
    ask of them (the bogie rows of Eq 1 with the primary terms moved right:
    ``S_m f = M_m ü_m + C_s u̇ + K_s u``, the body's motion from its own equations as in
    :class:`ProfileOperator`); each wheelset passes that force on to the rail less its own
    inertia: ``ΔQ = −f − m_w r″``. Why it matters: the track under a wheel deflects by
    its compliance times this load, which an irregular track makes differ from axle to
    axle and from run to run (see :mod:`railopt.influence`).

    Parameters
    ----------
    vehicle : LinearVehicle
    signals : mapping
        ``bogieB_acc`` (m/s²) and ``bogieB_pitch_rate`` (rad/s) per bogie.
    dt : float
        Sample interval, s.
    r : ndarray (n_axles, N)
        The apparent profile in time (wheel displacements), m, positive downward.
    states : tuple, optional
        :func:`measured_states` of the signals, if the caller holds them.

    Returns
    -------
    ndarray (n_axles, N)
        ΔQ, N, positive downward (more load on the rail).
    """
    M, C, K, S = vehicle.M, vehicle.C, vehicle.K, vehicle.S
    m_idx, um, vm, _ = states or measured_states(vehicle, signals, dt)
    # Central differences, not the recursion of Eq A5: its (−1)ᵏ error mode would pass
    # into the loads at the Nyquist frequency, which the position grid then aliases.
    am = np.gradient(vm, dt, axis=-1)
    b_idx, q = body_forcing(vehicle, m_idx, um, vm)
    u = np.zeros((M.shape[0], um.shape[1]))
    v = np.zeros_like(u)
    u[m_idx], v[m_idx] = um, vm
    for j, i in enumerate(b_idx):
        den, num_u, num_v, _ = sdof_filters(M[i, i], C[i, i], K[i, i], dt)
        u[i], v[i] = lfilter(num_u, den, q[j]), lfilter(num_v, den, q[j])
    C_s = C - vehicle.c_p * S @ S.T
    K_s = K - vehicle.k_p * S @ S.T
    rows = M[m_idx][:, m_idx] @ am + C_s[m_idx] @ v + K_s[m_idx] @ u
    # The inverse of the small coupling matrix times the rows, not a solve with N right-
    # hand sides (LAPACK's copies of them cost 9× the product).
    f = np.linalg.inv(S[m_idx]) @ rows
    r_dd = np.gradient(np.gradient(np.asarray(r, float), dt, axis=-1), dt, axis=-1)
    return -f - vehicle.m_w * r_dd


def body_masses(vehicle: LinearVehicle) -> np.ndarray:
    """Diagonal masses of the unmeasured DOFs of a vehicle (carriage: m_v, I_v)."""
    m_idx = set(vehicle.acc_dofs) | set(vehicle.rate_dofs)
    return np.array([vehicle.M[i, i] for i in range(len(vehicle.M)) if i not in m_idx])


def apparent_profile(
    vehicle: LinearVehicle, signals: Mapping[str, np.ndarray], dt: float, states=None
):
    """Apparent profile under every axle from one run's bogie signals (Appendix A).

    Parameters
    ----------
    vehicle : LinearVehicle
        The vehicle with the run's properties.
    signals : mapping
        ``bogieB_acc`` (m/s²) and ``bogieB_pitch_rate`` (rad/s) per bogie.
    dt : float
        Sample interval, s.
    states : tuple, optional
        :func:`measured_states` of the signals, if the caller holds them.

    Returns
    -------
    ndarray (n_axles, N)
        Wheel displacement in time, m, positive downward, relative to t = 0.
    """
    return ProfileOperator.build(vehicle, signals, dt, states)(body_masses(vehicle))


def detrend(y, t, degree: int = 2, axis: int = -1):
    """Remove the least-squares polynomial of ``degree`` in ``t`` (the integration drift).

    Starting at rest, the drift of the double integration is a polynomial in time for a
    constant accelerometer bias (degree 2) and nearly so for low-frequency errors; it
    also removes each axle's arbitrary offset. ``y`` may hold NaN, which are ignored.
    """
    y = np.asarray(y, dtype=float)
    y = np.moveaxis(y, axis, -1)
    t = np.asarray(t, dtype=float)
    ts = (t - t.mean()) / max(np.ptp(t), 1e-12)
    V = np.vander(ts, degree + 1)
    out = np.empty_like(y)
    flat = y.reshape(-1, y.shape[-1])
    oflat = out.reshape(-1, y.shape[-1])
    for i, row in enumerate(flat):
        ok = np.isfinite(row)
        coef, *_ = np.linalg.lstsq(V[ok], row[ok], rcond=None)
        oflat[i] = row - V @ coef
    return np.moveaxis(out, -1, axis)


def axle_positions(t, speed_mps: float, bridge_entry_time_s: float, axle_offsets_m):
    """Position of every axle relative to the bridge start, m (negative before it).

    Axle 1 reaches the bridge at ``bridge_entry_time_s``; axle h trails it by
    ``axle_offsets_m[h]``. Returns an array (n_axles, N).
    """
    t = np.asarray(t, dtype=float)
    return speed_mps * (t - bridge_entry_time_s)[None, :] - np.asarray(axle_offsets_m)[:, None]


def off_bridge_detrend(ap, t, x, degree: int = 2):
    """Remove each axle's drift polynomial, fitted in time on its off-bridge samples.

    Parameters
    ----------
    ap : ndarray (n_axles, N)
        Apparent profile in time, m.
    t : ndarray (N,)
        Times, s.
    x : ndarray (n_axles, N)
        Axle positions relative to the bridge start, m; samples with ``x < 0`` are
        off-bridge and define the fit, which is then removed from the whole record
        (fitting across the bridge would absorb part of the bridge's deflection).

    Returns
    -------
    detrended : ndarray (n_axles, N)
    drift : ndarray (n_axles, N)
        The removed polynomial (drift plus each axle's offset), m.
    """
    drift = DriftFit(t, x, degree)(ap)
    return ap - drift, drift


class DriftFit:
    """The off-bridge drift fit of :func:`off_bridge_detrend` as a linear map of the AP.

    It depends on the times and positions alone: the refinement, which varies the
    properties of runs whose positions it holds, builds it once per run.

    Parameters
    ----------
    t : ndarray (N,)  times, s
    x : ndarray (n_axles, N)  axle positions relative to the bridge start, m
    degree : int
    """

    def __init__(self, t, x, degree: int = 2):
        ts = (t - t[0]) / max(t[-1] - t[0], 1e-12)
        self.V = np.vander(ts, degree + 1)
        self.fits = []
        for h in range(x.shape[0]):
            ok = x[h] < 0
            n = int(np.count_nonzero(ok))
            # An axle moving forward is off the bridge on a first stretch: a slice, no copy.
            rows = slice(0, n) if ok[:n].all() else ok
            self.fits.append((rows, np.linalg.pinv(self.V[rows])))

    def __call__(self, ap) -> np.ndarray:
        """The drift polynomial of each axle of ``ap`` (n_axles, N), m."""
        return np.stack([self.V @ (p @ ap[h, rows]) for h, (rows, p) in enumerate(self.fits)])


def to_grid(values, x, grid):
    """Resample each axle's series from its positions ``x`` onto ``grid`` (NaN outside).

    Parameters
    ----------
    values, x : ndarray (..., n_axles, N)
        Series in time and the axle positions at those times (increasing), m.
    grid : ndarray (K,)
        Uniform positions, m.
    """
    values = np.asarray(values, dtype=float)
    out = np.empty(values.shape[:-1] + (len(grid),))
    for idx in np.ndindex(values.shape[:-1]):
        xi = x[idx[-1]] if x.ndim == 2 else x[idx]
        out[idx] = np.interp(grid, xi, values[idx], left=np.nan, right=np.nan)
    return out


def position_grid(x_min: float, x_max: float, dx: float) -> np.ndarray:
    """Uniform grid of multiples of ``dx`` covering [x_min, x_max], m."""
    k0, k1 = int(np.ceil(x_min / dx)), int(np.floor(x_max / dx))
    return np.arange(k0, k1 + 1) * dx


def bandpass(y, dx: float, lam_min: float = 1.0, lam_max: float = 25.0, order: int = 4, axis=-1):
    """Zero-phase Butterworth band-pass of a spatial series between two wavelengths.

    Parameters
    ----------
    y : ndarray
        Series on a uniform grid of spacing ``dx`` (m); must be finite.
    lam_min, lam_max : float
        Shortest and longest wavelength kept, m (EN 13848 D1 band: 3-25 m).
    """
    from scipy.signal import butter

    from .zerophase import sosfiltfilt

    nyq = 0.5 / dx
    lo, hi = 1.0 / lam_max, min(1.0 / lam_min, 0.99 * nyq)
    sos = butter(order, [lo / nyq, hi / nyq], btype="band", output="sos")
    return sosfiltfilt(sos, np.asarray(y, dtype=float), axis=axis)


def band_relative_error(true, est, dx: float, lam_min: float = 1.0, lam_max: float = 25.0):
    """Relative RMS error of ``est`` against ``true`` in a wavelength band (finite parts)."""
    true, est = np.asarray(true, float), np.asarray(est, float)
    ok = np.isfinite(true) & np.isfinite(est)
    # Compare on the longest finite stretch; filter edges are trimmed by one long wavelength.
    bt, be = bandpass(true[ok], dx, lam_min, lam_max), bandpass(est[ok], dx, lam_min, lam_max)
    trim = int(lam_max / dx)
    if len(bt) > 4 * trim:
        bt, be = bt[trim:-trim], be[trim:-trim]
    return float(np.sqrt(np.mean((be - bt) ** 2)) / np.sqrt(np.mean(bt**2)))
