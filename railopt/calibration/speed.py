"""Speed of a run from the delay between its axles, without any optimisation.

Every axle of the carriage runs over the same track: the apparent profile under axle h is
the one under axle 1 delayed by ``offset_h / v`` (offsets 2·L_b within a bogie and 2·L_v
between the bogies). The delay that best aligns the off-bridge APs of two axles gives the
speed. The long baseline (bogie 1 → bogie 2, 2·L_v ≈ 19 m) gives it to a fraction of a
per mille; the short one (2·L_b ≈ 2.6 m) is an independent, coarser check. The APs are
computed with the reference properties: a few per cent error there changes their shape
slightly but not where the features of the track are, so the delay is insensitive to it.

The band-pass keeps 1-8 m wavelengths (see :data:`ALIGN_BAND_M`). The search covers
0.5–2× the GPS speed (a GPS reading can be badly off); the delay is
first found on a coarse grid by normalised correlation, then refined by least squares on
a cubic spline of the delayed signal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import make_interp_spline
from scipy.optimize import minimize_scalar
from scipy.signal import butter

from ..memo import Memo, content_key
from ..zerophase import sosfiltfilt

#: Wavelength band used for aligning two axles, m. Short wavelengths are the track's own
#: features; longer ones carry the body's bounce and pitch (≈ 1-1.5 Hz), which the two
#: bogies see with opposite pitch phase and which wrong global properties distort. On the
#: independent sample batches the 1-8 m band gives the speed to ~0.005 %, 2-15 m is biased
#: by ~0.2 % and 1.5-30 m by up to 1.2 % (``scripts/compare_solvers.py`` reports it).
ALIGN_BAND_M = (1.0, 8.0)
#: Least length of track the two aligned records must share, m (the band's longest
#: wavelength). Below it a bogie-to-bogie alignment on 55 m of approach gave 15.5 m/s
#: with a correlation of 1.000 (over 0.4 m) for a run at 27.0 m/s.
MIN_WINDOW_M = ALIGN_BAND_M[1]
#: Least correlation of a trusted alignment.
MIN_CORRELATION = 0.8
#: Least median (over the runs) of the delay-aligned correlation between the off-bridge
#: APs of a bogie's two axles, computed with the reference properties. Both axles roll
#: over the same rail, so it is 0.98-1.00 on every batch we have (four simulator
#: configurations with and without noise, the independent samples); bogie signals in
#: other units or with the other sign convention break the agreement (accelerations in
#: g: 0.81; pitch rates in deg/s: 0.77; pitch sign flipped: 0.35) and would otherwise
#: give wrong numbers without a word.
MIN_AXLE_CORRELATION = 0.9
#: Largest relative difference between the bogie-to-bogie speed and the axle-to-axle one
#: (or, without the latter, the GPS reading) for the former to be trusted. A correlation
#: alone is weak evidence over a short window: the 1-8 m band of a real track is dominated
#: by its longest waves, a few of which fit in 10-20 m, and a wrong delay can correlate
#: above 0.8 there (33.9 m/s at 0.85 for a run at 22 m/s). The axle-to-axle speed is
#: biased by the reference properties' errors (+2.7 to +3.2 % on the blind test, whose
#: globals are 5 % off; 0.2-0.3 % on the samples); a GPS reading can be 10 % off.
#: Within that tolerance the bogie-to-bogie speed is kept with its own sd: on short
#: stretches the calibration's data term hardly fixes the speed, and a wider prior let
#: it drift by 1 % (55 m of approach: D 3.9 points off against 0.6 with the estimate's sd).
AGREEMENT = {"axles": 0.05, "gps": 0.12}


@dataclass(frozen=True)
class DelaySpeed:
    """Speed of one run from the delay between two axles.

    Attributes
    ----------
    speed_mps : float
        Estimated speed, m/s.
    sd_mps : float
        Standard error from the curvature of the alignment misfit, m/s.
    correlation : float
        Normalised correlation of the aligned APs (1 = identical shapes).
    baseline_m : float
        Distance between the two axles, m.
    rms_m : float
        RMS of the leading axle's band-passed AP over the aligned window, m (how much
        track there is to align on).
    """

    speed_mps: float
    sd_mps: float
    correlation: float
    baseline_m: float
    rms_m: float = float("nan")


def _bandpass(y, fs, v, band_m=ALIGN_BAND_M):
    lo = v / band_m[1]
    hi = min(v / band_m[0], 0.45 * fs)
    sos = butter(4, [lo, hi], btype="band", fs=fs, output="sos")
    return sosfiltfilt(sos, y, axis=-1)


def _detrend(y):
    """Remove a quadratic in time (drift of the double integration, offsets)."""
    x = np.linspace(-1, 1, len(y))
    return y - np.polyval(np.polyfit(x, y, 2), x)


def delay_speed(
    lead,
    trail,
    dt: float,
    baseline_m: float,
    t_end: float,
    v_guess: float,
    t_start: float = 0.5,
    edge_s: float = 0.3,
) -> DelaySpeed:
    """Speed from the delay between the APs of a leading and a trailing axle.

    Parameters
    ----------
    lead, trail : ndarray (N,)
        APs in time of the two axles, m (drift may be present: they are band-passed).
    dt : float
        Sample interval, s.
    baseline_m : float
        Distance between the two axles, m.
    t_end : float
        Last time at which the *leading* axle is still off the bridge, s.
    v_guess : float
        Approximate speed (GPS), m/s; the search covers 0.5–2× it.
    t_start, edge_s : float
        Start of the usable record and the part before ``t_end`` left out (filter edges), s.

    Returns
    -------
    DelaySpeed
    """
    fs = 1.0 / dt
    # Cut both records where the leading axle reaches the bridge, *before* filtering: a
    # zero-phase filter would otherwise spread the bridge's deflection backwards.
    n_end = int(np.floor(t_end / dt)) + 1
    a = _bandpass(_detrend(np.asarray(lead, float)[:n_end]), fs, v_guess)
    b = _bandpass(_detrend(np.asarray(trail, float)[:n_end]), fs, v_guess)
    t = np.arange(len(a)) * dt
    t_end = t[-1] - edge_s
    spl = make_interp_spline(t, a, k=3)

    def window(tau):
        # trailing axle at time s saw the lead's profile at s - tau: s in [t_start+tau, t_end]
        return (t >= t_start + tau) & (t <= t_end)

    # A correlation over a few metres of track means nothing (a short smooth piece of any
    # two signals correlates): the aligned window must hold MIN_WINDOW_M of track. Where
    # no delay leaves that much, there is no estimate.
    n_min = max(10, int(np.ceil(MIN_WINDOW_M / v_guess / dt)))

    def misfit(tau):
        ok = window(tau)
        if ok.sum() < n_min:
            return np.inf, 0.0
        pred = spl(t[ok] - tau)
        obs = b[ok]
        corr = float(pred @ obs / np.sqrt((pred @ pred) * (obs @ obs) + 1e-300))
        return float(np.mean((obs - pred) ** 2)), corr

    taus = np.arange(baseline_m / (2 * v_guess), baseline_m / (0.5 * v_guess), dt / 2)
    # Only delays that leave the least window (a preference for longer windows would cut
    # off the true delay of a short record: 9 % off at 32 m/s on 60 m).
    taus = taus[taus <= t_end - t_start - n_min * dt]
    if not len(taus):
        return DelaySpeed(np.nan, np.nan, 0.0, baseline_m)
    corrs = _coarse_correlations(spl, t, b, taus, t_start, t_end, n_min)
    k = int(np.argmax(corrs))
    lo, hi = taus[max(k - 2, 0)], taus[min(k + 2, len(taus) - 1)]
    res = minimize_scalar(
        lambda s: misfit(s)[0], bounds=(lo, hi), method="bounded", options={"xatol": 1e-7}
    )
    tau = float(res.x)
    mse, corr = misfit(tau)
    # Standard error of tau from the Gauss-Newton curvature: var = s² / Σ (d pred / d tau)².
    ok = window(tau)
    slope = spl(t[ok] - tau, 1)
    n_eff = max(ok.sum() * dt * 2 * v_guess / ALIGN_BAND_M[0], 1.0)  # independent samples
    var_tau = mse / max(slope @ slope * n_eff / ok.sum(), 1e-300)
    v = baseline_m / tau
    rms = float(np.sqrt(np.mean(a[window(0.0)] ** 2)))
    return DelaySpeed(v, v * np.sqrt(var_tau) / tau, corr, baseline_m, rms)


def _coarse_correlations(
    spl, t, b, taus, t_start: float, t_end: float, n_min: int = 10
) -> np.ndarray:
    """Normalised correlation of ``spl(t − tau)`` with ``b`` over the window of each tau
    (``t_start + tau ≤ t ≤ t_end``; 0 for fewer than ``n_min`` samples), for ``taus``
    half a sample apart.

    The spline is evaluated only twice, at ``t − taus[0]`` and ``t − taus[1]``: the grid
    of tau ``taus[2m + p]`` is that of ``taus[p]`` shifted by m samples. Every window's
    sums of squares are differences of cumulative sums, and its cross sum the lag-m
    term of one FFT cross-correlation per grid less the few products before the window
    (one sample apart at most on a uniform record). Why: the loop over the thousand-odd
    taus of a record cost 14 ms, a tenth of a batch's speed estimation. The values are
    those of evaluating the spline at every tau to round-off (~1e-13), far below the
    differences between neighbouring taus that the coarse search compares.
    """
    from scipy.signal import correlate

    i1 = int(np.searchsorted(t, t_end, "right"))  # t <= t_end
    i0 = np.searchsorted(t, t_start + taus, "left")  # t >= t_start + tau
    corrs = np.zeros(len(taus))
    j = np.flatnonzero(i1 - i0 >= n_min)
    if i1 == 0 or not len(j):
        return corrs
    b = np.asarray(b, float)[:i1]
    # Cumulative sums from the first sample any window holds: the spline extrapolated
    # before it would swamp them.
    b0 = int(i0[j].min())
    sq_b = np.concatenate([[0.0], np.cumsum(b[b0:] ** 2)])
    for p in range(min(2, len(taus))):
        jp = j[j % 2 == p]
        if not len(jp):
            continue
        m, lo = jp // 2, i0[jp]
        s = int(np.min(lo - m))  # first sample of the grid in any window
        g = spl(t[s:i1] - taus[p])  # the grid from sample s on
        sq_g = np.concatenate([[0.0], np.cumsum(g * g)])
        # cross[m] = Σ_{k ≥ 0} g[k] b[s + k + m]; the window starts at k = lo − m − s ≥ 0
        cross = correlate(b[s:], g, mode="full", method="fft")[len(g) - 1 :]
        po = cross[m]
        for k in range(int(np.max(lo - m - s))):
            po = po - np.where(lo - m - s > k, g[k] * b[np.minimum(s + k + m, i1 - 1)], 0.0)
        pp = sq_g[i1 - m - s] - sq_g[lo - m - s]
        oo = sq_b[i1 - b0] - sq_b[lo - b0]
        corrs[jp] = po / np.sqrt(pp * oo + 1e-300)
    return corrs


def run_speeds(batch, props, i: int, analysis: str = "carriage") -> dict[str, DelaySpeed]:
    """Delay-based speeds of run ``i``: ``"bogies"`` (axle 1 → the first axle of the next
    bogie, when there is one) and ``"axles"`` (axle 1 → axle 2).

    Parameters
    ----------
    batch : Batch
    props : Properties
        Properties to compute the APs with (the reference ones are fine).
    i : int
        Run index.
    analysis : {"carriage", "halfcar"}

    Remembered by the content of the run's signals, the vehicle's matrices, the entry
    time and the GPS speed (:mod:`railopt.memo`).
    """
    run = batch.runs[i]
    sysm = props.vehicle(i, analysis).system()
    signals = [np.asarray(run.signals[c], dtype=float) for c in sysm.channels]
    key = content_key(
        signals,
        [sysm.M, sysm.C, sysm.K, sysm.S, sysm.axle_offsets_m, sysm.k_p, sysm.c_p],
        [sysm.acc_dofs, sysm.rate_dofs, float(batch.dt)],
        [float(run.bridge_entry_time_s), float(run.speed_gps_mps)],
    )
    return dict(_SPEEDS.get(key, lambda: _run_speeds(batch, props, i, analysis)))


#: Delay-based speeds of recent records, by the content of what they are computed from
#: (a batch's calibration and its globals' fit check the same records' speeds).
_SPEEDS = Memo(256)


def _run_speeds(batch, props, i: int, analysis: str) -> dict[str, DelaySpeed]:
    """:func:`run_speeds` computed."""
    run = batch.runs[i]
    ap, offs = _run_ap(batch, props, i, analysis)
    out = {}
    pairs = {"axles": 1}
    if len(offs) > 2:
        pairs["bogies"] = 2
    for name, h in pairs.items():
        out[name] = delay_speed(
            ap[0],
            ap[h],
            batch.dt,
            float(offs[h] - offs[0]),
            run.bridge_entry_time_s,
            run.speed_gps_mps,
        )
    return out


def _run_ap(batch, props, i: int, analysis: str):
    """APs in time of run ``i`` (reference properties) and the axle offsets, m."""
    from ..apparent_profile import apparent_profile

    sysm = props.vehicle(i, analysis).system()
    signals = {c: batch.runs[i].signals[c] for c in sysm.channels}
    return apparent_profile(sysm, signals, batch.dt), np.asarray(sysm.axle_offsets_m)


#: Units a GPS speed may have been written in by mistake, with their factor to m/s.
SPEED_UNITS = {"km/h": 1 / 3.6, "mph": 0.44704, "knots": 0.514444}


def gps_speed_hint(batch, props, analysis: str = "carriage", runs: int = 3) -> str | None:
    """Why a bogie's two axles do not align, when the GPS speeds are the cause; else None.

    The alignment searches 0.5-2× the GPS speed: a speed in km/h puts the true one
    outside. The axles of the first ``runs`` runs are aligned again around the GPS
    speed read in each of :data:`SPEED_UNITS` and around 1/4 and 4 times it.
    """
    n = min(runs, len(batch.runs))
    aps = [_run_ap(batch, props, i, analysis) for i in range(n)]
    for f in [*SPEED_UNITS.values(), 0.25, 4.0]:
        est = []
        for i, (ap, offs) in enumerate(aps):
            run = batch.runs[i]
            e = delay_speed(
                ap[0],
                ap[1],
                batch.dt,
                float(offs[1] - offs[0]),
                run.bridge_entry_time_s,
                f * run.speed_gps_mps,
            )
            est.append((e, run))
        if np.median([e.correlation for e, _ in est]) < MIN_AXLE_CORRELATION:
            continue
        e, run = max(est, key=lambda er: er[0].correlation)
        ratio = e.speed_mps / run.speed_gps_mps  # the GPS reading times this is in m/s
        if 0.5 <= ratio <= 2.0:
            continue  # inside the window searched first: not the GPS speeds' fault
        # the unit is the one the found speed fits, not the window that found it
        unit = min(SPEED_UNITS, key=lambda u: abs(ratio / SPEED_UNITS[u] - 1))
        unit = unit if abs(ratio / SPEED_UNITS[unit] - 1) < 0.15 else None
        if unit:
            said = f"they look like {unit}"
        elif ratio < 1:
            said = f"they are {1 / ratio:.2f} times too high"
        else:
            said = f"they are {ratio:.2f} times too low"
        return (
            f"the GPS speeds do not fit the records: the two axles of bogie 1 align at "
            f"{e.speed_mps:.1f} m/s in {run.file}, whose speed_gps_mps is "
            f"{run.speed_gps_mps:g}; speed_gps_mps must be in m/s and {said}"
        )
    return None


def best_speed(est: dict[str, DelaySpeed], gps_mps: float) -> DelaySpeed | None:
    """The speed estimate of a run to trust, or None (then the GPS reading is all there is).

    The bogie-to-bogie estimate where it aligns and agrees with the axle-to-axle one
    (:data:`AGREEMENT`), else the axle-to-axle one where it aligns.

    Parameters
    ----------
    est : dict
        :func:`run_speeds` of the run.
    gps_mps : float
        The run's GPS speed, m/s.
    """
    axles, bogies = est["axles"], est.get("bogies")
    axles_ok = axles.correlation >= MIN_CORRELATION
    if bogies is not None and bogies.correlation >= MIN_CORRELATION:
        ref, tol = (axles.speed_mps, "axles") if axles_ok else (gps_mps, "gps")
        if abs(bogies.speed_mps / ref - 1) <= AGREEMENT[tol]:
            return bogies
    return axles if axles_ok else None


def geometry_hint(batch, props, est: list[dict[str, DelaySpeed]]) -> str | None:
    """Why a carriage's two speed estimates disagree, when its geometry is the cause;
    else None.

    The axle-to-axle delay gives the speed with ``2 L_b`` and the bogie-to-bogie one with
    ``2 L_v``; on every batch we have they agree where the record holds both, and
    :func:`best_speed` takes the latter. Where most runs do not:

    * both pairs align but at speeds that differ: the one that agrees with the GPS
      readings (:data:`AGREEMENT`) while the other does not has the right spacing, and
      the other spacing follows from the ratio of the speeds;
    * the bogies do not align at ``2 L_v``: bogie 2 is searched at 1-64 m behind bogie 1
      (at the axles' speed) in the run with the most track before the bridge.

    Parameters
    ----------
    batch : Batch
        A carriage batch.
    props : Properties
        The reference properties (those of the estimates).
    est : list of dict
        :func:`run_speeds` of every run.
    """
    both = [
        (i, e, batch.runs[i].speed_gps_mps)
        for i, e in enumerate(est)
        if "bogies" in e and np.isfinite(e["bogies"].speed_mps)
    ]
    if not both:
        return None
    if np.mean([best_speed(e, g) is e["bogies"] for _, e, g in both]) >= 0.5:
        return None
    sysm = props.vehicle(0, "carriage").system()
    offs = np.asarray(sysm.axle_offsets_m, float)
    axle_m, bogie_m = float(offs[1] - offs[0]), float(offs[2] - offs[0])
    check_lb = "check vehicle.global.L_b (a bogie's centre to each of its axles, m)"
    check_lv = "check vehicle.global.L_v (the body's centre of mass to each bogie centre, m)"
    aligned = [
        (e["bogies"].speed_mps, e["axles"].speed_mps, g)
        for _, e, g in both
        if min(e["bogies"].correlation, e["axles"].correlation) >= MIN_CORRELATION
    ]
    if len(aligned) >= 0.5 * len(both):
        vb, va, g = np.array(aligned).T
        ratio = float(np.median(vb / va))
        off_b = abs(np.median(vb / g) - 1) > AGREEMENT["gps"]
        off_a = abs(np.median(va / g) - 1) > AGREEMENT["gps"]
        if off_a and not off_b:
            return (
                f"the axles of bogie 1 are {axle_m * ratio:.2f} m apart in the records (at "
                f"the bogie-to-bogie speed, which agrees with GPS), not 2 L_b = {axle_m:g} m: "
                + check_lb
            )
        if off_b and not off_a:
            return (
                f"bogie 2 follows bogie 1 at {bogie_m / ratio:.1f} m in the records (at the "
                f"axle-to-axle speed, which agrees with GPS), not at 2 L_v = {bogie_m:g} m: "
                + check_lv
            )
        return None
    i = max((i for i, _, _ in both), key=lambda i: batch.runs[i].bridge_entry_time_s)
    run, axles = batch.runs[i], est[i]["axles"]
    v = axles.speed_mps if axles.correlation >= MIN_CORRELATION else run.speed_gps_mps
    ap, _ = _run_ap(batch, props, i, "carriage")
    found = []
    for s in (2.0, 8.0, 32.0):  # each search covers s/2 ... 2 s
        e = delay_speed(ap[0], ap[2], batch.dt, s, run.bridge_entry_time_s, v)
        if np.isfinite(e.speed_mps):
            found.append((e.correlation, s * v / e.speed_mps))
    if not found:
        return None
    corr, spacing = max(found)
    if corr < MIN_AXLE_CORRELATION or abs(spacing / bogie_m - 1) < 0.07:
        return None
    return (
        f"bogie 2 follows bogie 1 at {spacing:.1f} m in {run.file} (correlation {corr:.2f}), "
        f"not at 2 L_v = {bogie_m:g} m: " + check_lv
    )
