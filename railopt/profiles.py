"""Stage 1: batch + properties → apparent profiles of every run on one position grid."""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .apparent_profile import (
    apparent_profile,
    axle_positions,
    dynamic_wheel_loads,
    measured_states,
    off_bridge_detrend,
    position_grid,
    to_grid,
)
from .batch import CARRIAGE, Batch, write_table
from .properties import ANALYSIS_MODELS, Properties

#: Default grid spacing of the position grid, m.
DX_M = 0.05


@dataclass(frozen=True, eq=False)
class RunProfile:
    """Apparent profile of one run, in time and on the batch's position grid.

    Attributes
    ----------
    file : str
    t : ndarray (N,)  times, s
    x : ndarray (n_axles, N)  axle positions relative to the bridge start, m
    ap_time : ndarray (n_axles, N)  AP in time, drift removed, m (positive down)
    drift : ndarray (n_axles, N)  the removed drift polynomial, m
    ap : ndarray (n_axles, K)  AP on the grid, NaN where the axle has no data, m
    speed_mps : float
    axle_loads_N : ndarray (n_axles,)  static axle loads used for the influence line
    dyn_load_N : ndarray (n_axles, N)  dynamic part of each axle's load on the rail, N,
        positive down (:func:`railopt.apparent_profile.dynamic_wheel_loads`); None if not
        computed
    """

    file: str
    t: np.ndarray
    x: np.ndarray
    ap_time: np.ndarray
    drift: np.ndarray
    ap: np.ndarray
    speed_mps: float
    axle_loads_N: np.ndarray
    dyn_load_N: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class BatchProfiles:
    """Apparent profiles of a batch on one grid; ``mean`` is the batch mean per axle."""

    grid: np.ndarray
    runs: tuple[RunProfile, ...]
    analysis: str
    #: False when the analysis model lacks part of the vehicle that recorded the batch
    #: (a half-car standing for one bogie of a carriage: no body forces).
    complete_model: bool = True

    @property
    def stack(self) -> np.ndarray:
        """(n_runs, n_axles, K)"""
        return np.array([r.ap for r in self.runs])

    @property
    def mean(self) -> np.ndarray:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            return np.nanmean(self.stack, axis=0)


#: How a half-car analysis of a carriage's bogie 1 treats the carriage body:
#: ``"delayed"`` or ``"none"`` (see :func:`run_profile`).
HALFCAR_BODIES = ("delayed", "none")


def trailing_from_leading(signals: dict, t, delay_s: float) -> dict:
    """Bogie 2's signals taken as bogie 1's delayed by ``delay_s`` (zero before it).

    The trailing bogie runs over the same track ``delay_s = 2 L_v / v`` later; what
    differs (the body's share of each bogie's motion, ~10 % RMS on the blind test) is
    left out.
    """
    out = dict(signals)
    for c in ("acc", "pitch_rate"):
        out[f"bogie2_{c}"] = np.interp(t - delay_s, t, signals[f"bogie1_{c}"], left=0.0)
    return out


def run_profile(
    batch: Batch,
    props: Properties,
    i: int,
    analysis: str = "carriage",
    grid=None,
    halfcar_body: str = "delayed",
):
    """Apparent profile of run ``i`` (Appendix A), drift removed off the bridge.

    A half-car analysis of a carriage batch reads bogie 1 only. With
    ``halfcar_body="none"`` it is the paper's 2-DOF half-car (Table 6), which lacks the
    force of the carriage body on the bogie (its secondary suspension: 0.3-0.5 mm of AP
    error common to both axles on the blind test). With ``"delayed"`` (default) that
    force comes from the carriage body of the batch's site means, driven by bogie 1's
    record and by its copy delayed by the bogie spacing for the unmeasured bogie 2
    (:func:`trailing_from_leading`); the bogie's own equations are the half-car's.
    """
    run = batch.runs[i]
    speed = props.runs[i].speed_mps
    ap, dq, sysm, _ = run_inverse(batch, props, i, analysis, halfcar_body)
    x = axle_positions(run.time_s, speed, run.bridge_entry_time_s, sysm.axle_offsets_m)
    ap_d, drift = off_bridge_detrend(ap, run.time_s, x)
    if grid is None:
        grid = position_grid(x.min(), x.max(), DX_M)
    return RunProfile(
        run.file,
        run.time_s,
        x,
        ap_d,
        drift,
        to_grid(ap_d, x, grid),
        speed,
        sysm.axle_loads(),
        dq,
    )


