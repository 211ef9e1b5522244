"""From a batch to its :class:`~.problem.CalibrationProblem`: the checks, the speeds, the
discretisation (:mod:`.problem` describes the objective and the discretisation).

:func:`build_problem` refuses what it cannot calibrate with one line
(:class:`~.problem.CalibrationError`): too short a common off-bridge stretch, a track too
smooth, two axles of a bogie that disagree (units, signs, ``L_b``), a geometry that the
records contradict, a record that ends before its last off-bridge axle.
"""

from __future__ import annotations

import functools
import warnings
from dataclasses import replace

import numpy as np
from scipy.ndimage import spline_filter1d
from scipy.signal import butter

from ..apparent_profile import first_order_filter, measured_states
from ..batch import CARRIAGE, LOCAL_KEYS, Batch
from ..properties import default_properties
from ..zerophase import sosfiltfilt  # scipy's, its initial conditions designed once
from .problem import CalibrationError, CalibrationProblem, ProblemOptions
from .speed import (
    AGREEMENT,
    MIN_AXLE_CORRELATION,
    MIN_CORRELATION,
    MIN_WINDOW_M,
    best_speed,
    geometry_hint,
    gps_speed_hint,
    run_speeds,
)

#: Shortest common off-bridge stretch the calibration accepts, m: the body's bounce and
#: pitch modes (about 1-1.5 Hz) have wavelengths of 20-30 m at service speeds, and the
#: masses are only determined with at least about two of them in the record.
MIN_CALIBRATION_M = 40.0

#: Least RMS of the off-bridge AP at 1-8 m wavelengths for the calibration to have
#: track to work on, m. Measured 190-340 µm on every batch we have (five configurations,
#: the independent samples); 0.0 on the bare beam of Section 5, where the low agreement of
#: the axles (0.73) is then no sign of wrong units.
MIN_TRACK_RMS_M = 10e-6


@functools.lru_cache(maxsize=64)
def _butter_lowpass(f_cut: float, fs: float) -> np.ndarray:
    """The 6th-order Butterworth low-pass of :func:`_lowpass_decimate`, designed once per
    cut-off (the fleet globals' Jacobian filters thousands of records with a few)."""
    return butter(6, f_cut, fs=fs, output="sos")


def _lowpass_decimate(y, fs, f_cut, fs_new):
    """Zero-phase Butterworth low-pass at ``f_cut`` then decimation to ~``fs_new``."""
    q = max(int(np.floor(fs / fs_new)), 1)
    if f_cut < 0.45 * fs:
        sos = _butter_lowpass(float(f_cut), float(fs)).copy()
        y = sosfiltfilt(sos, y, axis=-1)
    return y[..., ::q], q / fs


def check_axle_agreement(path, correlations, rms_m, hint=None) -> None:
    """Raise :class:`CalibrationError` when a bogie's two axles do not see the same rail.

    Parameters
    ----------
    path : path of the batch (for the message)
    correlations : array (n_runs,)
        Delay-aligned correlation of the off-bridge APs of axles 1 and 2 per run
        (:func:`railopt.calibration.speed.run_speeds`, ``"axles"``).
    rms_m : array (n_runs,)
        RMS of axle 1's band-passed off-bridge AP per run, m: below
        :data:`MIN_TRACK_RMS_M` the track is too smooth to align or calibrate on (an
        error of its own, whatever the correlation).
    hint : callable, optional
        Called when the axles disagree; a message it returns (e.g.
        :func:`railopt.calibration.speed.gps_speed_hint`) replaces the one about the
        bogie signals' units.
    """
    rms_m, correlations = np.asarray(rms_m, float), np.asarray(correlations, float)
    aligned = np.isfinite(rms_m)  # a run too short to align its axles has no estimate
    if not aligned.any():
        raise CalibrationError(
            f"{path}: too little off-bridge track to align the two axles of bogie 1 in any "
            f"run (at least {MIN_WINDOW_M:g} m after the first 0.5 s of the record needed)"
        )
    rms_m, correlations = rms_m[aligned], correlations[aligned]
    rms = float(np.median(rms_m))
    # First: on a featureless track the alignment (and so the speeds) is noise, even
    # where it happens to correlate well.
    if rms < MIN_TRACK_RMS_M:
        raise CalibrationError(
            f"{path}: the track before the bridge is too smooth to calibrate on (its "
            f"apparent profile has {rms * 1e6:.1f} µm RMS at 1-8 m wavelengths, at least "
            f"{MIN_TRACK_RMS_M * 1e6:g} µm needed): the self-calibration of Section 4 "
            "finds the speeds and masses from the track's irregularities"
        )
    med = float(np.median(correlations))
    if med >= MIN_AXLE_CORRELATION:
        return
    cause = hint() if hint is not None else None
    if cause:
        raise CalibrationError(f"{path}: {cause}")
    raise CalibrationError(
        f"{path}: the two axles of bogie 1 do not see the same track off the bridge "
        f"(median correlation of their APs {med:.2f}, at least {MIN_AXLE_CORRELATION:g} "
        "expected): check the units of the bogie signals (m/s², rad/s), their signs "
        "(down positive; pitch positive when the leading end moves down) and "
        "vehicle.global.L_b (a bogie's centre to each of its axles)"
    )


