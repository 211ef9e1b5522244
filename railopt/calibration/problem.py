"""The fleet self-calibration problem of Section 4, built once from a batch.

Unknowns: per run i the local properties θ_i = (m_v, I_v, v) (carriage body mass, pitch
inertia, speed); every solver works on the scaled z = θ / θ_ref (≈ 1).

Objective (paper Eqs 11-12) on one position grid x_k, common to every run and axle::

    F(θ) = ½ Σ_h Σ_i Σ_k [P⊥(R_ih − R̄_h)]_k² / σ²                 (data, Eq 11)
         + ½ Σ_i [(m_i − m̄)/s_m]² + [(I_i − Ī)/s_I]² + [(v_i − v̂_i)/s_v,i]²   (priors)

with R_ih the AP of run i under axle h on the grid, R̄_h the batch mean (Eq 12) and P⊥ the
projection onto the complement of the polynomials of degree ``degree`` on the grid.

*Drift and offsets.* The AP of double-integrated signals carries a drift that is a
low-order polynomial in time, and each axle's AP an arbitrary offset. Since
x = v (t − t_e) − offset_h is affine in t, a polynomial in time is one in position:
giving every run and axle its own polynomial nuisance term and minimising over it is
exactly the projection P⊥ (and over R̄_h exactly the batch mean). Long wavelengths
that a quadratic over the segment absorbs are outside the 1–25 m band anyway.

*How the AP depends on the unknowns.* For fixed global properties the AP is linear
time-invariant in the signals: ``r_h = base_h + Σ_j Pc_hj u̇_j + Pk_hj u_j``, where
``base`` does not depend on the body masses and (u_j, u̇_j) is the Newmark response of the
body DOF j (m_j ü + c_j u̇ + k_j u = q_j, Appendix A, A9-A16) to the bogie motion already
passed through the wheel's first-order filter (A17-A21; the filters commute). Speed only
maps time to position: R_ih(x_k) = r_h(t_e + (x_k + offset_h) / v).

*Discretisation* (the same for every solver): the signals are inverted at their own rate
for ``base`` (so the AP is the foundation's), then ``base`` and the body forcing are low-
passed (zero phase) and decimated: ``base`` to ``fs_base`` and interpolated by a cubic
B-spline (exact interpolation), the body DOFs integrated by Newmark at ``fs_body`` and
interpolated by a cubic B-spline with the samples as coefficients (their response is
below a few Hz). Both interpolants are C² in the speed.

*Priors.* Site means with relative sd ``mass_prior_sd`` (default 10 %: a passenger
load varies by about that); speed centred on the delay-based speed of :mod:`.speed`
(an independent measurement: GPS can be badly off) with its standard error, floored.
The data term's σ is the RMS misfit per independent grid sample at the reference start
point; so the data weigh as many independent observations as the band holds.

*What Eq 11 cannot see: the batch level.* Eq 11 compares runs with each other. Scaling
every run's speed by one factor stretches every AP alike and leaves Eq 11 unchanged
exactly (the AP in time does not depend on v), so the batch level of the speeds comes
from the delay-based speeds (the geometry L_v). For the masses the data determine the
body modes, i.e. k_s/m_v and k_s L_v²/I_v: a common error of the reference k_s (a few
per cent, as the batch format allows) moves every calibrated m_v and I_v by the same
factor while the ratios between runs stay right (on the project's blind-test batches:
correlation of calibrated with true m_v 0.99, a common bias of +5 to +7 % for k_s 7 % off).
The fit itself leaves the level free (the effective masses that, with the reference
globals, reproduce the body's dynamics: the right ones for the APs);
:func:`railopt.calibration.calibrate` also reports them scaled to the site-mean level
(the best estimate of the physical masses). ``anchor_masses`` instead holds the batch
mean at the site mean inside the fit (a linear equality constraint for the gradient
solvers, a normalisation of every sample for CE); it fits the data worse and is off by
default.
"""

from __future__ import annotations

