"""Moving references: the APs of a bogie's two axles on the MR-IL scan grid, per run,
and what is read from them off the bridge.

Grid: the scan spacing is ``h = d / c`` with the integer ``c = round(d / 0.05 m)``, so the
shift by the axle spacing is exactly ``c`` scans, as in Eq 17.

Off the bridge the two axles' AP difference at one position holds no deflection and no
profile: there it gives the track compliance (:func:`track_compliance`; the package doc,
"Dynamic loads", says how the cross routes use it), the share of error in the
profile-free difference (:func:`cross_error_ratio`), and before the bridge the track's
signature (:func:`track_signature`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..profiles import BatchProfiles, RunProfile
from .constants import (
    CROSS_MARGIN_M,
    DX_TARGET_M,
    MAX_SPAN_SCANS,
    NUISANCE_DEGREE,
    TRACK_SIGNATURE_M,
)
from .design import _nuisance
from .filters import band_limited_rows, lowpass


@dataclass(frozen=True, eq=False)
class MovingReference:
    """The APs of the two axles of a bogie on the MR-IL scan grid, for one run.

    Attributes
    ----------
    file : str
    k : ndarray of int (K,)
        Scan indices; position ``x = k h`` relative to the bridge start, m.
    h : float
        Scan spacing, m (``spacing_m / c``).
    c : int
        Scans per axle spacing.
    r_a, r_b : ndarray (K,)
        AP of axle A / axle B when *that* axle is at ``x``, m, positive down; NaN
        where the record has no data.
    w_a, w_b : float
        Static axle loads, N.
    spacing_m : float
        Axle spacing d, m.
    speed_mps : float
    dq_a, dq_b : ndarray (K,) or None
        Dynamic load of axle A / B when *that* axle is at ``x``, N (positive down).
    dq_a_lead, dq_b_trail : ndarray (K,) or None
        Dynamic load of axle A when B is at ``x`` (A at x + d), and of axle B when A is
        at ``x`` (B at x − d), low-passed at the wavelength d, N.
    """

    file: str
    k: np.ndarray
    h: float
    c: int
    r_a: np.ndarray
    r_b: np.ndarray
    w_a: float
    w_b: float
    spacing_m: float
    speed_mps: float
    dq_a: np.ndarray | None = None
    dq_b: np.ndarray | None = None
    dq_a_lead: np.ndarray | None = None
    dq_b_trail: np.ndarray | None = None

    @property
    def has_dynamic_loads(self) -> bool:
        return self.dq_a is not None

    @property
    def x(self) -> np.ndarray:
        return self.k * self.h


def axle_spacing(run: RunProfile, bogie: int = 1) -> float:
    """Distance between the two axles of ``bogie`` (1 or 2), m."""
    a, b = 2 * (bogie - 1), 2 * (bogie - 1) + 1
    if run.x.shape[0] <= b:
        raise InputError(f"{run.file}: no bogie {bogie} in a {run.x.shape[0]}-axle analysis")
    return float(np.median(run.x[a] - run.x[b]))


def scan_grid(spacing_m: float, dx: float = DX_TARGET_M) -> tuple[float, int]:
    """Scan spacing ``h`` (m) and scans per axle spacing ``c`` with ``c h = spacing_m``."""
    c = max(1, int(round(spacing_m / dx)))
    return spacing_m / c, c


def scan_target(bridge_length_m: float) -> float:
    """Target scan spacing for a span, m: :data:`DX_TARGET_M`, or coarser where the span
    would have more than :data:`MAX_SPAN_SCANS` scans."""
    return max(DX_TARGET_M, float(bridge_length_m) / MAX_SPAN_SCANS)


def moving_reference(
    profiles: BatchProfiles,
    bridge_length_m: float,
    bogie: int = 1,
    margin_m: float | None = None,
    dx: float | None = None,
    spacing_m: float | None = None,
    lead_trail: bool = True,
) -> tuple[MovingReference, ...]:
    """Moving-reference APs of the axles of a bogie across the bridge, per run.

    Parameters
    ----------
    profiles : BatchProfiles
        From :func:`railopt.profiles.profile_batch`; positions come from each run's speed
        and ``bridge_entry_time_s``.
    bridge_length_m : float
        Span, m.
    bogie : int
        1 (leading, axles 1–2) or 2.
    margin_m : float, optional
        Off-bridge track kept before and after (the nuisance terms are fixed there);
        default the span length.
    dx : float, optional
        Target scan spacing, m; default :func:`scan_target` of the span.
    spacing_m : float, optional
        Axle spacing that sets the scan grid (another bogie's, so that both share one
        grid); the runs' own spacing must agree with it to 1e-6.
    lead_trail : bool
        Compute the low-passed loads ``dq_a_lead``, ``dq_b_trail`` (the cross routes'
        weights); False leaves them None for the fits that read only ``dq_a``, ``dq_b``
        (:func:`offbridge_references`), which saves most of the time of this function.
    """
    L = float(bridge_length_m)
    if not np.isfinite(L) or L <= 0:
        raise InputError(f"bridge length must be positive, got {bridge_length_m!r}")
    if not profiles.runs:
        raise InputError("the batch has no runs")
    margin = L if margin_m is None else float(margin_m)
    d = axle_spacing(profiles.runs[0], bogie) if spacing_m is None else float(spacing_m)
    h, c = scan_grid(d, scan_target(L) if dx is None else dx)
    k = np.arange(int(np.floor((-margin - d) / h)), int(np.ceil((L + d + margin) / h)) + 1)
    a, b = 2 * (bogie - 1), 2 * (bogie - 1) + 1
    out = []
    for run in profiles.runs:
        _check_run(run, bogie, d, L)
        xs = k * h
        ra = np.interp(xs, run.x[a], run.ap_time[a], left=np.nan, right=np.nan)
        rb = np.interp(xs, run.x[b], run.ap_time[b], left=np.nan, right=np.nan)
        w = np.asarray(run.axle_loads_N, dtype=float)
        dq = _dynamic_loads(run, a, b, xs, h, d, lead_trail)
        out.append(
            MovingReference(
                run.file, k, h, c, ra, rb, float(w[a]), float(w[b]), d, run.speed_mps, **dq
            )
        )
    return tuple(out)


def _check_run(run: RunProfile, bogie: int, d: float, L: float) -> None:
    """Raise :class:`InputError` unless the run's axle spacing of ``bogie`` is ``d`` (to
    1e-6) and both its axles have left the ``L`` m bridge before the record ends."""
    a, b = 2 * (bogie - 1), 2 * (bogie - 1) + 1
    da = axle_spacing(run, bogie)
    if abs(da - d) > 1e-6 * max(d, 1.0):
        raise InputError(f"{run.file}: axle spacing {da:.4f} m differs from {d:.4f} m")
    # A record that stops with an axle still on the deck leaves the line's far end
    # to the smoothness prior alone: a number, but not the bridge's.
    for axle in (a, b):
        reach = float(np.max(run.x[axle]))
        if reach < L:
            raise InputError(
                f"{run.file}: the record ends with axle {axle + 1} {reach:.1f} m onto "
                f"the {L:g} m bridge; every axle must have left it (check "
                "site.bridge_length_m and bridge_entry_time_s)"
            )


def _dynamic_loads(
    run: RunProfile, a: int, b: int, xs: np.ndarray, h: float, d: float, lead_trail: bool = True
) -> dict:
    """The dynamic-load fields of :class:`MovingReference` for axles ``a`` (A) and ``b``
    (B) at the scan positions ``xs`` (m, spacing ``h``, axle spacing ``d``), N; empty when
    the run carries no dynamic loads; without ``dq_a_lead``, ``dq_b_trail`` unless
    ``lead_trail``."""
    if run.dyn_load_N is None:
        return {}

    def at(axle, pos):
        x, q = run.x[axle], run.dyn_load_N[axle]
        return np.interp(pos, x, q, left=np.nan, right=np.nan)

    dq = dict(dq_a=at(a, xs), dq_b=at(b, xs))
    if not lead_trail:
        return dq
    dq.update(dq_a_lead=at(a, xs + d), dq_b_trail=at(b, xs - d))
    # The loads that weight g: what varies within one axle spacing averages out
    # against the smooth line, and there the AP's sensor noise, made a second
    # derivative by the wheelset's inertia, is all there is (on the noisy blind
    # test, unfiltered weights put D off by tens of points).
    for key in ("dq_a_lead", "dq_b_trail"):
        ok = np.isfinite(dq[key])
        dq[key][ok] = lowpass(dq[key][ok], h, d)
    return dq


def offbridge_references(
    profiles: BatchProfiles, bridge_length_m: float
) -> tuple[MovingReference, ...]:
    """Moving references of every bogie of the analysis model over the whole record (all
    its off-bridge track, not only a span's length beside the bridge), for the fits that
    use the off-bridge rows (:func:`track_compliance`, :mod:`railopt.refine`): these read
    only ``dq_a``, ``dq_b``, so the low-passed ``dq_a_lead``, ``dq_b_trail`` are left None."""
    L = float(bridge_length_m)
    margin = max(float(-profiles.grid[0]), float(profiles.grid[-1] - L), L)
    n_bogies = profiles.runs[0].x.shape[0] // 2
    return tuple(
        r
        for bogie in range(1, n_bogies + 1)
        for r in moving_reference(profiles, L, bogie, margin_m=margin, lead_trail=False)
    )


def _other_bogies(profiles, L, bogie, margin_m, which) -> list:
    """``(bogie, moving references)`` of the analysis model's other bogies (for the cross
    route), the runs in the same order; none when ``which == "one"`` or when a bogie's records
    do not cover the bridge in every run, or its axle spacing differs."""
    if which == "one":
        return []
    if which != "all":
        raise InputError(f"cross_bogies must be 'all' or 'one', not {which!r}")
    n_axles = profiles.runs[0].x.shape[0]
    out: list[tuple[int, tuple[MovingReference, ...]]] = []
    d = axle_spacing(profiles.runs[0], bogie)
    for other in range(1, n_axles // 2 + 1):
        if other == bogie:
            continue
        try:
            refs = moving_reference(profiles, L, other, margin_m, spacing_m=d)
        except InputError:
            continue
        covered = all(
            np.isfinite(r.r_a[(r.x >= 0) & (r.x <= L)]).all()
            and np.isfinite(r.r_b[(r.x >= 0) & (r.x <= L)]).all()
            for r in refs
        )
        if covered:
            out.append((other, refs))
    return out


def offbridge_differences(
    refs: tuple[MovingReference, ...],
    bridge_length_m: float,
    margin_m: float = CROSS_MARGIN_M,
    degree: int = NUISANCE_DEGREE,
    band_hz: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The two axles' AP and dynamic-load differences off the bridge, drift removed.

    Rows more than ``margin_m`` beyond either abutment, each side low-passed at the
    wavelength ``speed / band_hz`` (:func:`band_limited`; none when ``band_hz`` is None),
    each reference's polynomial nuisance projected out, stacked over the references.

    Returns
    -------
    y : ndarray
        ``P⊥(r_A − r_B)``, m.
    q : ndarray
        ``P⊥(ΔQ_A − ΔQ_B)``, N (empty when a reference carries no dynamic loads).
    """
    kept = []  # (y and q stacked, positions, wavelength, nuisance basis)
    for r in refs:
        if not r.has_dynamic_loads:
            return np.zeros(0), np.zeros(0)
        rows = offbridge_rows(r, bridge_length_m, margin_m, degree)
        if rows is None:
            continue
        m, Qn = rows
        wavelength = None if band_hz is None else r.speed_mps / band_hz
        kept.append((np.vstack([r.r_a - r.r_b, r.dq_a - r.dq_b])[:, m], r.x[m], wavelength, Qn))
    return projected_differences(kept)