def checked_speeds(batch: Batch, props, analysis: str = "carriage") -> list[dict]:
    """Delay-based speed estimates of every run (:func:`run_speeds`), once the checks they
    allow have passed: the units and signs of the bogie signals
    (:func:`check_axle_agreement`, with :func:`gps_speed_hint`) and a carriage's geometry
    (:func:`geometry_hint`). The speed is the run's, whatever the analysis model, so a
    carriage batch is always read with every bogie it has.

    Raises
    ------
    CalibrationError
        One line naming the batch and what does not fit.
    """
    speed_model = "carriage" if batch.vehicle.model == CARRIAGE else analysis
    ests = [run_speeds(batch, props, i, speed_model) for i in range(len(batch.runs))]
    axles = [e["axles"] for e in ests]
    check_axle_agreement(
        batch.path,
        [a.correlation for a in axles],
        [a.rms_m for a in axles],
        hint=lambda: gps_speed_hint(batch, props, speed_model),
    )
    if speed_model == "carriage" and (why := geometry_hint(batch, props, ests)):
        raise CalibrationError(f"{batch.path}: {why}")
    return ests


def _check_length(batch: Batch, x_start, opt: ProblemOptions) -> float:
    """The common off-bridge stretch's start (m, < 0) from each run's first usable
    position ``x_start``; :class:`CalibrationError` when it leaves less than
    :data:`MIN_CALIBRATION_M` before the margin."""
    k = int(np.argmax(x_start))
    length = -opt.margin_m - float(x_start[k])
    if length < MIN_CALIBRATION_M:
        raise CalibrationError(
            f"{batch.path}: only {max(length, 0):.1f} m of off-bridge track common to all runs "
            f"(run {batch.runs[k].file} is the shortest); calibration needs at least "
            f"{MIN_CALIBRATION_M:g} m"
        )
    return float(x_start[k])


def _speed_priors(batch: Batch, props, analysis: str, opt, speeds_prior):
    """Each run's delay-based speed (sd, correlation), the prior's centre, sd and box.

    Returns ``gps, t_entry, (dspeed, dsd, corr), (v_prior, v_sd, v_lo, v_hi)``.
    """
    n = len(batch.runs)
    gps = np.array([r.speed_gps_mps for r in batch.runs])
    t_entry = np.array([r.bridge_entry_time_s for r in batch.runs])
    # Records too short even at the fastest speed a GPS reading allows are refused before
    # the speeds are estimated: on a few metres the alignment is noise, and its low
    # correlation would be blamed on the units of the signals.
    _check_length(batch, (1 + AGREEMENT["gps"]) * gps * (opt.t_skip_s - t_entry), opt)
    dspeed = np.empty(n)
    dsd = np.empty(n)
    corr = np.empty(n)
    for i, est in enumerate(checked_speeds(batch, props, analysis)):
        best = best_speed(est, gps[i])
        if best is None:  # no alignment to trust: the GPS reading, with a wide sd
            dspeed[i], dsd[i], corr[i] = gps[i], 0.05 * gps[i], 0.0
        else:
            dspeed[i], dsd[i], corr[i] = best.speed_mps, best.sd_mps, best.correlation
    v_prior = dspeed if speeds_prior is None else np.asarray(speeds_prior)
    v_sd = np.maximum(dsd, opt.speed_prior_sd_min * v_prior)
    bound = np.maximum(opt.speed_bound, 3 * v_sd / v_prior)
    v_lo, v_hi = v_prior * (1 - bound), v_prior * (1 + bound)
    return gps, t_entry, (dspeed, dsd, corr), (v_prior, v_sd, v_lo, v_hi)