import functools
import warnings
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.ndimage import spline_filter1d
from scipy.signal import butter

from ..apparent_profile import first_order_filter, measured_states
from ..batch import CARRIAGE, LOCAL_KEYS, Batch
from ..errors import InputError
from ..newmark import sdof_filters
from ..properties import default_properties
from ..zerophase import sosfiltfilt  # scipy's, its initial conditions designed once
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


class CalibrationError(InputError):
    """The batch cannot be calibrated as asked (exit status 2)."""


#: Shortest common off-bridge stretch the calibration accepts, m: the body's bounce and
#: pitch modes (about 1-1.5 Hz) have wavelengths of 20-30 m at service speeds, and the
#: masses are only determined with at least about two of them in the record.
MIN_CALIBRATION_M = 40.0

#: Least RMS of the off-bridge AP at 1-8 m wavelengths for the calibration to have
#: track to work on, m. Measured 190-340 µm on every batch we have (five configurations,
#: the independent samples); 0.0 on the bare beam of Section 5, where the low agreement of
#: the axles (0.73) is then no sign of wrong units.
MIN_TRACK_RMS_M = 10e-6


@dataclass(frozen=True)
class ProblemOptions:
    """Discretisation and prior choices (defaults hold for 10-40 m/s and 0.1-2 kHz data).

    Attributes
    ----------
    min_wavelength_m : float
        Shortest wavelength kept in the objective, m; sets the low-pass cut-off
        ``v_min / min_wavelength_m``.
    base_oversampling, body_rate_hz : float
        ``fs_base = base_oversampling × cut-off``; body DOFs integrated at ``body_rate_hz``.
    dx_m : float or None
        Grid spacing (default: a quarter of the shortest wavelength).
    degree : int
        Degree of the per-run-per-axle polynomial nuisance (drift + offset).
    t_skip_s, margin_m : float
        Skip the first ``t_skip_s`` (filter edge) and the last ``margin_m`` before the
        bridge (where zero-phase filtering would spread the bridge into the segment).
    mass_prior_sd : float
        Relative sd of the site-mean prior on m_v and I_v.
    speed_prior_sd_min : float
        Floor of the relative sd of the speed prior.
    speed_bound : float
        Relative bound of the speed around its prior centre (the solvers' box).
    anchor_masses : bool
        Hold the batch mean of each mass unknown at its site mean (see module doc).
    """

    min_wavelength_m: float = 2.0
    base_oversampling: float = 5.0
    body_rate_hz: float = 50.0
    dx_m: float | None = None
    degree: int = 2
    t_skip_s: float = 0.5
    margin_m: float = 3.0
    mass_prior_sd: float = 0.10
    speed_prior_sd_min: float = 0.002
    speed_bound: float = 0.01
    anchor_masses: bool = False