def projected_differences(kept) -> tuple[np.ndarray, np.ndarray]:
    """``y, q`` of :func:`offbridge_differences` from its rows before the band and the
    nuisance: ``kept``, a sequence of ``(y and q stacked (2, n), positions (n,),
    wavelength or None, nuisance basis (n, p))``; empty arrays for no rows."""
    if not kept:
        return np.zeros(0), np.zeros(0)
    ys, qs = [], []
    for (y, q), (*_, Qn) in zip(band_limited_rows([k[:3] for k in kept]), kept, strict=True):
        ys.append(y - Qn @ (Qn.T @ y))
        qs.append(q - Qn @ (Qn.T @ q))
    return np.concatenate(ys), np.concatenate(qs)


def offbridge_rows(
    ref: MovingReference,
    bridge_length_m: float,
    margin_m: float = CROSS_MARGIN_M,
    degree: int = NUISANCE_DEGREE,
):
    """The rows of one reference that :func:`offbridge_differences` keeps: more than
    ``margin_m`` beyond either abutment, with data of both axles (AP and load).

    Returns
    -------
    (mask, Qn) or None
        The rows (boolean over the scans) and an orthonormal basis of the polynomial
        nuisance on them (n_rows, degree + 1); None for too few rows. They depend on the
        positions alone, so the refinement takes them once (:mod:`railopt.refine`).
    """
    L = float(bridge_length_m)
    x = ref.x
    m = np.isfinite(ref.r_a - ref.r_b + ref.dq_a - ref.dq_b)
    m &= (x < -margin_m) | (x > L + margin_m)
    if m.sum() <= 3 * (degree + 1):
        return None
    Qn, _ = np.linalg.qr(_nuisance(x[m], L, degree))
    return m, Qn