def _run_operators(batch: Batch, props, analysis: str, opt, t_entry, offsets, v_lo, f_cut,
                   fs_base_target):  # fmt: skip
    """Every run's AP operator off the bridge, low-passed, decimated and as B-spline
    coefficients: ``base_coef, dt_base, body_force, dt_body, body_c, body_k, Pc, Pk``."""
    n, fs = len(batch.runs), batch.sample_rate_hz
    bases, forces = [], []
    Pc = Pk = None
    body_c = body_k = np.zeros(0)
    dt_base = dt_body = None
    for i, run in enumerate(batch.runs):
        sysm = props.vehicle(i, analysis).system()
        base, q, pc, pk, bc, bk = _operator_parts(sysm, run.signals, batch.dt)
        # Only the off-bridge part (+ a filter margin) is needed.
        t_stop = t_entry[i] + (offsets[-1] - opt.margin_m + 5.0) / v_lo[i] + 2.0 / f_cut
        n_keep = min(int(np.ceil(t_stop * fs)) + 1, base.shape[-1])
        base = base[:, :n_keep]
        bdec, dt_base = _lowpass_decimate(base, fs, f_cut, fs_base_target)
        bases.append(spline_filter1d(bdec, order=3, axis=-1, mode="mirror"))
        if q.shape[0]:
            qdec, dt_body = _lowpass_decimate(
                q[:, :n_keep], fs, min(f_cut, opt.body_rate_hz / 4), opt.body_rate_hz
            )
            qdec = qdec - qdec[:, :1]  # from rest: no force at t = 0 (as in the inverse)
            forces.append(qdec)
            Pc, Pk, body_c, body_k = pc, pk, bc, bk
    N = max(b.shape[-1] for b in bases) + 4
    base_coef = np.zeros((n, len(offsets), N))
    for i, b in enumerate(bases):
        base_coef[i, :, : b.shape[-1]] = b
        base_coef[i, :, b.shape[-1] :] = b[:, -1:]
    if forces:
        Nb = max(f.shape[-1] for f in forces) + 2
        body_force = np.zeros((n, len(body_c), Nb))
        for i, f in enumerate(forces):
            body_force[i, :, : f.shape[-1]] = f
            body_force[i, :, f.shape[-1] :] = f[:, -1:]
    else:
        body_force = np.zeros((n, 0, 2))
        dt_body = dt_base
        Pc = np.zeros((len(offsets), 0))
        Pk = np.zeros((len(offsets), 0))
    return base_coef, dt_base, body_force, dt_body, body_c, body_k, Pc, Pk


def _with_sigma(prob: CalibrationProblem, dx: float, opt) -> CalibrationProblem:
    """The problem with its σ set from the misfit at its start point."""
    n, offsets, grid = len(prob.files), prob.offsets, prob.grid
    # σ: RMS misfit per grid point at the start point, inflated so that the K correlated
    # grid points of an axle count as the L / (λ_min / 2) independent samples they hold.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        raw = float(prob.data_misfit(prob.grid_aps(prob.start())))
    per_point = raw / (n * len(offsets) * len(grid))
    independence = min(2 * dx / opt.min_wavelength_m, 1.0)
    sigma = float(np.sqrt(per_point / independence)) if per_point > 0 else 1e-9
    return replace(prob, sigma=sigma, info=prob.info | {"sigma_start_m": np.sqrt(per_point)})