def run_inverse(
    batch: Batch,
    props: Properties,
    i: int,
    analysis: str = "carriage",
    halfcar_body="delayed",
    states=None,
):
    """The inverse of run ``i`` in time (Appendix A): its AP, drift kept, and its axles'
    dynamic loads (the body force model of ``halfcar_body``: :func:`run_profile`).

    ``states``: the measured states this returns, from a call with the same speed (they
    depend on the signals alone; the refinement holds them over its trials).

    Returns
    -------
    ap : ndarray (n_axles, N)  m, positive down
    dq : ndarray (n_axles, N)  N, positive down
    system : LinearVehicle  the analysis model's
    states : tuple  :func:`~railopt.apparent_profile.measured_states` of the signals
    """
    if halfcar_body not in HALFCAR_BODIES:
        raise ValueError(f"halfcar_body must be one of {HALFCAR_BODIES}, not {halfcar_body!r}")
    run = batch.runs[i]
    sysm = props.vehicle(i, analysis).system()
    signals = {c: run.signals[c] for c in sysm.channels}
    model, n = sysm, len(sysm.axle_offsets_m)
    if _delayed_body(batch, analysis, halfcar_body):
        model = props.vehicle(i, "carriage").system()
        delay = (model.axle_offsets_m[2] - model.axle_offsets_m[0]) / props.runs[i].speed_mps
        signals = trailing_from_leading(signals, run.time_s, delay)
    # The measured states once for both (their memo's key is a digest of the signals).
    states = states or measured_states(model, signals, batch.dt)
    ap = apparent_profile(model, signals, batch.dt, states)
    dq = dynamic_wheel_loads(model, signals, batch.dt, ap, states)
    return ap[:n], dq[:n], sysm, states


def _delayed_body(batch: Batch, analysis: str, halfcar_body: str) -> bool:
    return analysis == "halfcar" and batch.vehicle.model == CARRIAGE and halfcar_body == "delayed"


def profile_batch(
    batch: Batch,
    props: Properties,
    analysis: str = "carriage",
    dx: float = DX_M,
    progress=None,
    halfcar_body: str = "delayed",
) -> BatchProfiles:
    """Apparent profiles of every run of a batch on one uniform grid.

    Parameters
    ----------
    batch : Batch
    props : Properties
        Global and per-run properties (site means and GPS speeds by default).
    analysis : {"carriage", "halfcar"}
        Model of the analysis; the half-car gives the two axles of bogie 1.
    dx : float
        Grid spacing, m.
    progress : callable, optional
        Wraps the iterable of runs (e.g. a tqdm progress bar).
    halfcar_body : {"delayed", "none"}
        Half-car analysis of a carriage batch: the body force model (:func:`run_profile`).
    """
    lo, hi = np.inf, -np.inf
    for i, run in enumerate(batch.runs):
        offs = props.vehicle(i, analysis).system().axle_offsets_m
        x = axle_positions(
            run.time_s[[0, -1]], props.runs[i].speed_mps, run.bridge_entry_time_s, offs
        )
        lo, hi = min(lo, x.min()), max(hi, x.max())
    grid = position_grid(lo, hi, dx)
    idx = range(len(batch.runs))
    if progress is not None:
        idx = progress(idx)
    runs = tuple(run_profile(batch, props, i, analysis, grid, halfcar_body) for i in idx)
    complete = ANALYSIS_MODELS[analysis] == batch.vehicle.model or _delayed_body(
        batch, analysis, halfcar_body
    )
    return BatchProfiles(grid, runs, analysis, complete)


def write_profiles(out: Path, profiles: BatchProfiles) -> None:
    """``out/profiles/<stem>.csv`` per run and ``out/profile_mean.csv`` (FORMAT of the CLI)."""
    from .batch import run_stem

    def columns(ap):
        cols = {"position_m": profiles.grid}
        for h in range(ap.shape[0]):
            cols[f"axle{h + 1}_m"] = ap[h]
        return cols

    for r in profiles.runs:
        write_table(out / "profiles" / f"{run_stem(r.file)}.csv", columns(r.ap))
    write_table(out / "profile_mean.csv", columns(profiles.mean))
