"""Results: a :class:`Line` with the statistics of Eq 24, and the :class:`InfluenceLine`
of one batch that :func:`railopt.influence.mr_il` returns."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .commonmode import CommonMode


@dataclass(frozen=True, eq=False)
class Line:
    """A line on scan positions with the statistics of Eq 24.

    Attributes
    ----------
    x : ndarray (n,)  positions relative to the bridge start, m
    value : ndarray (n,)  m/N
    mid : float  value at ``x_mid`` (m/N)
    area : float  area under the line, m²/N
    boot_mid, boot_area : ndarray (B,)  bootstrap replicates over runs
    run_mid, run_area : ndarray (n_runs,)  the same statistics of each run's own fit
        (same penalty per unit of data as the joint fit; empty where not computed)
    offset, boot_offset, run_offset : the track-compliance term removed from this line
        (m/N; 0 for lines without one), with its replicates and per-run values. It is
        a property of the track, so :func:`railopt.damage.damage` may share it between
        the batches of a site.
    """

    x: np.ndarray
    value: np.ndarray
    mid: float
    area: float
    boot_mid: np.ndarray
    boot_area: np.ndarray
    run_mid: np.ndarray = field(default_factory=lambda: np.zeros(0))
    run_area: np.ndarray = field(default_factory=lambda: np.zeros(0))
    offset: float = 0.0
    boot_offset: np.ndarray = field(default_factory=lambda: np.zeros(0))
    run_offset: np.ndarray = field(default_factory=lambda: np.zeros(0))


@dataclass(frozen=True, eq=False)
class InfluenceLine:
    """MR-ILs of one batch (one bogie) from every route.

    Attributes
    ----------
    x : ndarray (n,)
        Scan positions over the bridge, 0 … L, m.
    j0_runs : ndarray (n_runs, n)
        Fundamental MR-IL J⁰ of each run (raw route, Eq 16–17, one fit per run), m/N.
    j0 : ndarray (n,)
        Joint fit of J⁰ over all runs (raw route), m/N.
    j0_bridge : ndarray (n,)
        Its bridge part (held to zero at the abutments), m/N.
    compliance_m_per_N : float
        Its track-compliance term (J⁰ = bridge part + compliance on the bridge), m/N.
    lam : dict
        Regularisation weight chosen by GCV per route (and per run: ``"raw_runs"``).
    lines : dict
        Named :class:`Line` s: ``"paper"`` (mean of the per-run J⁰: mid = mean of the
        per-run mid-span values, area = area under the mean), ``"bridge"`` (joint J⁰,
        compliance removed), ``"cross"`` (profile-free cross MR-IL g; its mid point is
        ``(L + d)/2``, the centre of its support), ``"profile"`` (bridge part of J⁰ with
        the profile as an unknown), each with bootstrap replicates.
    spacing_m, bridge_length_m : float
    n_runs : int
    site_id : str or None
    solve_seconds : dict
        Wall time of each route's joint cvxpy/Clarabel solve, s.
    cross_x, cross : ndarray
        The profile-free cross MR-IL g(x) = J¹(x, x − d) and its positions (m/N, m).
    speeds_mps : ndarray (n_runs,)
        Run speeds (for the speed adjustment of :func:`railopt.damage.damage`).
    boot_speed_mps : ndarray (B,)
        Mean speed of the runs of each bootstrap replicate.
    track_x, track_ap : ndarray
        The batch-mean AP of the bogie's axles on the track before the bridge (m, m):
        the track's signature, to tell whether a baseline was taken on the same track
        (:func:`railopt.damage.same_track`).
    cross_error_ratio : float
        RMS of ``r_A(x) − r_B(x)`` off the bridge over its RMS on it
        (:func:`cross_error_ratio`).
    analysis : str
        Model of the analysis that gave the APs (``"carriage"`` or ``"halfcar"``).
    complete_model : bool
        False when that model lacks part of the recording vehicle (a half-car for a
        carriage's bogie): the cross routes then carry its missing body force.
    common_mode : CommonMode or None
        The common-mode error removed before the fits (half-car analyses), or None.
    """

    x: np.ndarray
    j0_runs: np.ndarray
    j0: np.ndarray
    j0_bridge: np.ndarray
    compliance_m_per_N: float
    lam: dict
    lines: dict
    spacing_m: float
    bridge_length_m: float
    n_runs: int
    site_id: str | None = None
    solve_seconds: dict = field(default_factory=dict)
    cross_x: np.ndarray | None = None
    cross: np.ndarray | None = None
    speeds_mps: np.ndarray = field(default_factory=lambda: np.zeros(0))
    boot_speed_mps: np.ndarray = field(default_factory=lambda: np.zeros(0))
    track_x: np.ndarray = field(default_factory=lambda: np.zeros(0))
    track_ap: np.ndarray = field(default_factory=lambda: np.zeros(0))
    cross_error_ratio: float = 0.0
    analysis: str = "carriage"
    common_mode: CommonMode | None = None
    complete_model: bool = True
    #: The recording vehicle's uncertainty and the line's sensitivity to it
    #: (:class:`railopt.vehicle_uncertainty.VehicleUncertainty`), or None.
    vehicle: object | None = None

    @property
    def j0_mean(self) -> np.ndarray:
        """Mean of the per-run J⁰ (the paper's mean MR-IL), m/N."""
        return self.j0_runs.mean(0)

    @property
    def mid_span_runs(self) -> np.ndarray:
        """Mid-span value of each run's J⁰, m/N (the box plots of Figures 12–13)."""
        return np.array([np.interp(self.bridge_length_m / 2, self.x, j) for j in self.j0_runs])