def build_problem(
    batch: Batch,
    analysis: str = "carriage",
    options: ProblemOptions | None = None,
    speeds_prior: np.ndarray | None = None,
) -> CalibrationProblem:
    """Build the calibration problem of a batch (off-bridge data only).

    Parameters
    ----------
    batch : Batch
    analysis : {"carriage", "halfcar"}
        ``"halfcar"``: the half-car standing for bogie 1 (Section 6.2) has no local
        mass unknowns (its masses are the bogie's, global); only the speeds are found.
    options : ProblemOptions
    speeds_prior : ndarray (n,), optional
        Centre of the speed prior (default: the delay-based speeds of :mod:`.speed`).

    Raises
    ------
    CalibrationError
        If the common off-bridge stretch is too short, or the priors are unusable.
    """
    opt = options or ProblemOptions()
    props = default_properties(batch)
    n = len(batch.runs)
    if batch.vehicle.model != CARRIAGE:
        # A 2-axle batch: its local masses are those of the measured body itself; they
        # enter the AP linearly, but the objective of Eq 11 with two axles determines
        # little beyond the speed, so the site means are kept (as for the half-car).
        local_keys: tuple[str, ...] = ()
    else:
        local_keys = LOCAL_KEYS[CARRIAGE] if analysis == "carriage" else ()
    fs = batch.sample_rate_hz

    # --- speeds: delay-based estimates, the prior centre
    gps, t_entry, (dspeed, dsd, corr), (v_prior, v_sd, v_lo, v_hi) = _speed_priors(
        batch, props, analysis, opt, speeds_prior
    )
    bad = corr < MIN_CORRELATION  # the runs on their GPS reading

    # --- band and rates
    f_cut = float(v_prior.min() / opt.min_wavelength_m)
    fs_base_target = min(opt.base_oversampling * f_cut, fs)
    dx = opt.dx_m or opt.min_wavelength_m / 4

    # --- grid: every axle of every run inside [t_skip, its own bridge entry - margin]
    sys0 = props.vehicle(0, analysis).system()
    offsets = np.asarray(sys0.axle_offsets_m, float)
    x_lo = _check_length(batch, v_lo * (opt.t_skip_s - t_entry), opt)  # axle 1 at t_skip
    x_hi = -opt.margin_m
    grid = np.arange(np.ceil(x_lo / dx), np.floor(x_hi / dx) + 1) * dx

    # --- per run: base and body forcing
    base_coef, dt_base, body_force, dt_body, body_c, body_k, Pc, Pk = _run_operators(
        batch, props, analysis, opt, t_entry, offsets, v_lo, f_cut, fs_base_target
    )
    # the grid must stay inside every run's samples at every allowed speed
    tmax = np.max(t_entry + (grid[-1] + offsets[-1]) / v_lo)
    body_short = len(body_c) and tmax / dt_body + 3 > body_force.shape[-1]
    if tmax / dt_base + 3 > base_coef.shape[-1] or body_short:
        raise CalibrationError(f"{batch.path}: a run record ends before its last off-bridge axle")

    # --- scaling, priors, box
    mean = batch.vehicle.local_mean
    m_ref = np.array([mean[k] for k in LOCAL_KEYS[batch.vehicle.model]])
    theta_ref = np.column_stack([np.tile(m_ref, (n, 1)), v_prior])
    prior_sd = np.column_stack([np.tile(opt.mass_prior_sd * m_ref, (n, 1)), v_sd])
    lower = np.column_stack([np.tile(0.4 * m_ref, (n, 1)), v_lo])
    upper = np.column_stack([np.tile(2.5 * m_ref, (n, 1)), v_hi])

    V = np.vander((grid - grid.mean()) / max(np.ptp(grid), 1e-9), opt.degree + 1)
    Q, _ = np.linalg.qr(V)
    prob = CalibrationProblem(
        files=tuple(r.file for r in batch.runs),
        analysis=analysis,
        local_keys=local_keys,
        grid=grid,
        offsets=offsets,
        t_entry=t_entry,
        base_coef=base_coef,
        dt_base=dt_base,
        body_force=body_force,
        dt_body=dt_body,
        body_c=body_c,
        body_k=body_k,
        Pc=Pc,
        Pk=Pk,
        Q=Q,
        theta_ref=theta_ref,
        prior_mean=theta_ref.copy(),
        prior_sd=prior_sd,
        lower=lower,
        upper=upper,
        sigma=1.0,
        gps=gps,
        delay_speed=dspeed,
        delay_sd=dsd,
        options=opt,
        info={"f_cut_hz": f_cut, "delay_correlation": corr, "delay_failed": bad},
    )
    return _with_sigma(prob, dx, opt)


def _operator_parts(sysm, signals, dt):
    """base (A, N), body forcing through the wheel filter (J, N), Pc, Pk, c_j, k_j.

    The same split as :class:`railopt.apparent_profile.ProfileOperator`, with the wheel
    filter applied to the body forcing q_j instead of to the body response (LTI).
    """
    from scipy.signal import lfilter

    M, C, K, S = sysm.M, sysm.C, sysm.K, sysm.S
    n = M.shape[0]
    sig = {c: signals[c] for c in sysm.channels}
    m_idx, um, vm, am = measured_states(sysm, sig, dt)
    b_idx = [i for i in range(n) if i not in m_idx]
    Sm_inv = np.linalg.inv(S[m_idx])
    bp, ap = first_order_filter(sysm.k_p, sysm.c_p, dt)
    mi = np.ix_(m_idx, m_idx)
    F0 = M[mi] @ am + C[mi] @ vm + K[mi] @ um
    base = lfilter(bp, ap, Sm_inv @ F0, axis=-1)
    if not b_idx:
        z = np.zeros((S.shape[1], 0))
        return base, np.zeros((0, base.shape[-1])), z, z, np.zeros(0), np.zeros(0)
    q = -(C[np.ix_(b_idx, m_idx)] @ vm + K[np.ix_(b_idx, m_idx)] @ um)
    q = lfilter(bp, ap, q, axis=-1)
    Pc = Sm_inv @ C[np.ix_(m_idx, b_idx)]
    Pk = Sm_inv @ K[np.ix_(m_idx, b_idx)]
    sub = np.ix_(b_idx, b_idx)
    return base, q, Pc, Pk, np.diag(C[sub]).copy(), np.diag(K[sub]).copy()