def compliance_fit(y: np.ndarray, q: np.ndarray) -> tuple[float, float, np.ndarray]:
    """Least-squares ``c`` of ``y ≈ c q``, the share of ``y`` it explains, the residual."""
    qq, yy = float(q @ q), float(y @ y)
    if qq <= 0 or yy <= 0:
        return 0.0, 0.0, y
    c = float(y @ q) / qq
    res = y - c * q
    return c, 1.0 - float(res @ res) / yy, res


def track_compliance(
    refs: tuple[MovingReference, ...],
    bridge_length_m: float,
    margin_m: float = CROSS_MARGIN_M,
    degree: int = NUISANCE_DEGREE,
) -> tuple[float, float]:
    """Track compliance seen in the two axles' difference off the bridge, m/N, and R².

    Off the bridge ``r_A(x) − r_B(x) = c (ΔQ_A(x) − ΔQ_B(x))`` plus each run's drift
    polynomial: the least-squares ``c`` over every run's rows more than ``margin_m``
    beyond either abutment (:func:`offbridge_differences`). Only the off-bridge rows are
    used: on the deck the loads' dynamic part is partly the vehicle's answer to the
    deck's own deflection, so a compliance fitted there would trade with the line.

    Returns
    -------
    c : float
        Compliance, m/N (0 when the references carry no dynamic loads or no off-bridge
        rows).
    r2 : float
        Share of the off-bridge difference (drift removed) that ``c ΔQ`` explains.
    """
    y, q = offbridge_differences(refs, bridge_length_m, margin_m, degree)
    c, r2, _ = compliance_fit(y, q)
    return c, r2


