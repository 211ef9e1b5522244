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

``"raw"`` – the paper's Matrix Method (Eqs 16–17): ``W_A r_A(x) − W_B r_B(x − d) =
W_A² J⁰(x) − W_B² J⁰(x − d)`` (+ ``W_A p(x) − W_B p(x − d)``, which the paper neglects).
J⁰ is written as a bridge part held to zero at the abutments plus a track-compliance
term, constant over the bridge (the local deflection of rail, pad and ballast under the
wheel, which does not scale with the bridge's EI). The paper's indicators use the sum.

``"cross"`` – profile-free: both axles pass the same x, so ``r_A(x) − r_B(x)`` cancels the
profile exactly (and the local track compliance, which is the same for both wheels)::

    r_A(x) − r_B(x) = W_B g(x) − W_A g(x + d) + (W_A − W_B) J⁰(x),   g(x) = J¹(x, x − d)

using Betti's theorem ``J¹(x, x + d) = J¹(x + d, x) = g(x + d)``. ``g``, the cross MR-IL,
is the bridge's deflection at x under a load at x − d: it scales with 1/EI as J⁰ does.

``"profile"`` – the profile over the bridge as one more unknown shared by every run and
both axles, with a Gaussian prior whose two statistics (RMS and RMS of the second
difference) are measured on the batch-mean AP off the bridge; J⁰, the compliance and g
are fitted to the APs themselves, so the profile is told apart from the deflection only
by the spread of the runs' axle loads.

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

Grid: the scan spacing is ``h = d / c`` with the integer ``c = round(d / 0.05 m)``, so the
shift by the axle spacing is exactly ``c`` scans, as in Eq 17.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from .errors import InputError, SolverError
from .profiles import BatchProfiles, RunProfile

#: Target scan spacing of the MR-IL grid, m (the actual one divides the axle spacing).
DX_TARGET_M = 0.05
#: Most scans over a span: a longer span gets a coarser grid. The lines' unknowns, and
#: the per-run normal equations the bootstrap keeps, grow with the scans; at 0.05 m a
#: 60 m span had more than the 1000 unknowns for which they are kept (spans up to 30 m
#: keep 0.05 m).
MAX_SPAN_SCANS = 600
#: Degree of the per-run nuisance polynomial in x (the AP's detrending leaves a
#: quadratic in time per axle, so differences of axles leave a quadratic in x).
NUISANCE_DEGREE = 2
#: Half-width of the transition zone at each abutment where the cross MR-IL may be
#: non-zero although one of its two points is off the deck (rail continuity), m.
CROSS_MARGIN_M = 1.0
#: Segments of the cubic spline of the bridge part of J⁰ (resolution L/12: ample for a
#: deflection line, too coarse to mimic the local compliance step at an abutment).
BRIDGE_SEGMENTS = 12
#: Length of track before the bridge whose mean AP identifies the track, m.
TRACK_SIGNATURE_M = 60.0
#: Least relative spread (SD) of the runs' axle loads for the weights route.
MIN_LOAD_SPREAD = 0.01
#: Least share of the axles' off-bridge difference that the track compliance times their
#: dynamic loads must explain for the cross routes to use the dynamic loads (and for the
#: within-bogie refinement to be kept). Measured: 0.81-0.99 on clean data of three
#: configurations and the independent samples (refined properties); 0.52-0.58 on the
#: noisy blind test, where the fit is the sensor noise that the AP and the wheelset's
#: inertia term share (c 10 times too small), and below 0.3 for a half-car.
MIN_COMPLIANCE_R2 = 0.7
#: Number of bootstrap replicates over runs.
N_BOOT = 100
#: Fewest runs a batch needs for its bootstrap intervals: resampling one or two runs
#: gives one or three distinct replicates, an interval of (nearly) zero width that
#: would claim a certainty a single crossing does not have.
MIN_BOOT_RUNS = 3
ROUTES = ("raw", "cross", "cross-gls", "weights", "profile")
#: Cut-off wavelength, as a fraction of the span, of the low-pass under the mid-span
#: reading of the best-estimate lines.
MID_LOWPASS_FRACTION = 0.5


# --------------------------------------------------------------------------------------
# Moving-reference deflections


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
        xs = k * h
        ra = np.interp(xs, run.x[a], run.ap_time[a], left=np.nan, right=np.nan)
        rb = np.interp(xs, run.x[b], run.ap_time[b], left=np.nan, right=np.nan)
        w = np.asarray(run.axle_loads_N, dtype=float)
        dq = {}
        if run.dyn_load_N is not None:

            def at(axle, pos, run=run):
                x, q = run.x[axle], run.dyn_load_N[axle]
                return np.interp(pos, x, q, left=np.nan, right=np.nan)

            dq = dict(
                dq_a=at(a, xs), dq_b=at(b, xs), dq_a_lead=at(a, xs + d), dq_b_trail=at(b, xs - d)
            )
            # The loads that weight g: what varies within one axle spacing averages out
            # against the smooth line, and there the AP's sensor noise, made a second
            # derivative by the wheelset's inertia, is all there is (on the noisy blind
            # test, unfiltered weights put D off by tens of points).
            for key in ("dq_a_lead", "dq_b_trail"):
                ok = np.isfinite(dq[key])
                dq[key][ok] = lowpass(dq[key][ok], h, d)
        out.append(
            MovingReference(
                run.file, k, h, c, ra, rb, float(w[a]), float(w[b]), d, run.speed_mps, **dq
            )
        )
    return tuple(out)


# --------------------------------------------------------------------------------------
# Generic regularised least squares: shared unknowns θ, per-run nuisance β_r.


@dataclass(frozen=True, eq=False)
class _RunData:
    """One run's rows: ``y ≈ X θ + N β``."""

    X: sp.csr_matrix
    N: np.ndarray
    y: np.ndarray


@dataclass(frozen=True, eq=False)
class _Problem:
    """Shared unknowns θ of size p, with a smoothness penalty P (scaled by λ), a fixed
    prior Q, and entries of θ held to zero (``zero``)."""

    runs: tuple[_RunData, ...]
    P: np.ndarray
    Q: np.ndarray
    zero: np.ndarray  # bool (p,)

    @property
    def p(self) -> int:
        return self.P.shape[0]

    @property
    def free(self) -> np.ndarray:
        return ~self.zero


@dataclass(frozen=True, eq=False)
class _Reduced:
    """Per-run normal equations with the nuisance eliminated (all p unknowns)."""

    A: np.ndarray  # (n_runs, m, m)
    b: np.ndarray  # (n_runs, m)
    yy: np.ndarray  # (n_runs,) ‖(I − Π_N) y‖²
    n: np.ndarray  # rows per run
    q: np.ndarray  # nuisance unknowns per run


def _reduce(prob: _Problem, per_run: bool = True) -> _Reduced:
    """Eliminate each run's nuisance: ``Ã = Xᵀ(I − Π_N)X``, ``b̃ = Xᵀ(I − Π_N)y``.

    With ``per_run=False`` only the sums are kept (one "run"): no bootstrap then.
    """
    A, b, yy, n, q = [], [], [], [], []
    for rd in prob.runs:
        X = rd.X.toarray() if sp.issparse(rd.X) else np.asarray(rd.X)
        N = rd.N
        if N.shape[1]:
            Qn, _ = np.linalg.qr(N)
            Xr = X - Qn @ (Qn.T @ X)
            yr = rd.y - Qn @ (Qn.T @ rd.y)
        else:
            Xr, yr = X, rd.y
        A.append(Xr.T @ Xr)
        b.append(Xr.T @ yr)
        yy.append(yr @ yr)
        n.append(len(rd.y))
        q.append(N.shape[1])
        if not per_run and len(A) == 2:
            A, b = [A[0] + A[1]], [b[0] + b[1]]
            yy, n, q = [yy[0] + yy[1]], [n[0] + n[1]], [q[0] + q[1]]
    return _Reduced(np.array(A), np.array(b), np.array(yy), np.array(n), np.array(q))


def _solve_normal(A, b, P, Q, lam):
    """θ of ``(A + λP + Q) θ = b`` (the normal equations of the penalised problem)."""
    from scipy.linalg import LinAlgError, cho_factor, cho_solve

    M = A + lam * P + Q
    try:
        return cho_solve(cho_factor(M, check_finite=False), b, check_finite=False)
    except LinAlgError:
        return np.linalg.lstsq(M, b, rcond=None)[0]


def _gcv(red: _Reduced, free, P, Q, lams) -> tuple[float, np.ndarray]:
    """Generalised cross-validation: λ minimising ``n RSS(λ) / (n − tr H(λ))²``.

    ``tr H`` counts the nuisance unknowns plus ``tr((Ã + λP + Q)⁻¹ Ã)``; the fixed prior
    Q is part of the smoother. One generalised eigen-decomposition of (P, Ã + Q) gives
    every λ at O(m²): with ``Tᵀ(Ã + Q)T = I`` and ``TᵀPT = diag(s)``,
    ``(Ã + λP + Q)⁻¹ = T diag(1/(1 + λs)) Tᵀ``.
    """
    A, b = red.A.sum(0)[np.ix_(free, free)], red.b.sum(0)[free]
    yy, n, q = red.yy.sum(), red.n.sum(), red.q.sum()
    S = A + Q
    m = len(b)
    S = S + np.eye(m) * (1e-12 * max(np.trace(S), 1e-300) / m)
    Lc = np.linalg.cholesky(S)
    Li = np.linalg.solve(Lc, np.eye(m))
    s, U = np.linalg.eigh(Li @ P @ Li.T)
    s = np.clip(s, 0.0, None)
    T = Li.T @ U
    C = T.T @ A @ T
    z = T.T @ b
    cd = np.diag(C)
    scores = np.full(len(lams), np.inf)
    for i, lam in enumerate(lams):
        f = 1.0 / (1.0 + lam * s)
        w = z * f
        rss = yy - 2 * (z @ w) + w @ C @ w
        dof = n - q - np.sum(cd * f)
        if dof > 0:
            scores[i] = n * max(rss, 0.0) / dof**2
    return float(lams[int(np.argmin(scores))]), scores


def _lam_grid(red: _Reduced, free, P) -> np.ndarray:
    """Candidate λ around the scale at which the penalty matches the data term."""
    A = red.A.sum(0)[np.ix_(free, free)]
    scale = np.trace(A) / max(np.trace(P), 1e-300)
    return scale * np.logspace(-9, 3, 49)


def _compress(rd: _RunData) -> _RunData:
    """The same misfit in p + q rows: ``‖[X N][θ; β] − y‖² = ‖R[θ; β] − Qᵀy‖² + const``."""
    p = rd.X.shape[1]
    XN = np.hstack([rd.X.toarray(), rd.N])
    if XN.shape[0] <= XN.shape[1]:
        return rd
    Qm, R = np.linalg.qr(XN)
    return _RunData(sp.csr_matrix(R[:, :p]), R[:, p:], Qm.T @ rd.y)


def _solve_cvxpy(
    prob: _Problem, lam: float, red: _Reduced | None = None, compress: str = "normal"
) -> tuple[np.ndarray, float]:
    """The joint problem in cvxpy, solved by Clarabel: θ and the solve's wall time (s).

    ``min Σ_r ‖X_r θ + N_r β_r − y_r‖² + λ θᵀPθ + θᵀQθ  s.t.  θ[zero] = 0``.

    ``compress`` gives the data term to cvxpy in one of three equal forms (equal up to a
    constant, so with the same minimiser): ``"none"`` every row with the nuisance β_r
    as variables; ``"qr"`` each run's rows reduced by QR to p + q rows, β_r still
    variables; ``"normal"`` (default, fastest) the nuisance profiled out and the data
    term ``θᵀÃθ − 2b̃ᵀθ`` written as ``‖Rθ − z‖²`` with ``RᵀR = Ã``, ``Rᵀz = b̃``.
    """
    import cvxpy as cp

    p = prob.p
    theta = cp.Variable(p)
    if compress == "normal":
        red = red or _reduce(prob)
        A, b = red.A.sum(0), red.b.sum(0)
        w, V = np.linalg.eigh(0.5 * (A + A.T))
        keep = w > w.max() * 1e-13
        R = (V[:, keep] * np.sqrt(w[keep])).T
        z = (V[:, keep].T @ b) / np.sqrt(w[keep])
        data = cp.sum_squares(R @ theta - z)
    elif compress in ("qr", "none"):
        runs = [_compress(rd) for rd in prob.runs] if compress == "qr" else list(prob.runs)
        betas = [cp.Variable(rd.N.shape[1]) for rd in runs if rd.N.shape[1]]
        X = sp.vstack([rd.X for rd in runs]).tocsr()
        y = np.concatenate([rd.y for rd in runs])
        resid = X @ theta - y
        if betas:
            N = sp.block_diag([sp.csr_matrix(rd.N) for rd in runs]).tocsr()
            resid = resid + N @ cp.hstack(betas)
        data = cp.sum_squares(resid)
    else:
        raise InputError(f"unknown compression {compress!r}")
    RP = _sqrt_psd(lam * prob.P + prob.Q)
    obj = data + cp.sum_squares(RP @ theta) if RP.shape[0] else data
    cons = [theta[np.flatnonzero(prob.zero)] == 0] if prob.zero.any() else []
    pr = cp.Problem(cp.Minimize(obj), cons)
    t0 = time.perf_counter()
    try:
        pr.solve(solver=cp.CLARABEL)
    except cp.error.SolverError as exc:
        raise SolverError(f"Clarabel failed on the MR-IL problem: {exc}") from None
    secs = time.perf_counter() - t0
    if pr.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
        raise SolverError(f"Clarabel did not solve the MR-IL problem: status {pr.status}")
    return np.asarray(theta.value, dtype=float), secs


def _sqrt_psd(M: np.ndarray) -> sp.csr_matrix:
    """A matrix R with RᵀR = M for symmetric positive semi-definite M."""
    w, V = np.linalg.eigh(0.5 * (M + M.T))
    keep = w > w.max() * 1e-14 if w.max() > 0 else np.zeros_like(w, bool)
    R = (V[:, keep] * np.sqrt(w[keep])).T
    return sp.csr_matrix(R)


def _second_difference(m: int) -> sp.csr_matrix:
    """(m−2, m) second-difference operator."""
    if m < 3:
        return sp.csr_matrix((0, m))
    return sp.diags([1.0, -2.0, 1.0], [0, 1, 2], shape=(m - 2, m)).tocsr()


def _smoothness(m: int, pad: bool) -> np.ndarray:
    """DᵀD of second differences; with ``pad`` the line continues as zero beyond its
    ends, so the penalty also asks for zero slope there (a deflection line under a load
    at a rigid support has zero slope: ``J⁰′(0) = 2 ∂G/∂x(0, 0) = 0``)."""
    D = _second_difference(m + 4 if pad else m)
    if pad:
        D = D[:, 2:-2]
    return (D.T @ D).toarray()


def _nuisance(x: np.ndarray, scale: float, degree: int = NUISANCE_DEGREE) -> np.ndarray:
    """Polynomial columns in x (scaled) for one run's drift and offset."""
    s = x / scale
    return np.vander(s, degree + 1, increasing=True)


# --------------------------------------------------------------------------------------
# The blocks of the unknowns


def _knots(h, lo, hi):
    return np.arange(int(np.ceil(lo / h - 1e-9)), int(np.floor(hi / h + 1e-9)) + 1)


def _cross_knots(h, d, L, margin=CROSS_MARGIN_M):
    """Scan knots of the cross MR-IL g on d − margin .. L + margin, or None where the
    axles are never both near the deck (fewer than 5 knots: no cross line exists)."""
    kg = _knots(h, d - margin, L + margin)
    return kg if len(kg) >= 5 else None


def _select(k_rows: np.ndarray, knots: np.ndarray) -> sp.csr_matrix:
    """S with S[i, j] = 1 where scan ``k_rows[i]`` is knot ``knots[j]``."""
    pos = k_rows - knots[0]
    ok = (pos >= 0) & (pos < len(knots))
    rows = np.flatnonzero(ok)
    return sp.csr_matrix((np.ones(len(rows)), (rows, pos[ok])), shape=(len(k_rows), len(knots)))


# --------------------------------------------------------------------------------------
# Results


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


# --------------------------------------------------------------------------------------
# Route builders


def _check(refs):
    if not refs:
        raise InputError("the batch has no runs")
    h, c = refs[0].h, refs[0].c
    for r in refs:
        if r.h != h or r.c != c or not np.array_equal(r.k, refs[0].k):
            raise InputError(f"{r.file}: moving-reference grid differs from the batch's")
    return h, c


def _rows(mask, file, what):
    if mask.sum() < 10:
        raise InputError(f"{file}: too few samples over the bridge for the {what} MR-IL")
    return mask


def _bridge_basis(x: np.ndarray, L: float, n_seg: int = BRIDGE_SEGMENTS) -> np.ndarray:
    """Cubic B-splines on ``n_seg`` uniform segments of 0 … L, evaluated at ``x``.

    The first and last two coefficients set the value and the slope at the abutments.
    """
    from scipy.interpolate import BSpline

    t = np.concatenate([[0.0] * 3, np.linspace(0.0, L, n_seg + 1), [L] * 3])
    xc = np.clip(x, 0.0, L)
    return BSpline.design_matrix(xc, t, 3).toarray()


def _split_unknowns(kj, h, L):
    """θ = [bridge part (B-spline on the scans ``kj``), compliance]: the basis ``B``, the
    entries held to zero (value and slope of the bridge part at the abutments) and the
    smoothness penalty on the bridge part."""
    B = _bridge_basis(kj * h, L)
    nb = B.shape[1]
    zero = np.zeros(nb + 1, bool)
    zero[[0, 1, nb - 2, nb - 1]] = True
    P = np.zeros((nb + 1, nb + 1))
    P[:nb, :nb] = _smoothness(nb, pad=False)
    return B, zero, P


def _build_raw(refs, L, wbar, unit, split=True, degree=NUISANCE_DEGREE):
    """Eq 16–17 rows.

    ``split=True``: θ = [bridge part as B-spline coefficients, compliance]; the bridge
    part is held to zero (value and slope) at the abutments and the compliance is
    constant on 0 … L, so J⁰ = B θ_b + c. ``split=False``: θ = J⁰ free on the scans
    0 … L (the paper's K − c ordinates, smoothness penalty only).

    Returns the problem, the scan indices ``kj`` of 0 … L and the matrix ``B`` that maps
    θ to the bridge part on them (``J⁰ = B θ + χ c``).
    """
    h, c = _check(refs)
    kj = _knots(h, 0.0, L)
    nj = len(kj)
    if split:
        B, zero, P = _split_unknowns(kj, h, L)
    else:
        B = np.eye(nj)
        zero = np.zeros(nj + 1, bool)
        zero[nj] = True
        P = np.zeros((nj + 1, nj + 1))
        P[:nj, :nj] = _smoothness(nj, pad=False)
    runs = []
    for r in refs:
        k = r.k
        ib = np.arange(len(k)) - c  # index of scan k − c
        ok = ib >= 0
        rb_shift = np.full(len(k), np.nan)
        rb_shift[ok] = r.r_b[ib[ok]]
        y = (r.w_a * r.r_a - r.w_b * rb_shift) / (wbar * unit)
        xs = k * h
        m = np.isfinite(y)
        _rows(m & (xs >= 0) & (xs <= L + r.spacing_m), r.file, "raw")
        kr = k[m]
        SA = _select(kr, kj)  # J⁰ at x_k
        SB = _select(kr - c, kj)  # J⁰ at x_k − d
        XJ = (r.w_a / wbar) ** 2 * SA - (r.w_b / wbar) ** 2 * SB
        chi = np.asarray(XJ.sum(axis=1)).ravel()  # the compliance: J⁰ = b + c on 0..L
        X = sp.hstack([sp.csr_matrix(XJ @ B), sp.csr_matrix(chi[:, None])]).tocsr()
        N = _nuisance(kr * h, L, degree)
        runs.append(_RunData(X, N, y[m]))
    return _Problem(tuple(runs), P, np.zeros_like(P), zero), kj, B


def _build_weights(refs, L, wbar, unit, degree=NUISANCE_DEGREE):
    """Eq 16 rows with the profile as one unknown shared by the runs, told apart from the
    deflection by the spread of the runs' axle loads.

    ``(W_A r_A(x) − W_B r_B(x − d)) / W_A = [p(x) − ρ p(x − d)] + W_A J⁰(x) − (W_B²/W_A)
    J⁰(x − d)`` with ρ = W_B/W_A fixed by the vehicle's geometry: the bracket is the same
    for every run, so subtracting the batch mean at each scan removes it exactly and
    leaves J⁰ scaled by each run's load less the mean load. Being a same-time difference
    of two axles of one bogie, it is blind to any error common to both (the unmodelled
    body of a half-car analysis). θ and B as :func:`_build_raw` with ``split=True``.
    """
    h, c = _check(refs)
    kj = _knots(h, 0.0, L)
    B, zero, P = _split_unknowns(kj, h, L)
    a = np.array([r.w_a / wbar for r in refs])
    bw = np.array([r.w_b**2 / (r.w_a * wbar) for r in refs])
    if len(refs) < 3 or np.std(a) < MIN_LOAD_SPREAD * np.mean(a):
        raise InputError(
            f"the runs' axle loads vary by less than {100 * MIN_LOAD_SPREAD:g} %: "
            "the weights route cannot tell the profile from the deflection"
        )
    ys = []
    for r in refs:
        ib = np.arange(len(r.k)) - c
        rb_shift = np.full(len(r.k), np.nan)
        rb_shift[ib >= 0] = r.r_b[ib[ib >= 0]]
        ys.append((r.w_a * r.r_a - r.w_b * rb_shift) / (r.w_a * unit))
    ys = np.array(ys)
    m = np.all(np.isfinite(ys), axis=0)
    _rows(m & (refs[0].k * h >= 0) & (refs[0].k * h <= L + refs[0].spacing_m), "batch", "weights")
    kr = refs[0].k[m]
    yc = ys[:, m] - ys[:, m].mean(0)
    SA, SB = _select(kr, kj), _select(kr - c, kj)
    runs = []
    for i in range(len(refs)):
        XJ = (a[i] - a.mean()) * SA - (bw[i] - bw.mean()) * SB
        chi = np.asarray(XJ.sum(axis=1)).ravel()
        X = sp.hstack([sp.csr_matrix(XJ @ B), sp.csr_matrix(chi[:, None])]).tocsr()
        runs.append(_RunData(X, _nuisance(kr * h, L, degree), yc[i]))
    return _Problem(tuple(runs), P, np.zeros_like(P), zero), kj, B


def _build_cross(
    refs,
    L,
    wbar,
    unit,
    j0_known=None,
    kj=None,
    margin=CROSS_MARGIN_M,
    degree=NUISANCE_DEGREE,
    spectrum=None,
    compliance=None,
    dynamic_j0=False,
):
    """Profile-free rows ``r_A(x) − r_B(x)``; θ = g on d − m .. L + m (ends zero).

    With a track ``compliance`` (m/N, :func:`track_compliance`) and references that carry
    the dynamic loads, the axles' loads are their static loads plus their dynamic parts
    at each position, and the compliance times the two axles' dynamic-load difference is
    taken off the rows (module doc, "Dynamic loads"); ``dynamic_j0`` adds the deck's
    deflection under the two axles' dynamic-load difference.

    With ``spectrum`` (from :func:`offbridge_spectrum`) it also returns, per run, the
    eigen-decomposition of the covariance of the off-bridge difference at that run's
    speed and rows (for :func:`_gls_cross`).
    """
    h, c = _check(refs)
    d = refs[0].spacing_m
    kg = _cross_knots(h, d, L, margin)
    if kg is None:
        raise InputError("the axle spacing leaves no cross MR-IL on this span")
    p = len(kg)
    dyn = compliance is not None and all(r.has_dynamic_loads for r in refs)
    zero = np.zeros(p, bool)
    zero[[0, p - 1]] = True
    runs, eig = [], []
    for r in refs:
        y = (r.r_a - r.r_b) / unit
        if dyn:
            y = y - compliance * (r.dq_a - r.dq_b) / unit
        if j0_known is not None and r.w_a != r.w_b:
            # (W_A − W_B) J⁰(x): static loads of a bogie's axles are equal for the
            # project's vehicles; otherwise the raw route's J⁰ stands in for it.
            y = y - (r.w_a - r.w_b) * np.interp(r.k * h, kj * h, j0_known, 0, 0) / unit
        m = np.isfinite(y)
        if dyn:
            m &= np.isfinite(r.dq_a + r.dq_b + r.dq_a_lead + r.dq_b_trail)
        _rows(m & (r.k * h >= 0) & (r.k * h <= L), r.file, "cross")
        kr = r.k[m]
        s_here, s_ahead = _select(kr, kg), _select(kr + c, kg)
        if dyn:
            q_b = sp.diags((r.w_b + r.dq_b_trail[m]) / wbar)
            q_a = sp.diags((r.w_a + r.dq_a_lead[m]) / wbar)
            X = q_b @ s_here - q_a @ s_ahead
            if dynamic_j0:
                # (ΔQ_A − ΔQ_B)(x) J⁰(x), with J⁰(x) ≈ (g(x) + g(x + d)) / 2 (a beam's
                # influence line is smooth at the load: ~17 % low at mid-span for d = L/6).
                diff = (r.dq_a[m] - r.dq_b[m]) / wbar
                X = X + sp.diags(0.5 * diff) @ (s_here + s_ahead)
        else:
            X = (r.w_b / wbar) * s_here - (r.w_a / wbar) * s_ahead
        N = _nuisance(kr * h, L, degree)
        yr = y[m]
        if spectrum is not None:
            f, w = spectrum
            lags = np.arange(kr[-1] - kr[0] + 1) * h / r.speed_mps  # s
            C = (w[None, :] * np.cos(2 * np.pi * lags[:, None] * f[None, :])).sum(1) / unit**2
            ev, V = np.linalg.eigh(C[np.abs(kr[:, None] - kr[None, :])])
            eig.append((np.clip(ev, 0.0, None), V))
        runs.append(_RunData(X.tocsr(), N, yr))
    D = _second_difference(p)
    prob = _Problem(tuple(runs), (D.T @ D).toarray(), np.zeros((p, p)), zero)
    return (prob, kg, eig) if spectrum is not None else (prob, kg)


def offbridge_differences(
    refs: tuple[MovingReference, ...],
    bridge_length_m: float,
    margin_m: float = CROSS_MARGIN_M,
    degree: int = NUISANCE_DEGREE,
) -> tuple[np.ndarray, np.ndarray]:
    """The two axles' AP and dynamic-load differences off the bridge, drift removed.

    Rows more than ``margin_m`` beyond either abutment, each reference's polynomial
    nuisance projected out, stacked over the references.

    Returns
    -------
    y : ndarray
        ``P⊥(r_A − r_B)``, m.
    q : ndarray
        ``P⊥(ΔQ_A − ΔQ_B)``, N (empty when a reference carries no dynamic loads).
    """
    L = float(bridge_length_m)
    ys, qs = [], []
    for r in refs:
        if not r.has_dynamic_loads:
            return np.zeros(0), np.zeros(0)
        x = r.x
        y, q = r.r_a - r.r_b, r.dq_a - r.dq_b
        m = np.isfinite(y + q) & ((x < -margin_m) | (x > L + margin_m))
        if m.sum() <= 3 * (degree + 1):
            continue
        Qn, _ = np.linalg.qr(_nuisance(x[m], L, degree))
        ys.append(y[m] - Qn @ (Qn.T @ y[m]))
        qs.append(q[m] - Qn @ (Qn.T @ q[m]))
    if not ys:
        return np.zeros(0), np.zeros(0)
    return np.concatenate(ys), np.concatenate(qs)


def compliance_fit(y: np.ndarray, q: np.ndarray) -> tuple[float, float, np.ndarray]:
    """Least-squares ``c`` of ``y ≈ c q``, the share of ``y`` it explains, the residual."""
    qq, yy = float(q @ q), float(y @ y)
    if qq <= 0 or yy <= 0:
        return 0.0, 0.0, y
    c = float(y @ q) / qq
    res = y - c * q
    return c, 1.0 - float(res @ res) / yy, res


def offbridge_references(
    profiles: BatchProfiles, bridge_length_m: float
) -> tuple[MovingReference, ...]:
    """Moving references of every bogie of the analysis model over the whole record (all
    its off-bridge track, not only a span's length beside the bridge), for the fits that
    use the off-bridge rows (:func:`track_compliance`, :mod:`railopt.refine`)."""
    L = float(bridge_length_m)
    margin = max(float(-profiles.grid[0]), float(profiles.grid[-1] - L), L)
    n_bogies = profiles.runs[0].x.shape[0] // 2
    return tuple(
        r
        for bogie in range(1, n_bogies + 1)
        for r in moving_reference(profiles, L, bogie, margin_m=margin)
    )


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


def _merge_runs(red: _Reduced, n_runs: int) -> _Reduced:
    """Sum the entries ``i, i + n_runs, i + 2 n_runs, …`` (one run's bogies) of a
    per-passage reduction into one entry per run."""
    k = red.A.shape[0]
    if k == n_runs or k % n_runs:
        return red
    g = k // n_runs

    def s(a):
        return a.reshape((g, n_runs) + a.shape[1:]).sum(0)

    return _Reduced(s(red.A), s(red.b), s(red.yy), s(red.n), s(red.q))


def _rotate(prob: _Problem, eig) -> list:
    """Each run's rows in the eigenbasis of its error covariance: ``(Vᵀ X, Vᵀ N, Vᵀ y)``
    (dense), the part of the whitening that does not depend on σ²."""
    return [
        (V.T @ rd.X.toarray(), V.T @ rd.N, V.T @ rd.y)
        for rd, (_, V) in zip(prob.runs, eig, strict=True)
    ]


def _whiten(prob: _Problem, eig, sigma2: float, rotated=None) -> tuple[_Problem, float]:
    """Rows of each run whitened by ``Σ = C_e + σ² I`` (``C_e = V diag(ev) Vᵀ``), and
    the part of the restricted log-likelihood that depends on Σ: ``−½ Σ_r log|Σ_r|``.

    ``rotated`` (:func:`_rotate` of the same problem, to reuse over σ²) gives the same
    rows; the whitened ``X`` are then dense arrays (which :func:`_reduce` takes too).
    """
    runs, logdet = [], 0.0
    if rotated is None:
        rotated = _rotate(prob, eig)
        dense = False
    else:
        dense = True
    for (ev, _), (VX, VN, Vy) in zip(eig, rotated, strict=True):
        s = 1.0 / np.sqrt(ev + sigma2)
        X = s[:, None] * VX
        runs.append(_RunData(X if dense else sp.csr_matrix(X), s[:, None] * VN, s * Vy))
        logdet += float(np.sum(np.log(ev + sigma2)))
    return _Problem(tuple(runs), prob.P, prob.Q, prob.zero), -0.5 * logdet


def _gls_cross(prob: _Problem, eig, lam=None):
    """The cross route by generalised least squares with ``Σ = C_e + σ² I``.

    ``C_e`` is the off-bridge error covariance (known, absolute); ``σ²`` the white part
    that only the bridge rows show (vibration, model error), chosen by maximising the
    restricted likelihood over a grid (λ by GCV at each σ²).
    """
    c0 = max(float(np.mean([ev.mean() for ev, _ in eig])), 1e-30)  # C_e(0)
    best = None
    rotated = _rotate(prob, eig)
    for f in np.logspace(-4, 2, 13):
        wp, half_logdet = _whiten(prob, eig, f * c0, rotated)
        red = _reduce(wp)
        free = wp.free
        P, Q = wp.P[np.ix_(free, free)], wp.Q[np.ix_(free, free)]
        lam_f = lam if lam is not None else _gcv(red, free, P, Q, _lam_grid(red, free, P))[0]
        A, b = red.A.sum(0)[np.ix_(free, free)], red.b.sum(0)[free]
        th = _solve_normal(A, b, P, Q, lam_f)
        rss = red.yy.sum() - 2 * th @ b + th @ A @ th
        # REML: the nuisance's own determinant, −½ Σ log|N_wᵀ N_w|.
        nn = sum(np.linalg.slogdet(rd.N.T @ rd.N)[1] for rd in wp.runs if rd.N.shape[1])
        ll = half_logdet - 0.5 * rss - 0.5 * nn
        if best is None or ll > best[0]:
            best = (ll, f * c0, wp, red, lam_f)
    # Rows rescaled by σ (λ by σ²): the same minimiser, with the data in the units of
    # the unweighted problem, which the conic solver needs when C_e is tiny.
    _, sigma2, wp, red, lam_f = best
    sc = float(np.sqrt(sigma2))
    wp = _Problem(
        tuple(_RunData(sp.csr_matrix(sc * rd.X), sc * rd.N, sc * rd.y) for rd in wp.runs),
        wp.P,
        wp.Q,
        wp.zero,
    )
    red = _Reduced(red.A * sigma2, red.b * sigma2, red.yy * sigma2, red.n, red.q)
    return sigma2, wp, red, lam_f * sigma2


def offbridge_spectrum(
    profiles: BatchProfiles, bogie: int = 1, dx: float = DX_TARGET_M, degree=NUISANCE_DEGREE
) -> tuple[np.ndarray, np.ndarray]:
    """Spectrum in time of the two axles' AP difference at the same position, off the bridge.

    Off the bridge ``r_A(x) − r_B(x)`` holds no deflection and no profile: only what the
    analysis gets wrong in time between the two passages (an unmodelled common-mode
    force: with the half-car for a carriage, the carriage body's secondary-suspension
    force; the integration drift; noise). Its covariance, a function of the time lag,
    is assumed to hold on the bridge too; the cross route then weights its rows by its
    inverse (generalised least squares), which predicts that error over the bridge from
    the runs' own off-bridge records.

    Returns
    -------
    f : ndarray  frequencies, Hz
    w : ndarray  variance per frequency bin, m² (Welch PSD × Δf), pooled over runs
    """
    from scipy.signal import welch

    a, b = 2 * (bogie - 1), 2 * (bogie - 1) + 1
    d = axle_spacing(profiles.runs[0], bogie)
    speeds = np.array([r.speed_mps for r in profiles.runs])
    dt0 = dx / speeds.mean()
    series = []
    for r in profiles.runs:
        x0 = max(r.x[a].min(), r.x[b].min())
        x1 = -d - 1.0
        if x1 - x0 < 10 * d:
            continue
        xs = np.arange(x0, x1, dx)
        delta = np.interp(xs, r.x[a], r.ap_time[a]) - np.interp(xs, r.x[b], r.ap_time[b])
        ts = xs / r.speed_mps
        tu = np.arange(ts[0], ts[-1], dt0)
        du = np.interp(tu, ts, delta)
        du = du - np.polyval(np.polyfit(tu, du, degree), tu)
        series.append(du)
    if not series:
        raise InputError("too little off-bridge track for the cross route's error model")
    nseg = min(len(s) for s in series)
    psd, wts = 0.0, 0.0
    for s in series:
        f, P = welch(s, fs=1 / dt0, nperseg=nseg, window="hann", detrend="linear")
        psd, wts = psd + P * len(s), wts + len(s)
    psd = psd / wts
    return f, psd * (f[1] - f[0])


def _profile_prior(refs, h, L):
    """RMS of the profile and of its second difference, from the batch-mean AP off the
    bridge (both axles, all runs), m."""
    stack = np.array([[r.r_a, r.r_b] for r in refs])
    with np.errstate(all="ignore"):
        mean = np.nanmean(stack, axis=(0, 1))
    xs = refs[0].k * h
    off = np.isfinite(mean) & (xs < -refs[0].spacing_m)
    seg = mean[off]
    seg = seg - np.polyval(np.polyfit(xs[off], seg, NUISANCE_DEGREE), xs[off])
    if len(seg) < 10:
        raise InputError("too little off-bridge track for the profile prior")
    return float(np.std(seg)), float(np.std(np.diff(seg, 2)))


def _build_profile(refs, L, wbar, unit, margin=CROSS_MARGIN_M, degree=NUISANCE_DEGREE):
    """APs of both axles; θ = [bridge part (B-spline), compliance, g, profile p]."""
    h, c = _check(refs)
    d = refs[0].spacing_m
    kj = _knots(h, 0.0, L)
    kg = _knots(h, d - margin, L + margin)
    kp = refs[0].k
    Bj = _bridge_basis(kj * h, L)
    nj, ng, npf = Bj.shape[1], len(kg), len(kp)
    sj, sc = slice(0, nj), slice(nj, nj + 1)
    sg, spf = slice(nj + 1, nj + 1 + ng), slice(nj + 1 + ng, nj + 1 + ng + npf)
    p = spf.stop
    zero = np.zeros(p, bool)
    zero[[0, 1, nj - 2, nj - 1, sg.start, sg.stop - 1]] = True
    runs = []
    for r in refs:
        rows_X, rows_y, rows_N = [], [], []
        for axle in (0, 1):
            rr = (r.r_a if axle == 0 else r.r_b) / unit
            m = np.isfinite(rr)
            kr = r.k[m]
            SJ = _select(kr, kj)
            wj = (r.w_a if axle == 0 else r.w_b) / wbar
            wg = (r.w_b if axle == 0 else r.w_a) / wbar
            SG = _select(kr, kg) if axle == 0 else _select(kr + c, kg)
            chi = np.asarray(SJ.sum(axis=1)).ravel()
            X = sp.hstack(
                [
                    sp.csr_matrix(wj * (SJ @ Bj)),
                    sp.csr_matrix(wj * chi[:, None]),
                    wg * SG,
                    _select(kr, kp),
                ]
            ).tocsr()
            Nn = _nuisance(kr * h, L, degree)
            Nfull = np.zeros((len(kr), 2 * Nn.shape[1]))
            Nfull[:, axle * Nn.shape[1] : (axle + 1) * Nn.shape[1]] = Nn
            rows_X.append(X)
            rows_y.append(rr[m])
            rows_N.append(Nfull)
        runs.append(_RunData(sp.vstack(rows_X).tocsr(), np.vstack(rows_N), np.concatenate(rows_y)))
    # Penalties: smoothness of the bridge part and of g (scaled by λ); the profile's
    # Gaussian prior is fixed by its off-bridge statistics relative to the data noise.
    P = np.zeros((p, p))
    P[sj, sj] = _smoothness(nj, pad=False)
    P[sg, sg] = _smoothness(ng, pad=False)
    rms, rms_d2 = _profile_prior(refs, h, L)
    sigma_e = _noise_rms(refs, unit)
    Dp = _second_difference(npf).toarray()
    Q = np.zeros((p, p))
    Q[spf, spf] = (sigma_e / (rms_d2 / unit)) ** 2 * (Dp.T @ Dp) + (
        sigma_e / (rms / unit)
    ) ** 2 * np.eye(npf)
    return _Problem(tuple(runs), P, Q, zero), kj, Bj, (sj, sc, sg, spf)


def _noise_rms(refs, unit) -> float:
    """RMS scatter of the runs' APs about the batch mean off the bridge (scaled units)."""
    stack = np.array([[r.r_a, r.r_b] for r in refs]) / unit
    xs = refs[0].k * refs[0].h
    off = xs < -refs[0].spacing_m
    with np.errstate(all="ignore"):
        dev = stack[..., off] - np.nanmean(stack[..., off], axis=0, keepdims=True)
    s = float(np.sqrt(np.nanmean(dev**2)))
    return max(s, 1e-6)


# --------------------------------------------------------------------------------------
# Statistics and bootstrap


def _boot_indices(n_runs, n_boot, seed):
    rng = np.random.default_rng(seed)
    return rng.integers(0, n_runs, size=(n_boot, n_runs))


def _boot_joint(red: _Reduced, prob: _Problem, lam, idx, post):
    """Bootstrap over runs of a joint fit: resampled normal equations, same λ."""
    free = prob.free
    P, Q = prob.P[np.ix_(free, free)], prob.Q[np.ix_(free, free)]
    out = []
    for sel in idx:
        cnt = np.bincount(sel, minlength=red.A.shape[0]).astype(float)
        A = np.tensordot(cnt, red.A, 1)[np.ix_(free, free)]
        b = (cnt @ red.b)[free]
        th = np.zeros(prob.p)
        th[free] = _solve_normal(A, b, P, Q, lam)
        out.append(post(th))
    return np.array(out).reshape(len(idx), 3).T


def _per_run(red: _Reduced, prob: _Problem, lam, post):
    """Statistics of each run's own fit, with λ / n_runs (the joint fit's penalty per
    unit of data)."""
    free = prob.free
    P, Q = prob.P[np.ix_(free, free)], prob.Q[np.ix_(free, free)]
    n = red.A.shape[0]
    out = []
    for i in range(n):
        th = np.zeros(prob.p)
        th[free] = _solve_normal(red.A[i][np.ix_(free, free)], red.b[i][free], P, Q, lam / n)
        out.append(post(th))
    return np.array(out).reshape(n, 3).T


def _fit(prob: _Problem, lam=None, solver="clarabel", compress="normal", red=None):
    """Reduced normal equations, λ (GCV unless given) and the joint solution θ."""
    red = red if red is not None else _reduce(prob, per_run=prob.p <= 1000)
    free = prob.free
    P, Q = prob.P[np.ix_(free, free)], prob.Q[np.ix_(free, free)]
    if lam is None:
        lam, _ = _gcv(red, free, P, Q, _lam_grid(red, free, P))
    secs = 0.0
    if solver == "clarabel":
        theta, secs = _solve_cvxpy(prob, lam, red, compress)
    elif solver == "numpy":
        theta = np.zeros(prob.p)
        A, b = red.A.sum(0)[np.ix_(free, free)], red.b.sum(0)[free]
        theta[free] = _solve_normal(A, b, P, Q, lam)
    else:
        raise InputError(f"unknown MR-IL solver {solver!r} (use clarabel or numpy)")
    return red, lam, theta, secs


@functools.lru_cache(maxsize=64)
def _butter_lowpass(order: int, wn: float) -> np.ndarray:
    """Second-order sections of a Butterworth low-pass, designed once per cut-off (the
    bootstrap filters hundreds of lines with the same one); callers take a copy."""
    from scipy.signal import butter

    return butter(order, wn, output="sos")


def lowpass(values, dx, cutoff_wavelength_m, order=4):
    """Zero-phase Butterworth low-pass in space (Table 3's filter), zero-padded ends.

    Parameters
    ----------
    values : ndarray (n,)
        A line sampled every ``dx`` m.
    cutoff_wavelength_m : float
        Wavelengths shorter than this are removed, m.
    """
    from scipy.signal import sosfiltfilt

    nyq_wavelength = 2 * dx
    if cutoff_wavelength_m <= nyq_wavelength:
        return np.asarray(values, float)
    sos = _butter_lowpass(order, nyq_wavelength / cutoff_wavelength_m).copy()
    pad = len(values)
    z = np.concatenate([np.zeros(pad), values, np.zeros(pad)])
    return sosfiltfilt(sos, z)[pad:-pad]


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


# --------------------------------------------------------------------------------------
# Common-mode error of an analysis model without the carriage body (the half-car)


@dataclass(frozen=True)
class CommonMode:
    """Identified common-mode error of a bogie's APs, ``ε(t) ≈ a s(t) + b τ ṡ(t)``.

    Attributes
    ----------
    a, b : float
        Coefficients (dimensionless) of the bogie's mean AP ``s(t) = (r_A(t) + r_B(t))/2``
        and of its rate scaled by ``τ = d / v̄`` (s).
    tau_s : float
        The time scale τ, s.
    explained : float
        Fraction of the off-bridge variance of ``r_A(x) − r_B(x)`` (nuisance removed)
        that ε explains.
    n_samples : int
        Off-bridge samples used.
    """

    a: float
    b: float
    tau_s: float
    explained: float
    n_samples: int


def _offbridge_cross(run: RunProfile, a: int, b: int, d: float, dx: float, L: float):
    """Positions off the bridge, both sides, where both axles have data, and the times
    at which axle A and axle B pass them."""
    x0 = max(run.x[a].min(), run.x[b].min())
    x1 = min(run.x[a].max(), run.x[b].max())
    xs = np.arange(np.ceil(x0 / dx) * dx, x1, dx)
    xs = xs[(xs < -d - 1.0) | (xs > L + 1.0)]
    return xs, np.interp(xs, run.x[a], run.t), np.interp(xs, run.x[b], run.t)


def common_mode(
    profiles: BatchProfiles,
    bridge_length_m: float,
    bogie: int = 1,
    dx: float = DX_TARGET_M,
    degree: int = NUISANCE_DEGREE,
) -> CommonMode:
    """Identify the error common to both axles of a bogie in time, off the bridge.

    A half-car analysis of a bogie of a carriage leaves out the force of the carriage
    body through the secondary suspension. That force acts at the bogie centre with no
    moment, so it only enters the bounce equation: both axles' APs carry the same error
    ``ε(t) = H_p[F_s(t)/2]`` in time (the pitch-derived difference is exact). With the
    secondary suspension ``F_s = k_s (z_b − z_v) + c_s (ż_b − ż_v)`` and the bogie
    following the track (``z_b ≈ s``, the bogie's mean AP), ε holds ``−(k_s s + c_s ṡ)
    / (2 k_p)``: a part of the track's own signal, profile included, which the two
    axles see at different times, so it no longer cancels in the profile-free
    difference ``r_A(x) − r_B(x)``. Off the bridge that difference is ε(t_A) − ε(t_B)
    alone (the profile cancels, no deflection), which identifies ``a`` and ``b`` of
    ``ε ≈ a s + b τ ṡ`` by least squares over all runs (each run's quadratic in x, the
    drift left by the detrending, as nuisance), without the body's properties. The
    body's own slow motion (``z_v``, ≈ 1 Hz) is left as noise.
    """
    L = float(bridge_length_m)
    a_ix, b_ix = 2 * (bogie - 1), 2 * (bogie - 1) + 1
    d = axle_spacing(profiles.runs[0], bogie)
    tau = d / float(np.mean([r.speed_mps for r in profiles.runs]))
    rows_u, rows_y = [], []
    for run in profiles.runs:
        xs, ta, tb = _offbridge_cross(run, a_ix, b_ix, d, dx, L)
        if len(xs) < 50:
            continue
        s = 0.5 * (run.ap_time[a_ix] + run.ap_time[b_ix])
        sd = np.gradient(s, run.t) * tau
        y = np.interp(xs, run.x[a_ix], run.ap_time[a_ix]) - np.interp(
            xs, run.x[b_ix], run.ap_time[b_ix]
        )
        U = np.column_stack([np.interp(ta, run.t, f) - np.interp(tb, run.t, f) for f in (s, sd)])
        # Each side of the bridge its own nuisance (the drift differs after the bridge).
        for side in (xs < 0, xs > L):
            if side.sum() < 50:
                continue
            N = _nuisance(xs[side], L, degree)
            Qn, _ = np.linalg.qr(N)
            rows_u.append(U[side] - Qn @ (Qn.T @ U[side]))
            rows_y.append(y[side] - Qn @ (Qn.T @ y[side]))
    if not rows_u:
        raise InputError("too little off-bridge track to identify the half-car's common mode")
    U, y = np.vstack(rows_u), np.concatenate(rows_y)
    coef, *_ = np.linalg.lstsq(U, y, rcond=None)
    res = y - U @ coef
    explained = 1.0 - float(res @ res) / max(float(y @ y), 1e-300)
    return CommonMode(float(coef[0]), float(coef[1]), tau, explained, len(y))


def remove_common_mode(profiles: BatchProfiles, cm: CommonMode, bogie: int = 1) -> BatchProfiles:
    """The APs with ``ε = a s + b τ ṡ`` (:func:`common_mode`) removed from both axles of
    the bogie, in time; the other axles and the grid APs are left as they are."""
    from dataclasses import replace

    a_ix, b_ix = 2 * (bogie - 1), 2 * (bogie - 1) + 1
    runs = []
    for run in profiles.runs:
        s = 0.5 * (run.ap_time[a_ix] + run.ap_time[b_ix])
        eps = cm.a * s + cm.b * cm.tau_s * np.gradient(s, run.t)
        ap = run.ap_time.copy()
        ap[a_ix] -= eps
        ap[b_ix] -= eps
        runs.append(replace(run, ap_time=ap))
    return BatchProfiles(profiles.grid, tuple(runs), profiles.analysis)


def remove_run_common_mode(profiles: BatchProfiles, bogie: int = 1) -> BatchProfiles:
    """Each run's common-mode misfit to the batch-mean AP removed from both axles, in time.

    ``m(t) = ½ Σ_h [r_h(t) − r̄_h(x_h(t))]`` (r̄_h: batch mean of axle h in position) holds
    the run's own common-mode error ε(t) less its batch mean, on the bridge too when the
    analysis gives every run the same axle loads (site-mean masses: the deflections then
    differ between runs only by the actual loads' spread, which this also removes). What is
    left is the batch mean of ε in position, which the runs' spread of speeds only partly
    averages out. The pitch-derived difference of the two axles is unchanged.
    """
    from dataclasses import replace

    a_ix, b_ix = 2 * (bogie - 1), 2 * (bogie - 1) + 1
    mean = profiles.mean
    runs = []
    for run in profiles.runs:
        m = 0.5 * sum(
            run.ap_time[h] - np.interp(run.x[h], profiles.grid, mean[h]) for h in (a_ix, b_ix)
        )
        m = np.where(np.isfinite(m), m, 0.0)
        ap = run.ap_time.copy()
        ap[a_ix] -= m
        ap[b_ix] -= m
        runs.append(replace(run, ap_time=ap))
    return BatchProfiles(profiles.grid, tuple(runs), profiles.analysis)


# --------------------------------------------------------------------------------------
# Eq 18 (derived) and the paper's Matrix Method on its own


def eq18_normal_equations(y, w_a, w_b, c: int) -> tuple[np.ndarray, np.ndarray]:
    """The normal equations ``[A]{J⁰} = {b}`` of Eq 17 (Eq 18, missing from the paper).

    With ``e_k = y_k − W_A² J_k + W_B² J_{k−c}`` over the K scans k = 0 … K−1 during which
    an axle is on the bridge (``J_k = 0`` outside 0 … K−c−1), ``∂E/∂J_j = 0`` gives
    ``W_A² e_j − W_B² e_{j+c} = 0``, i.e. for j = 0 … K−c−1::

        (W_A⁴ + W_B⁴) J_j − W_A² W_B² (J_{j−c} + J_{j+c}) = W_A² y_j − W_B² y_{j+c}

    (terms with an index outside 0 … K−c−1 dropped). Several runs: sum their A and b.

    Parameters
    ----------
    y : ndarray (n_runs, K) or (K,)
        ``W_A δ_A − W_B δ_B`` per scan (left of Eq 16), N m.
    w_a, w_b : float or ndarray (n_runs,)
        Axle weights, N.
    c : int
        Scans per axle spacing.

    Returns
    -------
    A : ndarray (K−c, K−c), b : ndarray (K−c,)
    """
    y = np.atleast_2d(np.asarray(y, dtype=float))
    n_runs, K = y.shape
    n = K - c
    if n < 1:
        raise InputError("Eq 18 needs more scans than the axle spacing")
    wa = np.broadcast_to(np.asarray(w_a, float), (n_runs,))
    wb = np.broadcast_to(np.asarray(w_b, float), (n_runs,))
    A = np.zeros((n, n))
    b = np.zeros(n)
    j = np.arange(n)
    for r in range(n_runs):
        A[j, j] += wa[r] ** 4 + wb[r] ** 4
        if c < n:
            A[j[c:], j[c:] - c] -= wa[r] ** 2 * wb[r] ** 2
            A[j[:-c], j[:-c] + c] -= wa[r] ** 2 * wb[r] ** 2
        b += wa[r] ** 2 * y[r, :n] - wb[r] ** 2 * y[r, c : c + n]
    return A, b


def matrix_method(
    refs: tuple[MovingReference, ...],
    bridge_length_m: float,
    lam: float | None = 0.0,
    nuisance_degree: int = -1,
    solver: str = "clarabel",
    compress: str = "none",
) -> tuple[np.ndarray, np.ndarray, float]:
    """J⁰ alone by the paper's Matrix Method (Eq 17), jointly over ``refs``.

    Returns the positions (m), J⁰ (m/N) on 0 … L, and λ (GCV when ``lam`` is None).
    With ``lam=0`` and no nuisance it is the solution of :func:`eq18_normal_equations`.
    """
    L = float(bridge_length_m)
    wbar = float(np.mean([0.5 * (r.w_a + r.w_b) for r in refs]))
    prob, kj, _ = _build_raw(refs, L, wbar, 1.0, split=False, degree=nuisance_degree)
    _, lam, th, _ = _fit(prob, lam, solver, compress)
    return kj * refs[0].h, th[: len(kj)] / wbar, lam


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
    lam = dict(lam or {})
    analysis = getattr(profiles, "analysis", "carriage")
    cm = None
    if body_correction == "run_misfit":
        profiles = remove_run_common_mode(profiles, bogie)
    elif body_correction in (True, "quasi_static"):
        cm = common_mode(profiles, L, bogie)
        profiles = remove_common_mode(profiles, cm, bogie)
    elif body_correction is not False:
        raise InputError(f"unknown body correction {body_correction!r}")
    refs = moving_reference(profiles, L, bogie, margin_m)
    h = refs[0].h
    d = refs[0].spacing_m
    wbar = float(np.mean([0.5 * (r.w_a + r.w_b) for r in refs]))
    unit = 1e-3  # m: APs and deflections are of this order
    scale_j = unit / wbar  # J (m/N) = θ × scale_j
    n_runs = len(refs)
    boot = n_boot and n_runs >= MIN_BOOT_RUNS
    idx = _boot_indices(n_runs, n_boot, seed) if boot else np.zeros((0, n_runs), int)
    lines, lams, secs = {}, {}, {}

    def filt(v):
        return lowpass(v, h, lowpass_wavelength_m) if lowpass_wavelength_m else v

    # The best-estimate lines read their mid-span value on the low-passed line: a static
    # deflection line of a span holds no wavelength shorter than about L/2, and what is
    # shorter (the bridge's own vibration at v/f₁, noise) moves a single ordinate by
    # several per cent from run to run and state to state.
    mid_cut = MID_LOWPASS_FRACTION * L if smooth_mid else None

    def stats(xk, values, x_mid):
        mid = np.interp(x_mid, xk, lowpass(values, h, mid_cut) if mid_cut else values)
        return float(mid), float(np.trapezoid(values, xk))

    # Raw route, joint fit: J⁰ = bridge part + compliance.
    prob, kj, B = _build_raw(refs, L, wbar, unit)
    xj = kj * h
    nb = B.shape[1]

    def post_raw(th):
        return (*stats(xj, filt(B @ th[:nb] * scale_j), L / 2), th[nb] * scale_j)

    red, lams["raw"], th, secs["raw"] = _fit(prob, lam.get("raw"), solver, compress)
    j0_bridge = B @ th[:nb] * scale_j
    comp = float(th[nb] * scale_j)
    j0 = j0_bridge + comp
    bm, ba, bc = _boot_joint(red, prob, lams["raw"], idx, post_raw)
    rm, ra, rc = _per_run(red, prob, lams["raw"], post_raw)
    mid, area, _ = post_raw(th)
    lines["bridge"] = Line(xj, filt(j0_bridge), mid, area, bm, ba, rm, ra, comp, bc, rc)

    # Raw route per run (the paper's per-vehicle MR-ILs): J⁰ free on the bridge.
    probf, _, _ = _build_raw(refs, L, wbar, unit, split=False)
    redf = _reduce(probf)
    nj = len(kj)
    j0_runs, lam_runs = [], []
    for i in range(n_runs):
        sub = _Problem((probf.runs[i],), probf.P, probf.Q, probf.zero)
        red_i = _Reduced(
            redf.A[i : i + 1],
            redf.b[i : i + 1],
            redf.yy[i : i + 1],
            redf.n[i : i + 1],
            redf.q[i : i + 1],
        )
        _, lr, thr, _ = _fit(sub, lam.get("raw_runs"), "numpy", red=red_i)
        j0_runs.append(thr[:nj] * scale_j)
        lam_runs.append(lr)
    j0_runs = np.array(j0_runs)
    lams["raw_runs"] = lam_runs
    mids = np.array([np.interp(L / 2, xj, filt(j)) for j in j0_runs])
    areas_mean = float(np.trapezoid(filt(j0_runs.mean(0)), xj))
    pb_mid = np.array([mids[s].mean() for s in idx])
    pb_area = np.array([np.trapezoid(filt(j0_runs[s].mean(0)), xj) for s in idx])
    run_areas = np.array([np.trapezoid(filt(j), xj) for j in j0_runs])
    lines["paper"] = Line(
        xj,
        filt(j0_runs.mean(0)),
        float(mids.mean()),
        areas_mean,
        pb_mid,
        pb_area,
        mids,
        run_areas,
    )

    cross_x = cross_v = None
    groups = [(bogie, refs)] + _other_bogies(profiles, L, bogie, margin_m, cross_bogies)
    # One track compliance for the batch (every bogie's off-bridge rows), m/N; the
    # loads' dynamic parts are used only where it is physical and explains the axles'
    # difference off the bridge (MIN_COMPLIANCE_R2: an analysis model without the carriage
    # body does not, nor does sensor noise that swamps the difference).
    if "track_compliance" in lam:  # given with λ: a line redone at other properties
        c_track, r2_track = lam["track_compliance"], lam.get("track_compliance_r2", np.nan)
        use_dyn = dynamic_loads and bool(lam.get("dynamic_loads", 0.0))
    else:
        c_track, r2_track = track_compliance(offbridge_references(profiles, L), L)
        use_dyn = dynamic_loads and c_track > 0 and r2_track >= MIN_COMPLIANCE_R2
    lams["track_compliance"], lams["track_compliance_r2"] = c_track, r2_track
    lams["dynamic_loads"] = float(use_dyn)
    cross_compliance = c_track if use_dyn else None
    # No cross line where the axles are never both near the deck (d ≥ L + 2 margins):
    # the route rule then falls back to the weights route.
    has_cross = _cross_knots(h, d, L) is not None
    for route in ("cross", "cross-gls"):
        if route not in routes or not has_cross:
            continue
        if route == "cross-gls":
            # Each bogie's rows whitened by its own off-bridge error spectrum; without
            # enough off-bridge track for it the GLS line is left out (the route rule then
            # keeps ordinary least squares).
            runs_c, eig = [], []
            try:
                for bg, group in groups:
                    spec = offbridge_spectrum(profiles, bg, h)
                    pg, kg, eg = _build_cross(
                        group,
                        L,
                        wbar,
                        unit,
                        j0,
                        kj,
                        spectrum=spec,
                        compliance=cross_compliance,
                        dynamic_j0=dynamic_j0,
                    )
                    runs_c += list(pg.runs)
                    eig += eg
            except InputError:
                continue
            probc = _Problem(tuple(runs_c), pg.P, pg.Q, pg.zero)
            sigma2, probc, _, lam_c = _gls_cross(probc, eig, lam.get(route))
            lam = lam | {route: lam_c}
            lams["cross_sigma2"] = sigma2 * unit**2
        else:
            refs_c = tuple(r for _, group in groups for r in group)
            probc, kg = _build_cross(
                refs_c, L, wbar, unit, j0, kj, compliance=cross_compliance, dynamic_j0=dynamic_j0
            )
        xg = kg * h
        x_mid = 0.5 * (L + d)

        def post_cross(th, xg=xg, x_mid=x_mid):
            return (*stats(xg, filt(th * scale_j), x_mid), 0.0)

        redc, lams[route], thc, secs[route] = _fit(probc, lam.get(route), solver, compress)
        # One entry per run (its bogies together) for the bootstrap and per-run fits.
        redc = _merge_runs(redc, n_runs)
        bm, ba, _ = _boot_joint(redc, probc, lams[route], idx, post_cross)
        rm, ra, _ = _per_run(redc, probc, lams[route], post_cross)
        lines[route] = Line(xg, filt(thc * scale_j), *post_cross(thc)[:2], bm, ba, rm, ra)
        if route == "cross" or cross_x is None:
            cross_x, cross_v = xg, thc * scale_j

    if "weights" in routes:
        try:
            probw, _, Bw = _build_weights(refs, L, wbar, unit)
        except InputError:
            probw = None  # no spread of loads (e.g. site means): route unavailable
        if probw is not None:
            nbw = Bw.shape[1]

            def post_w(th):
                return (*stats(xj, filt(Bw @ th[:nbw] * scale_j), L / 2), th[nbw] * scale_j)

            redw, lams["weights"], thw, secs["weights"] = _fit(
                probw, lam.get("weights"), solver, compress
            )
            bm, ba, bc = _boot_joint(redw, probw, lams["weights"], idx, post_w)
            # One run's centred data hold no J⁰ of their own: no per-run statistics.
            mid, area, cw = post_w(thw)
            lines["weights"] = Line(
                xj, filt(Bw @ thw[:nbw] * scale_j), mid, area, bm, ba, offset=cw, boot_offset=bc
            )

    if "profile" in routes:
        probp, _, Bj, (sj, sc, sg, spf) = _build_profile(refs, L, wbar, unit)

        def post_prof(th):
            return (*stats(xj, filt(Bj @ th[sj] * scale_j), L / 2), th[sc][0] * scale_j)

        redp, lams["profile"], thp, secs["profile"] = _fit(
            probp, lam.get("profile"), solver, compress
        )
        # Its normal matrix is large: per-run parts are not kept, so no bootstrap.
        bm = ba = bc = np.zeros(0)
        if redp.A.shape[0] == n_runs:
            bm, ba, bc = _boot_joint(redp, probp, lams["profile"], idx, post_prof)
        mid, area, cp_ = post_prof(thp)
        lines["profile"] = Line(
            xj, filt(Bj @ thp[sj] * scale_j), mid, area, bm, ba, offset=cp_, boot_offset=bc
        )

    speeds = np.array([r.speed_mps for r in refs])
    tx, tap = track_signature(profiles, bogie)
    ratio = cross_error_ratio(refs, L)
    return InfluenceLine(
        track_x=tx,
        track_ap=tap,
        cross_error_ratio=ratio,
        speeds_mps=speeds,
        boot_speed_mps=np.array([speeds[s].mean() for s in idx]),
        x=xj,
        j0_runs=j0_runs,
        j0=j0,
        j0_bridge=j0_bridge,
        compliance_m_per_N=comp,
        lam=lams,
        lines=lines,
        spacing_m=d,
        bridge_length_m=L,
        n_runs=n_runs,
        site_id=site_id,
        solve_seconds=secs,
        cross_x=cross_x,
        cross=cross_v,
        analysis=analysis,
        common_mode=cm,
        complete_model=bool(getattr(profiles, "complete_model", True)),
    )
