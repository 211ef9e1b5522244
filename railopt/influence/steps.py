"""The steps of :func:`railopt.influence.mr_il`: the setting its routes share
(:class:`_Fitting`) and one function per line it returns."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError
from .commonmode import common_mode, remove_common_mode, remove_run_common_mode
from .constants import MID_LOWPASS_FRACTION, MIN_BOOT_RUNS, MIN_COMPLIANCE_R2
from .design import _cross_knots, _Problem
from .filters import lowpass
from .gls import _gls_cross, offbridge_spectrum
from .line import Line
from .references import offbridge_references, track_compliance
from .regularise import _fit, _merge_runs, _reduce, _Reduced
from .routes import _build_cross, _build_profile, _build_raw, _build_weights
from .uncertainty import _boot_indices, _boot_joint, _per_run


@dataclass(frozen=True, eq=False)
class _Fitting:
    """What the routes of one :func:`mr_il` call share, and the results they add.

    Attributes
    ----------
    L, h, d : float
        Span, scan spacing and axle spacing, m.
    wbar : float
        Mean static axle load of the bogie over the runs, N.
    unit : float
        Scale of the rows, m (APs and deflections are of this order).
    scale_j : float
        J (m/N) = θ × scale_j.
    n_runs : int
    idx : ndarray of int (B, n_runs)
        The runs of each bootstrap replicate (none: shape (0, n_runs)).
    lam : dict
        The regularisation weights given (``lam`` of :func:`mr_il`).
    lowpass_wavelength_m, mid_cut : float or None
        Table 3's low-pass of the lines, and the low-pass under their mid-span reading, m.
    solver, compress : str
        As in :func:`mr_il`.
    lines, lams, secs : dict
        Filled by the steps: the :class:`Line` s, the λ (and other fitted scalars) and
        the solve times of :class:`InfluenceLine`.
    """

    L: float
    h: float
    d: float
    wbar: float
    unit: float
    scale_j: float
    n_runs: int
    idx: np.ndarray
    lam: dict
    lowpass_wavelength_m: float | None
    mid_cut: float | None
    solver: str
    compress: str
    lines: dict = field(default_factory=dict)
    lams: dict = field(default_factory=dict)
    secs: dict = field(default_factory=dict)

    def filt(self, v):
        """``v`` low-passed at ``lowpass_wavelength_m`` (unchanged without one)."""
        return lowpass(v, self.h, self.lowpass_wavelength_m) if self.lowpass_wavelength_m else v

    def stats(self, xk, values, x_mid):
        """Value at ``x_mid`` (read on the line low-passed at ``mid_cut``) and area: floats
        of one line, arrays of lines along the last axis (the bootstrap's replicates)."""
        read = lowpass(values, self.h, self.mid_cut) if self.mid_cut else np.asarray(values)
        mid = read @ _interp_weights(x_mid, xk)
        area = np.trapezoid(values, xk, axis=-1)
        return (float(mid), float(area)) if np.ndim(values) == 1 else (mid, area)


def _interp_weights(x: float, xk: np.ndarray) -> np.ndarray:
    """Weights of ``np.interp(x, xk, ·)`` on the ordinates at ``xk`` (ends held)."""
    j = int(np.clip(np.searchsorted(xk, x) - 1, 0, len(xk) - 2))
    t = float(np.clip((x - xk[j]) / (xk[j + 1] - xk[j]), 0.0, 1.0))
    w = np.zeros(len(xk))
    w[j], w[j + 1] = 1.0 - t, t
    return w


def _on(B, th):
    """``B @ th`` of one coefficient vector, or of each row of ``th`` (n, nb)."""
    return (B @ th.T).T


def _setup(refs, L, lam, n_boot, seed, lowpass_wavelength_m, smooth_mid, solver, compress):
    """The :class:`_Fitting` of a batch's moving references ``refs`` (arguments as
    :func:`mr_il`), its bootstrap replicates drawn."""
    wbar = float(np.mean([0.5 * (r.w_a + r.w_b) for r in refs]))
    unit = 1e-3  # m: APs and deflections are of this order
    n_runs = len(refs)
    boot = n_boot and n_runs >= MIN_BOOT_RUNS
    idx = _boot_indices(n_runs, n_boot, seed) if boot else np.zeros((0, n_runs), int)
    # The best-estimate lines read their mid-span value on the low-passed line: a static
    # deflection line of a span holds no wavelength shorter than about L/2, and what is
    # shorter (the bridge's own vibration at v/f₁, noise) moves a single ordinate by
    # several per cent from run to run and state to state.
    mid_cut = MID_LOWPASS_FRACTION * L if smooth_mid else None
    return _Fitting(
        L=L,
        h=refs[0].h,
        d=refs[0].spacing_m,
        wbar=wbar,
        unit=unit,
        scale_j=unit / wbar,  # J (m/N) = θ × scale_j
        n_runs=n_runs,
        idx=idx,
        lam=dict(lam or {}),
        lowpass_wavelength_m=lowpass_wavelength_m,
        mid_cut=mid_cut,
        solver=solver,
        compress=compress,
    )


def _body_correction(profiles, L, bogie, body_correction):
    """The profiles with the common-mode error removed as ``body_correction`` of
    :func:`mr_il` asks, and the :class:`CommonMode` removed (or None)."""
    cm = None
    if body_correction == "run_misfit":
        profiles = remove_run_common_mode(profiles, bogie)
    elif body_correction in (True, "quasi_static"):
        cm = common_mode(profiles, L, bogie)
        profiles = remove_common_mode(profiles, cm, bogie)
    elif body_correction is not False:
        raise InputError(f"unknown body correction {body_correction!r}")
    return profiles, cm


def _bridge_line(fit: _Fitting, refs):
    """Raw route, joint fit: J⁰ = bridge part + compliance; the ``"bridge"`` line.

    Returns the scans ``kj`` of 0 … L, J⁰, its bridge part (m/N) and the compliance (m/N).
    """
    prob, kj, B = _build_raw(refs, fit.L, fit.wbar, fit.unit)
    xj = kj * fit.h
    nb = B.shape[1]
    scale_j, lams = fit.scale_j, fit.lams

    def post_raw(th):
        line = _on(B, th[..., :nb]) * scale_j
        return (*fit.stats(xj, fit.filt(line), fit.L / 2), th[..., nb] * scale_j)

    red, lams["raw"], th, fit.secs["raw"] = _fit(prob, fit.lam.get("raw"), fit.solver, fit.compress)
    j0_bridge = B @ th[:nb] * scale_j
    comp = float(th[nb] * scale_j)
    j0 = j0_bridge + comp
    bm, ba, bc = _boot_joint(red, prob, lams["raw"], fit.idx, post_raw)
    rm, ra, rc = _per_run(red, prob, lams["raw"], post_raw)
    mid, area, _ = post_raw(th)
    fit.lines["bridge"] = Line(xj, fit.filt(j0_bridge), mid, area, bm, ba, rm, ra, comp, bc, rc)
    return kj, j0, j0_bridge, comp


def _raw_runs(fit: _Fitting, refs, kj) -> np.ndarray:
    """Raw route per run (the paper's per-vehicle MR-ILs): J⁰ free on the bridge, one fit
    per run (λ by GCV unless ``lam["raw_runs"]``), m/N, (n_runs, len(kj))."""
    probf, _, _ = _build_raw(refs, fit.L, fit.wbar, fit.unit, split=False)
    redf = _reduce(probf)
    nj = len(kj)
    j0_runs, lam_runs = [], []
    for i in range(fit.n_runs):
        sub = _Problem((probf.runs[i],), probf.P, probf.Q, probf.zero)
        red_i = _Reduced(
            redf.A[i : i + 1],
            redf.b[i : i + 1],
            redf.yy[i : i + 1],
            redf.n[i : i + 1],
            redf.q[i : i + 1],
        )
        _, lr, thr, _ = _fit(sub, fit.lam.get("raw_runs"), "numpy", red=red_i)
        j0_runs.append(thr[:nj] * fit.scale_j)
        lam_runs.append(lr)
    fit.lams["raw_runs"] = lam_runs
    return np.array(j0_runs)


def _paper_line(fit: _Fitting, refs, kj) -> np.ndarray:
    """The ``"paper"`` line: mean of the per-run J⁰ (:func:`_raw_runs`), whose mid-span
    value is the mean of the runs' and whose area is the mean line's. Returns the J⁰ of
    each run."""
    j0_runs = _raw_runs(fit, refs, kj)
    xj, filt, L, idx = kj * fit.h, fit.filt, fit.L, fit.idx
    mids = np.array([np.interp(L / 2, xj, filt(j)) for j in j0_runs])
    areas_mean = float(np.trapezoid(filt(j0_runs.mean(0)), xj))
    pb_mid = np.array([mids[s].mean() for s in idx])
    pb_area = np.array([np.trapezoid(filt(j0_runs[s].mean(0)), xj) for s in idx])
    run_areas = np.array([np.trapezoid(filt(j), xj) for j in j0_runs])
    fit.lines["paper"] = Line(
        xj,
        filt(j0_runs.mean(0)),
        float(mids.mean()),
        areas_mean,
        pb_mid,
        pb_area,
        mids,
        run_areas,
    )
    return j0_runs


def _cross_compliance(fit: _Fitting, profiles, dynamic_loads: bool) -> float | None:
    """The track compliance the cross rows take off (m/N), or None for static loads.

    One track compliance for the batch (every bogie's off-bridge rows), m/N; the loads'
    dynamic parts are used only where it is physical and explains the axles' difference
    off the bridge (MIN_COMPLIANCE_R2: an analysis model without the carriage body does
    not, nor does sensor noise that swamps the difference).
    """
    lams = fit.lams
    c_track, r2_track = track_compliance(offbridge_references(profiles, fit.L), fit.L)
    use_dyn = dynamic_loads and c_track > 0 and r2_track >= MIN_COMPLIANCE_R2
    lams["track_compliance"], lams["track_compliance_r2"] = c_track, r2_track
    lams["dynamic_loads"] = float(use_dyn)
    return c_track if use_dyn else None


def _cross_lines(fit: _Fitting, profiles, groups, routes, j0, kj, compliance, dynamic_j0):
    """The ``"cross"`` and ``"cross-gls"`` lines asked for in ``routes``, fitted to the
    passages of every bogie in ``groups`` (``(bogie, moving references)``).

    Returns the positions (m) and values (m/N) of the cross MR-IL g (the OLS line where
    there is one), or ``(None, None)``.
    """
    cross_x = cross_v = None
    # No cross line where the axles are never both near the deck (d ≥ L + 2 margins):
    # the route rule then falls back to the weights route.
    has_cross = _cross_knots(fit.h, fit.d, fit.L) is not None
    for route in ("cross", "cross-gls"):
        if route not in routes or not has_cross:
            continue
        if route == "cross-gls":
            gls = _gls_problem(fit, profiles, groups, j0, kj, compliance, dynamic_j0)
            if gls is None:
                continue
            probc, kg, lam_route = gls
        else:
            refs_c = tuple(r for _, group in groups for r in group)
            probc, kg = _build_cross(
                refs_c,
                fit.L,
                fit.wbar,
                fit.unit,
                j0,
                kj,
                compliance=compliance,
                dynamic_j0=dynamic_j0,
            )
            lam_route = fit.lam.get(route)
        xg, value = _cross_line(fit, route, probc, kg, lam_route)
        if route == "cross" or cross_x is None:
            cross_x, cross_v = xg, value
    return cross_x, cross_v


def _gls_problem(fit: _Fitting, profiles, groups, j0, kj, compliance, dynamic_j0):
    """The cross rows whitened for ``"cross-gls"``: the problem, the knots of g and λ
    (fixed by the error model's scaling), or None without enough off-bridge track.

    Each bogie's rows whitened by its own off-bridge error spectrum; without enough
    off-bridge track for it the GLS line is left out (the route rule then keeps ordinary
    least squares).
    """
    runs_c, eig = [], []
    try:
        for bg, group in groups:
            spec = offbridge_spectrum(profiles, bg, fit.h)
            pg, kg, eg = _build_cross(
                group,
                fit.L,
                fit.wbar,
                fit.unit,
                j0,
                kj,
                spectrum=spec,
                compliance=compliance,
                dynamic_j0=dynamic_j0,
            )
            runs_c += list(pg.runs)
            eig += eg
    except InputError:
        return None
    probc = _Problem(tuple(runs_c), pg.P, pg.Q, pg.zero)
    sigma2, probc, _, lam_c = _gls_cross(probc, eig, fit.lam.get("cross-gls"))
    fit.lams["cross_sigma2"] = sigma2 * fit.unit**2
    return probc, kg, lam_c


def _cross_line(fit: _Fitting, route, probc, kg, lam_route):
    """Fit the cross problem ``probc`` (λ by GCV unless ``lam_route``), its bootstrap and
    per-run statistics; adds ``fit.lines[route]``. Returns its positions (m) and g (m/N)."""
    xg = kg * fit.h
    x_mid = 0.5 * (fit.L + fit.d)
    scale_j, lams = fit.scale_j, fit.lams

    def post_cross(th):
        return (*fit.stats(xg, fit.filt(th * scale_j), x_mid), np.zeros(th.shape[:-1]))

    redc, lams[route], thc, fit.secs[route] = _fit(probc, lam_route, fit.solver, fit.compress)
    # One entry per run (its bogies together) for the bootstrap and per-run fits.
    redc = _merge_runs(redc, fit.n_runs)
    bm, ba, _ = _boot_joint(redc, probc, lams[route], fit.idx, post_cross)
    rm, ra, _ = _per_run(redc, probc, lams[route], post_cross)
    fit.lines[route] = Line(xg, fit.filt(thc * scale_j), *post_cross(thc)[:2], bm, ba, rm, ra)
    return xg, thc * scale_j


def _weights_line(fit: _Fitting, refs, kj) -> None:
    """The ``"weights"`` line (:func:`_build_weights`); none when the runs' loads do not
    vary (e.g. site means: route unavailable)."""
    try:
        probw, _, Bw = _build_weights(refs, fit.L, fit.wbar, fit.unit)
    except InputError:
        return  # no spread of loads (e.g. site means): route unavailable
    xj, nbw, scale_j, lams = kj * fit.h, Bw.shape[1], fit.scale_j, fit.lams

    def post_w(th):
        line = _on(Bw, th[..., :nbw]) * scale_j
        return (*fit.stats(xj, fit.filt(line), fit.L / 2), th[..., nbw] * scale_j)

    redw, lams["weights"], thw, fit.secs["weights"] = _fit(
        probw, fit.lam.get("weights"), fit.solver, fit.compress
    )
    bm, ba, bc = _boot_joint(redw, probw, lams["weights"], fit.idx, post_w)
    # One run's centred data hold no J⁰ of their own: no per-run statistics.
    mid, area, cw = post_w(thw)
    fit.lines["weights"] = Line(
        xj, fit.filt(Bw @ thw[:nbw] * scale_j), mid, area, bm, ba, offset=cw, boot_offset=bc
    )


def _profile_line(fit: _Fitting, refs, kj) -> None:
    """The ``"profile"`` line (:func:`_build_profile`): the profile as one more unknown."""
    probp, _, Bj, (sj, sc, sg, spf) = _build_profile(refs, fit.L, fit.wbar, fit.unit)
    xj, scale_j, lams = kj * fit.h, fit.scale_j, fit.lams

    def post_prof(th):
        line = _on(Bj, th[..., sj]) * scale_j
        return (*fit.stats(xj, fit.filt(line), fit.L / 2), th[..., sc.start] * scale_j)

    redp, lams["profile"], thp, fit.secs["profile"] = _fit(
        probp, fit.lam.get("profile"), fit.solver, fit.compress
    )
    # Its normal matrix is large: per-run parts are not kept, so no bootstrap.
    bm = ba = bc = np.zeros(0)
    if redp.A.shape[0] == fit.n_runs:
        bm, ba, bc = _boot_joint(redp, probp, lams["profile"], fit.idx, post_prof)
    mid, area, cp_ = post_prof(thp)
    fit.lines["profile"] = Line(
        xj, fit.filt(Bj @ thp[sj] * scale_j), mid, area, bm, ba, offset=cp_, boot_offset=bc
    )