def cross_error_ratio(refs: tuple[MovingReference, ...], bridge_length_m: float) -> float:
    """How much of the profile-free difference is error: RMS off the bridge / RMS on it.

    Off the bridge ``r_A(x) − r_B(x)`` should vanish (no deflection difference, the
    profile cancels); what is left is what the analysis gets wrong between the two
    passages (a force common to both axles that the model lacks, integration drift), and
    it is there on the bridge too. Each run's quadratic trend (fitted off the bridge) is
    removed first.
    """
    L = float(bridge_length_m)
    off, on = [], []
    for r in refs:
        x = r.x
        dl = r.r_a - r.r_b
        ok = np.isfinite(dl)
        if ok.sum() < 10:
            continue
        m_off = ok & ((x < -r.spacing_m - 1.0) | (x > L + 1.0))
        m_on = ok & (x > 0) & (x < L)
        if m_off.sum() < 10:
            continue
        dl = dl - np.polyval(np.polyfit(x[m_off], dl[m_off], NUISANCE_DEGREE), x)
        off.append(dl[m_off])
        on.append(dl[m_on])
    if not off or not on:
        return float("nan")
    a, b = np.concatenate(off), np.concatenate(on)
    return float(np.sqrt(np.mean(a**2)) / max(np.sqrt(np.mean(b**2)), 1e-30))


def track_signature(
    profiles: BatchProfiles, bogie: int = 1, length_m: float = TRACK_SIGNATURE_M, dx: float = 0.25
) -> tuple[np.ndarray, np.ndarray]:
    """Batch-mean AP (both axles of the bogie, all runs) before the bridge, m.

    Positions ``x`` from ``−length_m`` to ``−d − 1`` m (or what the records hold), high-
    passed at 25 m wavelength.
    """
    a, b = 2 * (bogie - 1), 2 * (bogie - 1) + 1
    d = axle_spacing(profiles.runs[0], bogie)
    x0 = max(-length_m, max(max(r.x[a].min(), r.x[b].min()) for r in profiles.runs))
    xs = np.arange(np.ceil(x0 / dx) * dx, -d - 1.0, dx)
    if len(xs) < 10:
        return np.zeros(0), np.zeros(0)
    aps = [np.interp(xs, r.x[h], r.ap_time[h]) for r in profiles.runs for h in (a, b)]
    mean = np.mean(aps, axis=0)
    mean = mean - np.polyval(np.polyfit(xs, mean, 2), xs)
    # Wavelengths up to 25 m (the longitudinal-level band D1 of EN 13848): many independent
    # wavelengths over the stretch, so two different tracks do not correlate by chance.
    return xs, mean - lowpass(mean, dx, 25.0)
