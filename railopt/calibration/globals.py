"""Batch-level calibration of the global vehicle properties (k_p, c_p, k_s, c_s, m_b, I_b).

Every run of a batch shares the same global properties. With wrong globals the off-bridge
APs of runs at different speeds disagree in a speed-dependent way (the vehicle's transfer
function is in time, the profile in position), so the objective of the local calibration
(paper Eqs 11-12, :mod:`.problem`) also sees the globals. Here they are fitted jointly with
the runs' locals (m_v, I_v, v) by ``scipy.optimize.least_squares`` (its last Jacobian spared,
:mod:`.lsq`)::

    F(g, θ) = F_local(θ; g) + ½ Σ_k [ln(g_k / g_ref,k) / prior_sd]²

with a Gaussian prior on the log-ratio of each global to its batch.json reference (sd
``prior_sd``, default 5 %: the reference of a real analysis is that close to the truth).
The problem (grid, σ, local priors) is built once with the reference globals; a trial g
only rebuilds the parts of :class:`~.problem.CalibrationProblem` that depend on it (the
base AP, the body forcing and its coupling; a few ms per run), so the objective compared
across trials is one and the same. The geometry (L_b, L_v) and m_w are never changed.
The Jacobian is analytic in θ (the problem's) and by forward differences in ln g.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
from scipy.ndimage import spline_filter1d

from ..batch import CARRIAGE, Batch
from ..properties import Properties, RunProperties, default_properties
from .lsq import least_squares
from .problem import CalibrationError, CalibrationProblem, ProblemOptions
from .transcription import _lowpass_decimate, _operator_parts, build_problem

#: Globals the data can inform; geometry (L_b, L_v) is known and never calibrated.
GLOBAL_KEYS = ("k_p", "c_p", "k_s", "c_s", "m_b", "I_b", "m_w")

#: The globals' objective keeps frequencies up to this multiple of the vehicle's highest
#: natural frequency (on fixed wheels: the bogie's pitch, ~12 Hz for Table 4). The local
#: calibration's band (2 m wavelengths: 12.5 Hz at 25 m/s) barely reaches the bogie modes,
#: which are what carries m_b; in it the fit traded m_b against k_p, c_p and k_s and left
#: m_b 4.2 % off on the blind test (14 batches: 5.3 %), which moved D by up to 0.6 points
#: (carriage) and 2 (half-car). With the band at twice the mode: 1.3 %
#: (``scripts/error_budget.py``, README, Blind test).
GLOBAL_BAND_FACTOR = 2.0

#: Sd of ln(g_unit / g_ref): how far a unit of the class is from the reference globals
#: (the prior of the fit and, for m_w, which no off-bridge record shows, its whole
#: uncertainty). Set from the spread of the public samples' units (docs/fleet.md).
UNIT_SD = 0.065
#: ftol = xtol = gtol of the globals' and the refinement's least squares (scipy's 1e-8
#: otherwise): a quarter fewer iterations, D the same to 0.002 points (docs/fleet.md).
FIT_TOL = 1e-4

#: The vehicle quantities whose uncertainty reaches D (docs/fleet.md): the globals, the
#: wheelset mass (prior only) and the batch levels of the body's mass and inertia.
PHI_KEYS = ("k_p", "c_p", "k_s", "c_s", "m_b", "I_b", "m_w", "m_v", "I_v")

#: Relative step of the forward differences in ln g (the AP is smooth in g).
_FD_STEP = 1e-4


def vehicle_band_hz(batch: Batch, factor: float = GLOBAL_BAND_FACTOR) -> float:
    """The band that carries the vehicle's dynamics: ``factor`` × its highest natural
    frequency at the reference properties (below Nyquist), Hz."""
    f_max = float(default_properties(batch).vehicle(0).system().natural_frequencies_hz()[-1])
    return min(factor * f_max, 0.4 * float(batch.sample_rate_hz))


def global_band_options(batches, factor: float = GLOBAL_BAND_FACTOR) -> ProblemOptions:
    """Problem options whose band reaches ``factor`` × the vehicle's highest natural
    frequency at the slowest GPS speed of ``batches`` (never narrower than the default).

    Parameters
    ----------
    batches : sequence of Batch  (one vehicle)
    factor : float
        Multiple of the highest natural frequency (Hz) kept in the objective.
    """
    default = ProblemOptions()
    batch = batches[0]
    v_min = min(float(r.speed_gps_mps) for b in batches for r in b.runs)
    f_cut = vehicle_band_hz(batch, factor)
    wavelength = v_min / f_cut  # m
    return replace(default, min_wavelength_m=min(default.min_wavelength_m, wavelength))


def rebuild(problem: CalibrationProblem, batch: Batch, global_: dict) -> CalibrationProblem:
    """The same problem (grid, σ, priors) with the parts that depend on the globals redone.

    Parameters
    ----------
    problem : CalibrationProblem  built by :func:`~.problem.build_problem` on ``batch``
    batch : Batch
    global_ : dict  trial global properties (SI units)
    """
    opt = problem.options
    fs = batch.sample_rate_hz
    f_cut = float(problem.info["f_cut_hz"])
    fs_base_target = min(opt.base_oversampling * f_cut, fs)
    v_lo = problem.lower[:, 2]
    props = default_properties(batch)
    props = replace(props, global_=dict(props.global_) | dict(global_))
    offsets = problem.offsets
    base_coef = np.zeros_like(problem.base_coef)
    body_force = np.zeros_like(problem.body_force)
    Pc, Pk, body_c, body_k = problem.Pc, problem.Pk, problem.body_c, problem.body_k
    for i, run in enumerate(batch.runs):
        sysm = props.vehicle(i, problem.analysis).system()
        base, q, pc, pk, bc, bk = _operator_parts(sysm, run.signals, batch.dt)
        # the same truncation and decimation as build_problem (so the arrays align)
        t_stop = problem.t_entry[i] + (offsets[-1] - opt.margin_m + 5.0) / v_lo[i] + 2.0 / f_cut
        n_keep = min(int(np.ceil(t_stop * fs)) + 1, base.shape[-1])
        bdec, _ = _lowpass_decimate(base[:, :n_keep], fs, f_cut, fs_base_target)
        b = spline_filter1d(bdec, order=3, axis=-1, mode="mirror")
        base_coef[i, :, : b.shape[-1]] = b
        base_coef[i, :, b.shape[-1] :] = b[:, -1:]
        if q.shape[0]:
            qdec, _ = _lowpass_decimate(
                q[:, :n_keep], fs, min(f_cut, opt.body_rate_hz / 4), opt.body_rate_hz
            )
            qdec = qdec - qdec[:, :1]
            body_force[i, :, : qdec.shape[-1]] = qdec
            body_force[i, :, qdec.shape[-1] :] = qdec[:, -1:]
            Pc, Pk, body_c, body_k = pc, pk, bc, bk
    return replace(
        problem,
        base_coef=base_coef,
        body_force=body_force,
        Pc=Pc,
        Pk=Pk,
        body_c=body_c,
        body_k=body_k,
    )


def calibrate_globals(
    batch: Batch, properties: Properties | None = None, **options
) -> tuple[Properties, dict]:
    """Fit the batch's global properties jointly with the runs' locals.

    The one-batch case of :func:`calibrate_fleet_globals` (``options`` as there).

    Returns
    -------
    properties : Properties  calibrated globals (others unchanged), locals and speeds
    info : dict  ``ratio`` (g / g_ref per key), ``objective_start``, ``objective``,
        ``nfev``, ``seconds``, ``status``, ``posterior_sd_log`` (per key, Gauss-Newton)
    """
    props, info = calibrate_fleet_globals([batch], [properties], **options)
    return props[0], info


def calibrate_fleet_globals(
    batches,
    properties=None,
    *,
    keys: tuple[str, ...] = ("k_p", "c_p", "k_s", "c_s", "m_b", "I_b"),
    prior_sd: float = UNIT_SD,
    bound: float = 0.25,
    analysis: str = "carriage",
    problem_options: ProblemOptions | None = None,
    max_nfev: int = 30,
    mass_level: str = "data",
    **lsq_options,
) -> tuple[list[Properties], dict]:
    """One vehicle's global properties fitted jointly with the locals of several batches.

    The batches were recorded by the same vehicle (the same reference globals in their
    ``batch.json``); each keeps its own objective (its runs' APs agree with each other,
    off the bridge), and the sum is minimised over the shared g and every batch's
    locals. More runs and speeds than one batch holds pin g down better.

    Parameters
    ----------
    batches : sequence of Batch  (carriage batches of one vehicle)
    properties : sequence of (Properties or None), optional
        Start points per batch: their locals and speeds (e.g. from
        ``calibrate(batch, "lsq")``); the first one's globals are the start of g.
        Default: each batch's reference properties.
    keys : tuple of str
        Globals to calibrate (of :data:`GLOBAL_KEYS`).
    prior_sd : float
        Sd of the Gaussian prior on ln(g / g_ref), g_ref the batch.json reference.
    bound : float
        Box on |ln(g / g_ref)| (a safeguard; far outside the prior).
    analysis : {"carriage"}
    problem_options : ProblemOptions, optional
        Default: :func:`global_band_options` (a band that holds the bogie's modes).
    max_nfev : int
        Function evaluations of the least-squares solver.
    mass_level : {"data", "site-mean"}
        Report the fitted m_v, I_v (``"data"``) or scale them to the site mean.
    **lsq_options
        Passed to ``scipy.optimize.least_squares`` (e.g. ``ftol``).

    Returns
    -------
    properties : list of Properties  per batch, all with the fitted globals
    info : dict  ``ratio`` (g / g_ref per key), ``objective_start``, ``objective``,
        ``nfev``, ``seconds``, ``status``, ``posterior_sd_log`` (per key, Gauss-Newton),
        ``prior_sd``, ``batches`` (their count)
    """
    batches = list(batches)
    g_ref = _check_fleet(batches, keys, analysis, mass_level)
    t0 = time.perf_counter()
    if problem_options is None:
        problem_options = global_band_options(batches)
    properties = list(properties) if properties is not None else [None] * len(batches)
    parts = _fleet_parts(batches, properties, analysis, problem_options)
    fit = _JointFit(keys, g_ref, parts, prior_sd)
    p0, lo, hi = fit.start_and_bounds(bound)
    f0 = 0.5 * float(np.sum(fit.fun(p0) ** 2))
    ftol = lsq_options.pop("ftol", FIT_TOL)
    res = least_squares(
        fit.fun,
        p0,
        fit.jac,
        ftol,
        bounds=(lo, hi),
        x_scale="jac",
        method="trf",
        max_nfev=max_nfev,
        **{"xtol": FIT_TOL, "gtol": FIT_TOL, **lsq_options},
    )
    ng = len(keys)
    try:
        # res.jac: the last point's, or the previous one's where the last step changed
        # the cost by less than FIT_TOL (railopt.calibration.lsq), a step too small to
        # move the Gauss-Newton covariance.
        cov = np.linalg.pinv(res.jac.T @ res.jac)
        post = np.sqrt(np.clip(np.diag(cov)[:ng], 0, None))
    except np.linalg.LinAlgError:
        cov = np.full((len(res.x), len(res.x)), np.nan)
        post = np.full(ng, np.nan)
    joint = _phi_joint(cov, keys, prior_sd, parts, res.x, fit.offs)
    out = [fit.properties(res.x, j, mass_level) for j in range(len(parts))]
    g = out[0].global_
    info = {
        "ratio": {k: g[k] / g_ref[k] for k in keys},
        "objective_start": f0,
        "objective": float(res.cost),
        "nfev": int(res.nfev),
        "status": int(res.status),
        "seconds": time.perf_counter() - t0,
        "posterior_sd_log": dict(zip(keys, post.tolist(), strict=True)),
        "prior_sd": prior_sd,
        "batches": len(parts),
        "phi_keys": PHI_KEYS,
        "phi_cov": [phi_block(joint, j, j) for j in range(len(parts))],
        "phi_joint": joint,
    }
    return out, info


def _check_fleet(batches, keys, analysis: str, mass_level: str) -> dict:
    """The reference globals of ``keys`` that the batches share (CalibrationError unless
    they are carriage batches of one vehicle, the keys globals and the level known)."""
    if not batches:
        raise CalibrationError("no batch to calibrate the global properties on")
    for batch in batches:
        if batch.vehicle.model != CARRIAGE or analysis != "carriage":
            raise CalibrationError(
                f"{batch.path}: global calibration needs a carriage batch and analysis"
            )
    bad = [k for k in keys if k not in GLOBAL_KEYS]
    if bad:
        raise CalibrationError(f"cannot calibrate global(s) {bad}: one of {GLOBAL_KEYS}")
    if mass_level not in ("site-mean", "data"):
        raise CalibrationError(f"mass_level must be 'site-mean' or 'data', got {mass_level!r}")
    first = batches[0]
    g_ref = {k: float(first.vehicle.global_[k]) for k in keys}
    for batch in batches[1:]:
        if any(abs(batch.vehicle.global_[k] - g_ref[k]) > 1e-9 * abs(g_ref[k]) for k in keys):
            raise CalibrationError(
                f"{batch.path}: other reference globals than {first.path}: not one vehicle"
            )
    return g_ref


def _fleet_parts(batches, properties, analysis: str, problem_options) -> list:
    """Per batch: (batch, start properties, its problem, its start θ from those
    properties' locals and speeds, clipped to the problem's box)."""
    parts = []
    for batch, pr in zip(batches, properties, strict=True):
        props0 = pr or default_properties(batch)
        problem = build_problem(batch, analysis, problem_options)
        theta0 = problem.start()
        by_file = {r.file: r for r in props0.runs}
        for i, f in enumerate(problem.files):
            r = by_file.get(f)
            if r is not None:
                theta0[i] = [r.local["m_v"], r.local["I_v"], r.speed_mps]
        theta0 = np.clip(theta0, problem.lower, problem.upper)
        parts.append((batch, props0, problem, theta0))
    return parts


class _JointFit:
    """The joint least-squares problem of :func:`calibrate_fleet_globals`.

    Unknowns ``p = [ln(g / g_ref) (one per key), θ/θ_ref of every batch's free locals]``;
    residuals: every batch's own (its problem rebuilt at the trial g) and the prior's
    ``ln(g / g_ref) / prior_sd``.
    """

    def __init__(self, keys, g_ref: dict, parts: list, prior_sd: float):
        self.keys, self.g_ref, self.parts, self.prior_sd = keys, g_ref, parts, prior_sd
        self.ng = len(keys)
        sizes = [int(pt[2].free.sum()) * pt[2].n_runs for pt in parts]
        self.offs = np.concatenate([[self.ng], self.ng + np.cumsum(sizes)])
        self._cache: dict = {}

    def glob(self, batch, yg) -> dict:
        g = {k: self.g_ref[k] * float(np.exp(v)) for k, v in zip(self.keys, yg, strict=True)}
        return dict(batch.vehicle.global_) | g

    def problems_at(self, yg) -> list:
        """Every batch's problem at the trial ln g (the last 17 kept)."""
        key = tuple(np.round(yg, 12))
        if key not in self._cache:
            if len(self._cache) > 16:
                self._cache.clear()
            self._cache[key] = [rebuild(pb, b, self.glob(b, yg)) for b, _, pb, _ in self.parts]
        return self._cache[key]

    def unpack(self, p, j) -> np.ndarray:
        """Batch ``j``'s θ (runs × [m_v, I_v, v]) from the unknowns."""
        _, _, problem, theta0 = self.parts[j]
        free, ref = problem.free, problem.theta_ref
        th = theta0.copy()
        th[:, free] = p[self.offs[j] : self.offs[j + 1]].reshape(problem.n_runs, -1) * ref[:, free]
        return th

    def fun(self, p) -> np.ndarray:
        probs = self.problems_at(p[: self.ng])
        res = [pb.residuals(self.unpack(p, j)) for j, pb in enumerate(probs)]
        return np.concatenate(res + [p[: self.ng] / self.prior_sd])

    def jac(self, p) -> np.ndarray:
        """Analytic in θ (each problem's own), forward differences in ln g."""
        ng = self.ng
        probs = self.problems_at(p[:ng])
        blocks = []
        for j, pb in enumerate(probs):
            b, _, problem, _ = self.parts[j]
            th = self.unpack(p, j)
            r0, Jt = pb.residuals(th, jacobian=True)
            Jg = np.zeros((len(r0), ng))
            for k in range(ng):
                yg = p[:ng].copy()
                yg[k] += _FD_STEP
                Jg[:, k] = (rebuild(problem, b, self.glob(b, yg)).residuals(th) - r0) / _FD_STEP
            row = np.zeros((len(r0), len(p)))
            row[:, :ng] = Jg
            lo, hi = self.offs[j], self.offs[j + 1]
            row[:, lo:hi] = Jt * problem.theta_ref[:, problem.free].ravel()[None]
            blocks.append(row)
        prior = np.zeros((ng, len(p)))
        prior[:, :ng] = np.eye(ng) / self.prior_sd
        return np.vstack(blocks + [prior])

    def start_and_bounds(self, bound: float):
        """The start (the first batch's globals and every batch's θ) and the box:
        ``|ln(g / g_ref)| <= bound`` and each problem's own bounds on θ."""
        parts, ng = self.parts, self.ng
        props_first = parts[0][1]
        y_g0 = np.array(
            [np.log(float(props_first.global_.get(k, self.g_ref[k])) / self.g_ref[k])
             for k in self.keys]
        )  # fmt: skip
        p0 = np.concatenate(
            [y_g0] + [(th / pb.theta_ref)[:, pb.free].ravel() for _, _, pb, th in parts]
        )
        lo = np.concatenate(
            [np.full(ng, -bound)]
            + [(pb.lower / pb.theta_ref)[:, pb.free].ravel() for *_, pb, _ in parts]
        )
        hi = np.concatenate(
            [np.full(ng, bound)]
            + [(pb.upper / pb.theta_ref)[:, pb.free].ravel() for *_, pb, _ in parts]
        )
        return np.clip(p0, lo + 1e-9, hi - 1e-9), lo, hi

    def properties(self, x, j: int, mass_level: str) -> Properties:
        """Batch ``j``'s properties at the solution ``x`` (its masses scaled to the site
        mean with ``mass_level="site-mean"``)."""
        batch, props0, problem, _ = self.parts[j]
        theta = self.unpack(x, j)
        if mass_level == "site-mean":
            theta = problem.anchor(theta)
        runs = tuple(
            RunProperties(f, {"m_v": float(th[0]), "I_v": float(th[1])}, float(th[2]))
            for f, th in zip(problem.files, theta, strict=True)
        )
        return Properties(
            batch.vehicle.model, self.glob(batch, x[: self.ng]), runs, dict(props0.extra)
        )


def _phi_rows(keys, problem, x, off) -> np.ndarray:
    """Rows mapping the fit's unknowns (ln g, θ/θ_ref per run) to ln φ of one batch
    (:data:`PHI_KEYS`): the globals, and the batch levels (run means of ln m_v, ln I_v);
    the wheelset mass, which the fit does not see, has none."""
    n, free = problem.n_runs, problem.free
    nf = int(free.sum())
    B = np.zeros((len(PHI_KEYS), len(x)))
    for i, k in enumerate(keys):
        B[PHI_KEYS.index(k), i] = 1.0
    z = x[off : off + n * nf].reshape(n, nf)
    for col, name in enumerate(("m_v", "I_v")):
        if not free[col]:
            continue
        c = int(free[:col].sum())
        for r in range(n):
            B[PHI_KEYS.index(name), off + r * nf + c] = 1.0 / (n * z[r, c])
    return B


def _phi_joint(cov, keys, prior_sd, parts, x, offs) -> np.ndarray:
    """Joint covariance of ln φ over the batches of one fit: the shared globals (the
    first seven of :data:`PHI_KEYS`) once, then each batch's two levels.

    A global the fit does not see (m_w, or one held) keeps its prior, independent.
    """
    nb = len(parts)
    rows = [_phi_rows(keys, parts[j][2], x, offs[j]) for j in range(nb)]
    B = np.vstack([rows[0][:7]] + [r[7:] for r in rows])
    out = B @ cov @ B.T
    for i, k in enumerate(PHI_KEYS[:7]):
        if k not in keys:
            out[i, :] = out[:, i] = 0.0
            out[i, i] = prior_sd**2
    return out


def phi_block(joint: np.ndarray, i: int, j: int) -> np.ndarray:
    """Cov(ln φ of batch i, ln φ of batch j) from a joint covariance of :func:`_phi_joint`."""

    def idx(k):
        return np.r_[0:7, 7 + 2 * k, 8 + 2 * k]

    return joint[np.ix_(idx(i), idx(j))]


__all__ = [
    "GLOBAL_KEYS",
    "phi_block",
    "PHI_KEYS",
    "UNIT_SD",
    "calibrate_fleet_globals",
    "calibrate_globals",
    "rebuild",
]
