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

from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError
from ..newmark import lfilter_rows, sdof_filters


class CalibrationError(InputError):
    """The batch cannot be calibrated as asked (exit status 2)."""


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
        den, nu, nv, _ = sdof_filters(
            np.asarray(masses, float), self.body_c, self.body_k, self.dt_body
        )
        # Every run, DOF and trial its own denominator: one banded solve for them all.
        u, v = lfilter_rows(np.array([nu, nv]), den, self.body_force)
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
        den = sdof_filters(masses[..., j], self.body_c[j], self.body_k[j], self.dt_body)[0]
        du, dv = lfilter_rows([-1.0, 2.0, -1.0], den[None], np.stack([u[:, :, j], v[:, :, j]]))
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
