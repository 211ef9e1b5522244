"""Stage 2b: apparent profiles over the bridge → moving-reference influence lines (Section 5).

The apparent profile (AP) under a wheel is the unloaded track profile ``p`` plus the
deflection of the track and of the bridge under the train. For the two axles of a bogie,
A leading and B trailing a distance ``d`` behind, with static axle loads ``W_A``, ``W_B``
and the bridge's flexibility kernel ``G(x, y)`` (deflection at x under a unit load at y,
symmetric by Betti's theorem), the AP when axle A is at ``x`` is (Eq 13)::

    r_A(x) = p(x) + W_A J⁰(x) + W_B J¹(x, x − d)

and when axle B is at ``x`` (A then at x + d)::

    r_B(x) = p(x) + W_B J⁰(x) + W_A J¹(x, x + d).

Three routes from these to an influence line are implemented, all as regularised linear
least squares (a smoothness penalty, a per-run quadratic nuisance for the drift the AP
keeps, the bridge's part held to zero off the bridge), written in cvxpy and solved by
Clarabel, with the regularisation weight chosen by generalised cross-validation (GCV):
``"raw"`` (the paper's Matrix Method), ``"cross"`` (profile-free) and ``"profile"`` (the
profile as an unknown), described in :mod:`railopt.influence.routes`; with them the
``"weights"`` route and ``"cross-gls"``, the cross route by generalised least squares.

Dynamic loads (cross routes): the loads on the rail are not the static ``W`` alone. The
irregular track makes each wheelset's load vary by ``ΔQ(t)`` (the inverse gives it:
:func:`railopt.apparent_profile.dynamic_wheel_loads`), and the track under a wheel
deflects by its compliance ``c`` times the load. The two axles pass one position at
different times, so ``c (ΔQ_A(x) − ΔQ_B(x))`` stays in ``r_A(x) − r_B(x)``: an error that
does not scale with the deck's EI and, all runs being on one track, does not average out
(on a 15 m span at 20-30 m/s, rough track: 1-2 points of D per batch). The cross rows
therefore weight g by the actual loads, ``W_B + ΔQ_B`` and ``W_A + ΔQ_A`` at the times
that matter, and take ``c (ΔQ_A − ΔQ_B)`` off, with ``c`` fitted where nothing else is
there: off the bridge (:func:`track_compliance`). Used only where that fit is physical
(c > 0) and explains at least :data:`MIN_COMPLIANCE_R2` of the axles' off-bridge
difference; otherwise (an analysis model whose own error dominates the difference, such
as a half-car standing for a carriage's bogie) the static loads are kept.

The package, one concept per module (every name is re-exported here):

- :mod:`~railopt.influence.constants` – grid, nuisance, margins, bootstrap sizes;
- :mod:`~railopt.influence.references` – moving references on the scan grid, the
  off-bridge differences, the track compliance fit, the track signature;
- :mod:`~railopt.influence.design` – the rows: containers, knots, selections, the
  bridge-part basis, smoothness penalties, nuisance polynomials;
- :mod:`~railopt.influence.regularise` – nuisance elimination, λ by GCV, the solves
  (normal equations; cvxpy/Clarabel);
- :mod:`~railopt.influence.routes` – the route builders;
- :mod:`~railopt.influence.gls` – the error model of the cross-gls route;
- :mod:`~railopt.influence.uncertainty` – bootstrap over runs and per-run statistics;
- :mod:`~railopt.influence.filters` – the low-pass in space;
- :mod:`~railopt.influence.commonmode` – the half-car's common-mode error;
- :mod:`~railopt.influence.paper` – Eq 18 and the Matrix Method on its own;
- :mod:`~railopt.influence.line` – the results, :class:`Line` and :class:`InfluenceLine`;
- :mod:`~railopt.influence.steps` – the steps of :func:`mr_il`, one per line;
- here – :func:`mr_il`, the entry point.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError, SolverError
from ..profiles import BatchProfiles, RunProfile
from .commonmode import (
    CommonMode,
    _offbridge_cross,
    common_mode,
    remove_common_mode,
    remove_run_common_mode,
)
from .constants import (
    BRIDGE_SEGMENTS,
    CROSS_MARGIN_M,
    DX_TARGET_M,
    MAX_SPAN_SCANS,
    MID_LOWPASS_FRACTION,
    MIN_BOOT_RUNS,
    MIN_COMPLIANCE_R2,
    MIN_LOAD_SPREAD,
    N_BOOT,
    NUISANCE_DEGREE,
    ROUTES,
    TRACK_SIGNATURE_M,
)
from .design import (
    _bridge_basis,
    _check,
    _cross_knots,
    _knots,
    _nuisance,
    _Problem,
    _rows,
    _RunData,
    _second_difference,
    _select,
    _smoothness,
    _split_unknowns,
)
from .filters import _butter_lowpass, band_limited, band_limited_rows, lowpass
from .gls import _gls_cross, _rotate, _whiten, offbridge_spectrum
from .line import InfluenceLine, Line
from .paper import eq18_normal_equations, matrix_method
from .references import (
    MovingReference,
    _check_run,
    _dynamic_loads,
    _other_bogies,
    axle_spacing,
    compliance_fit,
    cross_error_ratio,
    moving_reference,
    offbridge_differences,
    offbridge_references,
    scan_grid,
    scan_target,
    track_compliance,
    track_signature,
)
from .regularise import (
    _compress,
    _fit,
    _gcv,
    _lam_grid,
    _merge_runs,
    _reduce,
    _Reduced,
    _solve_cvxpy,
    _solve_normal,
    _sqrt_psd,
)
from .routes import (
    _build_cross,
    _build_profile,
    _build_raw,
    _build_weights,
    _noise_rms,
    _profile_prior,
)
from .steps import (
    _body_correction,
    _bridge_line,
    _cross_compliance,
    _cross_lines,
    _paper_line,
    _profile_line,
    _setup,
    _weights_line,
)
from .uncertainty import _boot_indices, _boot_joint, _per_run

# The private names above that mr_il itself does not call are re-exported on purpose:
# what was importable from the single module ``railopt.influence`` still is (ruff's F401
# is off for this file).

__all__ = [
    "BRIDGE_SEGMENTS",
    "CROSS_MARGIN_M",
    "DX_TARGET_M",
    "MAX_SPAN_SCANS",
    "MID_LOWPASS_FRACTION",
    "MIN_BOOT_RUNS",
    "MIN_COMPLIANCE_R2",
    "MIN_LOAD_SPREAD",
    "N_BOOT",
    "NUISANCE_DEGREE",
    "ROUTES",
    "TRACK_SIGNATURE_M",
    "BatchProfiles",
    "CommonMode",
    "InfluenceLine",
    "InputError",
    "Line",
    "MovingReference",
    "RunProfile",
    "SolverError",
    "axle_spacing",
    "common_mode",
    "band_limited",
    "band_limited_rows",
    "compliance_fit",
    "cross_error_ratio",
    "eq18_normal_equations",
    "lowpass",
    "matrix_method",
    "moving_reference",
    "mr_il",
    "offbridge_differences",
    "offbridge_references",
    "offbridge_spectrum",
    "remove_common_mode",
    "remove_run_common_mode",
    "scan_grid",
    "scan_target",
    "track_compliance",
    "track_signature",
]


# --------------------------------------------------------------------------------------
# Public entry point


def mr_il(
    profiles: BatchProfiles,
    bridge_length_m: float,
    *,
    bogie: int = 1,
    routes: tuple[str, ...] = ("raw", "cross", "cross-gls", "weights"),
    lam: dict | None = None,
    lowpass_wavelength_m: float | None = None,
    margin_m: float | None = None,
    n_boot: int = N_BOOT,
    seed: int = 0,
    site_id: str | None = None,
    solver: str = "clarabel",
    compress: str = "normal",
    smooth_mid: bool = True,
    body_correction: bool | str = False,
    cross_bogies: str = "all",
    dynamic_loads: bool = True,
    dynamic_j0: bool = False,
) -> InfluenceLine:
    """Moving-reference influence lines of one batch (Section 5), by every route asked.

    Parameters
    ----------
    profiles : BatchProfiles
        APs of the batch (:func:`railopt.profiles.profile_batch`).
    bridge_length_m : float
        Span L, m.
    bogie : int
        Which bogie's two axles (1 = leading; the half-car has only bogie 1).
    routes : tuple of str
        Any of ``"raw"`` (always computed: the paper's J⁰), ``"cross"`` (ordinary least
        squares), ``"cross-gls"`` (the same rows weighted by the inverse of the
        off-bridge error covariance, :func:`offbridge_spectrum`), ``"weights"`` (skipped
        when the runs' loads do not vary), ``"profile"``.
    lam : dict, optional
        Fixed regularisation weights per route (``"raw"``, ``"cross"``, ``"profile"``,
        ``"raw_runs"``); the default chooses each by GCV.
    lowpass_wavelength_m : float, optional
        Apply Table 3's low-pass (wavelengths below this removed) to the mean lines
        before their mid-span values are read.
    margin_m : float, optional
        Off-bridge track used on each side, m (default L).
    n_boot : int
        Bootstrap replicates over runs (0: none; none either below
        :data:`MIN_BOOT_RUNS` runs).
    seed : int
        Seed of the bootstrap.
    site_id : str, optional
        Carried to the result for the baseline check of :func:`railopt.damage.damage`.
    solver : {"clarabel", "numpy"}
        Joint solves in cvxpy/Clarabel (default) or by the normal equations.
    compress : {"normal", "qr", "none"}
        Form of the data term given to cvxpy (equal minimisers; see ``_solve_cvxpy``).
    smooth_mid : bool
        Read the mid-span value of the ``bridge``, ``cross`` and ``profile`` lines on the
        line low-passed at ``MID_LOWPASS_FRACTION × L`` (the ``paper`` line follows
        ``lowpass_wavelength_m`` only, as in the paper).
    body_correction : bool or str
        Remove the common-mode error of an analysis model without the carriage body
        before the routes are fitted: ``True`` or ``"quasi_static"`` its part that follows
        the bogie's mean AP (:func:`common_mode`, :func:`remove_common_mode`);
        ``"run_misfit"`` each run's common-mode misfit to the batch mean
        (:func:`remove_run_common_mode`). Off by default: on the blind test (half-car,
        site-mean masses, 10 runs) neither brings the cross route within 2 points (the
        quasi-static part explains 4–22 % of the off-bridge error, the rest is the
        body's own ≈ 1.5 Hz motion; the run misfit leaves errors up to 15–20 points).
        Same-time differences of the two axles (raw and weights routes, the paper's J⁰)
        are unchanged by either.

    cross_bogies : {"all", "one"}
        ``"all"``: the cross MR-IL is fitted jointly to the passages of every bogie of
        the analysis model whose records cover the bridge (a carriage: both), one shared
        g (the bridge's, whichever bogie loads it); ``"one"``: only ``bogie``'s.
    dynamic_loads : bool
        Cross routes: the axles' loads include their dynamic parts (``dyn_load_N`` of the
        profiles) and the track compliance is fitted (module doc, "Dynamic loads");
        False: static loads only.
    dynamic_j0 : bool
        With the dynamic loads, also model the deck's deflection under the two axles'
        dynamic-load difference at x, ``(ΔQ_A − ΔQ_B) J⁰(x)``. Off by default: where the
        axles' loads are independent (the synthetic test) it removes a ~1 point error;
        on both simulators we have, whose bogies couple their axles' loads, it moved D by
        +0.1 to +0.2 points, away from the truth.

    Returns
    -------
    InfluenceLine
    """
    L = float(bridge_length_m)
    unknown = set(routes) - set(ROUTES)
    if unknown:
        raise InputError(f"unknown MR-IL route {sorted(unknown)[0]!r} (use {ROUTES})")
    analysis = getattr(profiles, "analysis", "carriage")
    profiles, cm = _body_correction(profiles, L, bogie, body_correction)
    refs = moving_reference(profiles, L, bogie, margin_m)
    fit = _setup(refs, L, lam, n_boot, seed, lowpass_wavelength_m, smooth_mid, solver, compress)
    kj, j0, j0_bridge, comp = _bridge_line(fit, refs)
    j0_runs = _paper_line(fit, refs, kj)
    groups = [(bogie, refs)] + _other_bogies(profiles, L, bogie, margin_m, cross_bogies)
    compliance = _cross_compliance(fit, profiles, dynamic_loads)
    cross_x, cross_v = _cross_lines(fit, profiles, groups, routes, j0, kj, compliance, dynamic_j0)
    if "weights" in routes:
        _weights_line(fit, refs, kj)
    if "profile" in routes:
        _profile_line(fit, refs, kj)
    speeds = np.array([r.speed_mps for r in refs])
    tx, tap = track_signature(profiles, bogie)
    ratio = cross_error_ratio(refs, L)
    return InfluenceLine(
        track_x=tx,
        track_ap=tap,
        cross_error_ratio=ratio,
        speeds_mps=speeds,
        boot_speed_mps=np.array([speeds[s].mean() for s in fit.idx]),
        x=kj * fit.h,
        j0_runs=j0_runs,
        j0=j0,
        j0_bridge=j0_bridge,
        compliance_m_per_N=comp,
        lam=fit.lams,
        lines=fit.lines,
        spacing_m=fit.d,
        bridge_length_m=L,
        n_runs=fit.n_runs,
        site_id=site_id,
        solve_seconds=fit.secs,
        cross_x=cross_x,
        cross=cross_v,
        analysis=analysis,
        common_mode=cm,
        complete_model=bool(getattr(profiles, "complete_model", True)),
    )