@dataclass(frozen=True, eq=False)
class CalibrationProblem:
    """Everything the solvers need; arrays stacked over runs (padded to equal length).

    Shapes: n runs, A axles, J body DOFs, K grid points, N base samples, Nb body samples.

    Attributes
    ----------
    files : tuple of str
    analysis : str
    local_keys : tuple of str
        Names of the mass unknowns (``("m_v", "I_v")``, or ``()`` for the half-car).
    grid : ndarray (K,)  positions, m (relative to the bridge start, negative)
    offsets : ndarray (A,)  axle offsets behind axle 1, m
    t_entry : ndarray (n,)  bridge entry times, s
    base_coef : ndarray (n, A, N)  cubic B-spline coefficients of ``base`` at ``dt_base``
    dt_base, dt_body : float
    body_force : ndarray (n, J, Nb)  forcing of each body DOF (filtered), N
    body_c, body_k : ndarray (J,)
    Pc, Pk : ndarray (A, J)  body velocity / displacement → AP
    Q : ndarray (K, degree+1)  orthonormal polynomial basis on the grid
    theta_ref : ndarray (n, 3)  scaling: site means and the speed prior centre
    prior_mean, prior_sd : ndarray (n, 3)
    lower, upper : ndarray (n, 3)  box for the solvers (physical units)
    sigma : float  data noise scale, m
    gps, delay_speed, delay_sd : ndarray (n,)
        m/s; on runs without a trusted alignment (``info["delay_failed"]``) the GPS
        reading and 5 % of it.
    """

    files: tuple[str, ...]
    analysis: str
    local_keys: tuple[str, ...]
    grid: np.ndarray
    offsets: np.ndarray
    t_entry: np.ndarray
    base_coef: np.ndarray
    dt_base: float
    body_force: np.ndarray
    dt_body: float
    body_c: np.ndarray
    body_k: np.ndarray
    Pc: np.ndarray
    Pk: np.ndarray
    Q: np.ndarray
    theta_ref: np.ndarray
    prior_mean: np.ndarray
    prior_sd: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    sigma: float
    gps: np.ndarray
    delay_speed: np.ndarray
    delay_sd: np.ndarray
    options: ProblemOptions = field(default_factory=ProblemOptions)
    info: dict = field(default_factory=dict)

    # ------------------------------------------------------------------ sizes
    @property
    def n_runs(self) -> int:
        return len(self.files)

    @property
    def n_mass(self) -> int:
        return len(self.local_keys)

    @property
    def free(self) -> np.ndarray:
        """Boolean (3,): which of (m, I, v) are unknowns (the half-car has only v)."""
        return np.array([self.n_mass > 0, self.n_mass > 1, True])

    @property
    def n_axles(self) -> int:
        return len(self.offsets)

    # ------------------------------------------------------------------ model
    def body_states(self, masses):
        """Newmark response of the body DOFs for trial masses.

        Parameters
        ----------
        masses : ndarray (P, n, J)

        Returns
        -------
        u, v : ndarray (P, n, J, Nb)
        """
        masses = np.asarray(masses, float)
        f = self.body_force
        P, n, J = masses.shape
        Nb = f.shape[-1]
        den, nu, nv, _ = sdof_filters(masses, self.body_c, self.body_k, self.dt_body)
        a0, a1, a2 = (den[..., i] for i in range(3))
        u = np.zeros((P, n, J, Nb))
        v = np.zeros((P, n, J, Nb))
        # A direct second-order recursion, vectorised over population, runs and DOFs.
        fu = nu[0] * f[:, :, 2:] + nu[1] * f[:, :, 1:-1] + nu[2] * f[:, :, :-2]
        fv = nv[0] * f[:, :, 2:] + nv[1] * f[:, :, 1:-1] + nv[2] * f[:, :, :-2]
        inv = 1.0 / a0
        u[..., 1] = nu[0] * f[:, :, 1] * inv + nu[1] * f[:, :, 0] * inv
        v[..., 1] = nv[0] * f[:, :, 1] * inv + nv[1] * f[:, :, 0] * inv
        u[..., 0] = nu[0] * f[:, :, 0] * inv
        v[..., 0] = nv[0] * f[:, :, 0] * inv
        u[..., 1] -= a1 * inv * u[..., 0]
        v[..., 1] -= a1 * inv * v[..., 0]
        for k in range(2, Nb):
            u[..., k] = (fu[..., k - 2] - a1 * u[..., k - 1] - a2 * u[..., k - 2]) * inv
            v[..., k] = (fv[..., k - 2] - a1 * v[..., k - 1] - a2 * v[..., k - 2]) * inv
        return u, v

    def sample_times(self, speeds):
        """Times at which each axle is at each grid position, s: (P, n, A, K)."""
        speeds = np.asarray(speeds, float)
        return (
            self.t_entry[None, :, None, None]
            + (self.grid[None, None, None, :] + self.offsets[None, None, :, None])
            / speeds[:, :, None, None]
        )

    def grid_aps(self, theta, derivatives: bool = False):
        """APs of every run and axle on the grid for trial properties.

        Parameters
        ----------
        theta : ndarray (P, n, 3) or (n, 3)
            (m_v, I_v, v) per run, physical units.
        derivatives : bool
            Also return dR/dθ (P, n, 3, A, K).

        Returns
        -------
        R : ndarray (P, n, A, K) (or (n, A, K)), m
        """
        theta = np.asarray(theta, float)
        single = theta.ndim == 2
        if single:
            theta = theta[None]
        P, n, _ = theta.shape
        tau = self.sample_times(theta[..., 2])  # (P, n, A, K)
        # base: uniform cubic B-spline
        s = tau / self.dt_base
        i0 = np.floor(s).astype(int)
        fr = s - i0
        w, dw = _cubic_weights(fr)
        idx_run = np.arange(n)[None, :, None, None]
        idx_ax = np.arange(self.n_axles)[None, None, :, None]
        R = np.zeros((P, n, self.n_axles, len(self.grid)))
        dR_dtau = np.zeros_like(R)
        for j in range(4):
            c = self.base_coef[idx_run, idx_ax, i0 + j - 1]
            R += w[j] * c
            if derivatives:
                dR_dtau += dw[j] * c / self.dt_base
        J = len(self.body_c)
        dR = np.zeros((P, n, 3) + R.shape[2:]) if derivatives else None
        if J:
            masses = theta[..., :J]
            u, v = self.body_states(masses)
            b = np.einsum("hj,pnjk->pnhk", self.Pc, v) + np.einsum("hj,pnjk->pnhk", self.Pk, u)
            # body part: cubic B-spline with the samples as coefficients (a quasi-
            # interpolant: smooth in the speed; its mild smoothing is in time, the same
            # for every run, and < 0.3 % below 1.5 Hz at 50 Hz)
            sb = tau / self.dt_body
            k0 = np.floor(sb).astype(int)
            wb, dwb = _cubic_weights(sb - k0)
            pidx = np.arange(P)[:, None, None, None]
            taps = [b[pidx, idx_run, idx_ax, k0 + t - 1] for t in range(4)]
            R += sum(wb[t] * taps[t] for t in range(4))
            if derivatives:
                dR_dtau += sum(dwb[t] * taps[t] for t in range(4)) / self.dt_body
                # d/dm of the Newmark response: -(∂den/∂m)/den applied to the response.
                for jj in range(J):
                    du, dv = self._mass_derivative(masses, u, v, jj)
                    db = self.Pc[None, None, :, jj, None] * dv[:, :, None, :] + (
                        self.Pk[None, None, :, jj, None] * du[:, :, None, :]
                    )
                    dR[:, :, jj] = sum(
                        wb[t] * db[pidx, idx_run, idx_ax, k0 + t - 1] for t in range(4)
                    )
        if derivatives:
            dtau_dv = -(tau - self.t_entry[None, :, None, None]) / theta[..., 2][..., None, None]
            dR[:, :, 2] = dR_dtau * dtau_dv
        if single:
            return (R[0], dR[0]) if derivatives else R[0]
        return (R, dR) if derivatives else R

    def _mass_derivative(self, masses, u, v, j):
        """d(u_j, v_j)/dm_j: the response filtered by −[1, −2, 1] / den (Newmark)."""
        from scipy.signal import lfilter

        P, n, _ = masses.shape
        du = np.zeros(u.shape[:2] + u.shape[-1:])
        dv = np.zeros_like(du)
        for p in range(P):
            for i in range(n):
                den = sdof_filters(masses[p, i, j], self.body_c[j], self.body_k[j], self.dt_body)[0]
                du[p, i] = -lfilter([1.0, -2.0, 1.0], den, u[p, i, j])
                dv[p, i] = -lfilter([1.0, -2.0, 1.0], den, v[p, i, j])
        return du, dv

    def project(self, y):
        """P⊥ along the last axis (removes the nuisance polynomials)."""
        return y - (y @ self.Q) @ self.Q.T

    # ------------------------------------------------------------------ objective
    def data_misfit(self, R):
        """Eq 11 after projection, divided by σ² (not halved): (P,) or scalar."""
        E = self.project(R - R.mean(axis=-3, keepdims=True))
        return np.sum(E**2, axis=(-3, -2, -1)) / self.sigma**2

    def prior_misfit(self, theta):
        """Σ ((θ − prior) / sd)² over the free unknowns: (P,) or scalar."""
        z = (np.asarray(theta) - self.prior_mean) / self.prior_sd
        return np.sum((z**2)[..., self.free], axis=(-2, -1))

    def objective(self, theta, chunk: int = 0):
        """F(θ) = ½ (data + prior); θ (P, n, 3) → (P,), or (n, 3) → float."""
        theta = np.asarray(theta, float)
        if theta.ndim == 2:
            return float(self.objective(theta[None], chunk)[0])
        P = len(theta)
        chunk = chunk or max(1, int(2e7 // (theta.shape[1] * self.n_axles * len(self.grid))))
        out = np.empty(P)
        for s in range(0, P, chunk):
            th = theta[s : s + chunk]
            out[s : s + chunk] = 0.5 * (self.data_misfit(self.grid_aps(th)) + self.prior_misfit(th))
        return out

    def residuals(self, theta, jacobian: bool = False):
        """Residual vector whose half squared norm is F (data then priors).

        With ``jacobian`` also returns dr/dθ (dense, columns ordered like θ[:, free]
        flattened run by run).
        """
        theta = np.asarray(theta, float)
        free = self.free
        if jacobian:
            R, dR = self.grid_aps(theta, derivatives=True)
        else:
            R = self.grid_aps(theta)
        n = self.n_runs
        E = self.project(R - R.mean(axis=0)) / self.sigma
        zp = ((theta - self.prior_mean) / self.prior_sd)[:, free]
        r = np.concatenate([E.ravel(), zp.ravel()])
        if not jacobian:
            return r
        nf = int(free.sum())
        G = self.project(dR[:, free]) / self.sigma  # (n, nf, A, K)
        m = G.shape[-2] * G.shape[-1]
        Jd = np.zeros((n, m, n, nf))
        Gf = G.reshape(n, nf, m)
        for i in range(n):
            Jd[i, :, i, :] += Gf[i].T
        Jd -= Gf.transpose(2, 0, 1)[None] / n
        Jp = np.zeros((n, nf, n, nf))
        sd = self.prior_sd[:, free]
        for i in range(n):
            Jp[i, :, i, :] = np.diag(1.0 / sd[i])
        Jmat = np.concatenate([Jd.reshape(n * m, n * nf), Jp.reshape(n * nf, n * nf)])
        return r, Jmat

    def fisher(self, theta):
        """Gauss-Newton information of the data alone and with the priors, per run.

        Returns
        -------
        dict with ``data_info`` (n, 3) (diagonal information of the data term about each
        unknown, its own run's block, 1/unit²), ``posterior_sd`` (n, 3) (from the full
        GN Hessian with priors), ``prior_sd`` (n, 3), ``data_share`` (n, 3): 1 − (posterior
        variance / prior variance), the fraction of what is known that the data brought.
        """
        theta = np.asarray(theta, float)
        free = self.free
        _, J = self.residuals(theta, jacobian=True)
        n, nf = self.n_runs, int(free.sum())
        m = len(J) - n * nf
        Jd = J[:m]
        data_diag = np.einsum("ij,ij->j", Jd, Jd).reshape(n, nf)
        # covariance in the anchored subspace (scaled: columns × θ_ref)
        sc = self.theta_ref[:, free].ravel()
        Jz = J * sc[None, :]
        T = self.reduction()
        Hr = T.T @ (Jz.T @ Jz) @ T
        cov_z = T @ np.linalg.pinv(Hr) @ T.T
        post_sd = (np.sqrt(np.clip(np.diag(cov_z), 0, None)) * sc).reshape(n, nf)
        out_info = np.full((n, 3), np.nan)
        out_sd = np.full((n, 3), np.nan)
        out_info[:, free] = data_diag
        out_sd[:, free] = post_sd
        share = 1 - (out_sd / self.prior_sd) ** 2
        return {
            "data_info": out_info,
            "posterior_sd": out_sd,
            "prior_sd": self.prior_sd.copy(),
            "data_share": share,
        }

    # ------------------------------------------------------------------ anchoring
    @property
    def n_anchor(self) -> int:
        return self.n_mass if self.options.anchor_masses else 0

    def reduction(self):
        """Null-space basis T (n·nf, n·nf − n_anchor) of the anchoring constraints.

        Flattened scaled free unknowns (run-major) are ``z = 1 + T η`` for any η: the
        mean over runs of each scaled mass is 1 (the site mean).
        """
        from scipy.linalg import null_space

        n, nf = self.n_runs, int(self.free.sum())
        if not self.n_anchor:
            return np.eye(n * nf)
        Cn = np.zeros((self.n_anchor, n * nf))
        for j in range(self.n_anchor):
            Cn[j, j::nf] = 1.0 / n
        return null_space(Cn)

    def anchor(self, theta):
        """Scale each mass unknown so its batch mean is the site mean; (..., n, 3)."""
        theta = np.array(theta, float, copy=True)
        for j in range(self.n_mass):
            ref = self.theta_ref[:, j]
            ratio = (theta[..., j] / ref).mean(axis=-1, keepdims=True)
            theta[..., j] = theta[..., j] / ratio
        return theta

    # ------------------------------------------------------------------ helpers
    def start(self) -> np.ndarray:
        """The prior centre (site means, delay-based speeds): (n, 3)."""
        return self.prior_mean.copy()

    def anchored_if_asked(self, theta):
        """:meth:`anchor` when ``options.anchor_masses``, else ``theta`` unchanged."""
        return self.anchor(theta) if self.n_anchor else np.asarray(theta, float)

    def to_z(self, theta):
        return np.asarray(theta) / self.theta_ref

    def from_z(self, z):
        return np.asarray(z) * self.theta_ref


def _cubic_weights(t):
    """Uniform cubic B-spline weights of the taps −1, 0, 1, 2 and their derivatives."""
    t2, t3 = t * t, t * t * t
    w = (
        (1 - t) ** 3 / 6,
        (3 * t3 - 6 * t2 + 4) / 6,
        (-3 * t3 + 3 * t2 + 3 * t + 1) / 6,
        t3 / 6,
    )
    dw = (-((1 - t) ** 2) / 2, (3 * t2 - 4 * t) / 2, (-3 * t2 + 2 * t + 1) / 2, t2 / 2)
    return w, dw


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
    bad = corr < MIN_CORRELATION  # the runs on their GPS reading
    v_prior = dspeed if speeds_prior is None else np.asarray(speeds_prior)
    v_sd = np.maximum(dsd, opt.speed_prior_sd_min * v_prior)
    bound = np.maximum(opt.speed_bound, 3 * v_sd / v_prior)
    v_lo, v_hi = v_prior * (1 - bound), v_prior * (1 + bound)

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
    # the grid must stay inside every run's samples at every allowed speed
    tmax = np.max(t_entry + (grid[-1] + offsets[-1]) / v_lo)
    body_short = len(body_c) and tmax / dt_body + 3 > body_force.shape[-1]
    if tmax / dt_base + 3 > N or body_short:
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
    # σ: RMS misfit per grid point at the start point, inflated so that the K correlated
    # grid points of an axle count as the L / (λ_min / 2) independent samples they hold.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        raw = float(prob.data_misfit(prob.grid_aps(prob.start())))
    per_point = raw / (n * len(offsets) * len(grid))
    independence = min(2 * dx / opt.min_wavelength_m, 1.0)
    sigma = float(np.sqrt(per_point / independence)) if per_point > 0 else 1e-9
    return replace(prob, sigma=sigma, info=prob.info | {"sigma_start_m": np.sqrt(per_point)})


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
