"""The calibration as a Newmark-constrained NLP in CasADi (multiple shooting), by IPOPT.

*Transcription* (multiple shooting, as rockit names it; the condensed problem of
:mod:`.condensed` is single shooting): the body states (displacement and velocity of
each body DOF) are decision variables at the shooting nodes, every ``segment``-th body
sample (:data:`SEGMENT_SAMPLES`). Inside a segment the Newmark steps (average
acceleration, the equation of motion m ü + c u̇ + k u = q at every sample, Appendix
A9-A16) are composed symbolically from the node's state (``Function.mapaccum``); the
continuity of the states at every node is the constraint. Shared by all runs: the mean
profile R̄_h on the grid; per run i: the scaled local properties z = θ/θ_ref and the
node states. The residuals go straight into the objective ``½ Σ e² + priors`` instead
of being variables and constraints, and the nuisance polynomials are eliminated:
``e = P⊥(R_ih − R̄_h)/σ`` (run 0 unprojected: its nuisances are the gauge), exactly
the projected Eq 11 of :mod:`.problem` once minimised over R̄, the objective of every
other solver. ``segment=1`` (every sample a node, the collocation-like transcription)
is the same NLP, but its build grows steeply as the segments shorten (5-run test batch:
2.4 s at 37 samples, 10 s at 7, 92 s at 2).

The AP on the grid is the problem's own cubic B-spline interpolation, written exactly:
the weight of a sample is the cardinal cubic B-spline B(s − tap) of the fractional
sample position ``s = (t_e + (x_k + offset_h)/v)/Δt`` (:func:`_spline`).

*Structure.* Every run is one block with the same layout, coupled to the others only
through R̄. The block is one SX template (``Function``); its exact sparse constraint
Jacobian, gradient and Lagrangian Hessian are generated once from it symbolically and
evaluated over the runs by ``Function.map``; the global sparse Jacobian and (upper)
Hessian are assembled from the mapped nonzeros by one fixed permutation / summation
matrix. For one template to serve every run, the runs' body samples are aligned: each
run's record is preceded by zero-force samples (from rest it stays at rest, exactly) so
that its taps fall near the other runs', and a grid point's B-spline runs over the
union of the runs' tap windows (:func:`aligned_windows`; the taps outside a run's own
window weigh zero). The residuals are linear in everything but z, so the Hessian is
``JᵀJ`` of the residuals outside the rows and columns of z
(:func:`railopt.calibration.assembly._derivatives`).

*Where the time goes* (blind-test batches, ``railopt calibrate`` CPU seconds, other jobs at
load 5-11 on 2 cores; the every-sample transcription this replaced took 14.2 and 54.8 s).
10 runs: 4.6-4.9 s (6.1-6.9 with one BLAS thread), of which the build 3.0-4.6 s
whatever the runs (the template's derivatives 1.9 s: forward over reverse through the
union tap windows, on average 2.5-3 times a run's own window; the CasADi Functions
0.6 s; ``nlpsol`` 0.45 s), the derivative evaluations 0.8 s (the Hessian 0.6 s), IPOPT
with MUMPS about 1 s (9 iterations). 50 runs: 13.3-16.9 s, of which the build 3.5-5.8 s,
the Hessian evaluations 4-5.4 s (7 ms a run each), MUMPS 2.8 s (12 iterations). A run's
KKT block is only its properties and node states (7 unknowns and 4 constraints with one
node) next to the 792 values of R̄; with segments of 100, MUMPS took 2.8 s at 50 runs,
10 s with the nuisances still variables, 4.8 s with R̄ declared a dense block (as the
every-sample transcription needed). Segments of 50 samples: 6.8 and 28.9 s (more nodes,
more KKT); of 100: 4.8-5.2 and 17.3 s; of 200 (one node late in the record) the exact
Hessian led IPOPT to a second minimum on the 50-run batch (F 886 against 181), which
``hessian="gauss-newton"`` avoids (11.9 s, the solve alone). The condensed problem:
1.5-2.4 s and 4.2-7.9 s with one BLAS thread.
"""

from __future__ import annotations

import time

import numpy as np

from .assembly import DENSE_RBAR, _nlp_functions
from .problem import CalibrationProblem
from .solution import ipopt_report, iteration_callback

#: IPOPT's linear solver for the KKT system: MUMPS (it ships with CasADi's IPOPT; the
#: HSL solvers are not in the registries). Its automatic ordering: on a 10-run batch
#: METIS was as fast, AMD 20 % and AMF 9 times slower, QAMD and PORD slower still;
#: SPRAL (also in CasADi's IPOPT) had not finished after 7 CPU minutes (MUMPS: 24 s).
LINEAR_SOLVER = "mumps"


#: Body samples per shooting segment: the choice is measured in the module doc (where
#: the time goes; ``scripts/compare_solvers.py`` and docs/solvers.md time it).
SEGMENT_SAMPLES = 150


def _spline(s, length, tap):
    """Σ_t B(s − t) y_t over each point's window of taps t = 0 … length − 1 (SX).

    The cardinal cubic B-spline B weighs only the four taps floor(s) − 1 … floor(s) + 2
    (inside the window wherever the speed box lets s go): their weights are the cubic
    polynomials of the fraction of s, computed once per point, and the four tap values
    are picked by comparing floor(s) with each place it can take. So derivatives in the
    speed pass through four weights per point instead of a B-spline per tap.

    Parameters
    ----------
    s : SX (P,)
        Positions, in taps of each point's window.
    length : ndarray (P,) of int
        Window lengths.
    tap : callable
        ``tap(t, sel)``: the SX values y_t of the points ``sel`` (index list).
    """
    import casadi as ca

    fl = ca.floor(s)
    u = s - fl
    u2, u3 = u * u, u * u * u
    w = ((1 - u) * (1 - u) * (1 - u) / 6, (3 * u3 - 6 * u2 + 4) / 6,
         (-3 * u3 + 3 * u2 + 3 * u + 1) / 6, u3 / 6)  # fmt: skip
    picked = [ca.SX.zeros(s.shape[0]) for _ in range(4)]
    for q in range(1, int(np.max(length)) - 2):
        sel = np.flatnonzero(length - 3 >= q).tolist()
        hit = ca.eq(fl[sel], q)
        for j in range(4):
            picked[j][sel] = picked[j][sel] + hit * tap(q - 1 + j, sel)
    return sum(w[j] * picked[j] for j in range(4))


def tap_windows(pb: CalibrationProblem, dt: float):
    """First tap (n, A, K) and window length T covering every speed in the box.

    The cubic B-spline at ``s`` uses the samples floor(s) − 1 … floor(s) + 2; over the
    speed box s moves monotonically in 1/v, so its ends bound it.
    """
    d = pb.grid[None, None, :] + pb.offsets[None, :, None]
    te = pb.t_entry[:, None, None]
    s_a = (te + d / pb.lower[:, 2, None, None]) / dt
    s_b = (te + d / pb.upper[:, 2, None, None]) / dt
    first = np.floor(np.minimum(s_a, s_b)).astype(int) - 1
    last = np.floor(np.maximum(s_a, s_b)).astype(int) + 2
    return first, int(np.max(last - first)) + 1


def aligned_windows(first, T: int):
    """Zero-force samples before each run and the union tap windows of the template.

    Parameters
    ----------
    first : ndarray (n, A, K)
        Each run's first tap (:func:`tap_windows`), in its own samples.
    T : int
        Length of a run's window.

    Returns
    -------
    pad : ndarray (n,)
        Samples put before run i's record (template sample = own sample + pad_i).
    ufirst, length : ndarray (A, K)
        First template sample and length of each grid point's union window.
    """
    shift = np.round((first - first[0]).mean(axis=(1, 2))).astype(int)
    pad = shift.max() - shift
    tf = first + pad[:, None, None]
    ufirst = tf.min(axis=0)
    return pad, ufirst, tf.max(axis=0) + T - ufirst


class _Layout:
    """Named slices of one flat vector (the run block, the run data)."""

    def __init__(self):
        self.slices, self.size = {}, 0

    def add(self, name, shape):
        n = int(np.prod(shape))
        self.slices[name] = (slice(self.size, self.size + n), shape)
        self.size += n

    def view(self, v, name):
        """``v[name]`` reshaped column-major (CasADi's order) to its shape."""
        import casadi as ca

        sl, shape = self.slices[name]
        part = v[sl.start : sl.stop]
        return ca.reshape(part, *shape) if len(shape) == 2 else part

    def put(self, buf, name, value):
        sl, shape = self.slices[name]
        buf[sl] = np.asarray(value, float).reshape(shape, order="F").ravel(order="F")


def newmark_states(m, c, k, f, dt):
    """Newmark (average acceleration) response from rest, numpy: u, v of f (..., Nt).

    ``m``, ``c``, ``k`` broadcast against ``f[..., 0]``; the template's recursion.
    """
    u = np.zeros(f.shape)
    v = np.zeros(f.shape)
    a = f[..., 0] / m
    meff = m + c * dt / 2 + k * dt * dt / 4
    for t in range(1, f.shape[-1]):
        u0, v0 = u[..., t - 1], v[..., t - 1]
        a1 = (f[..., t] - c * (v0 + dt / 2 * a) - k * (u0 + dt * v0 + dt * dt / 4 * a)) / meff
        u[..., t] = u0 + dt * v0 + dt * dt / 4 * (a + a1)
        v[..., t] = v0 + dt / 2 * (a + a1)
        a = a1
    return u, v


class ConstrainedNLP:
    """The NLP of one problem: layout, start point, template functions, global sparsity.

    Parameters
    ----------
    problem : CalibrationProblem
    start : ndarray (n, 3), optional
        Initial properties (default the prior centre: site means, delay-based speeds);
        the node states and the mean profile start at their values for it.
    segment : int
        Body samples per shooting segment (1: every sample is a node).
    """

    def __init__(self, problem: CalibrationProblem, start=None, segment: int = SEGMENT_SAMPLES):
        pb = self.pb = problem
        self.nf = int(pb.free.sum())
        self.n, self.A, self.K = pb.n_runs, pb.n_axles, len(pb.grid)
        self.J = len(pb.body_c)
        self.segment = max(int(segment), 1)
        th = np.asarray(start if start is not None else pb.start(), float)
        self.theta0 = pb.anchored_if_asked(th)
        self.first_b, self.Tb = tap_windows(pb, pb.dt_base)
        self.Nt = self.S = 0
        if self.J:
            first, T = tap_windows(pb, pb.dt_body)
            self.pad, self.ufirst, self.Tu = aligned_windows(first, T)
            self.Nt = int(np.max(self.ufirst + self.Tu))
            self.S = -(-self.Nt // self.segment)  # segments; nodes at s·segment, s ≥ 1
        self._layouts()
        self._start_and_data()

    # ------------------------------------------------------------------ layout
    def _layouts(self):
        J, A, K = self.J, self.A, self.K
        x = _Layout()
        x.add("z", (self.nf,))
        if J:
            x.add("U", (self.S - 1, J))
            x.add("V", (self.S - 1, J))
        d = _Layout()
        if J:
            d.add("f", (self.Nt, J))
            for name in ("su", "sv", "m_ref"):
                d.add(name, (J,))
            d.add("alpha", (K, A))
            d.add("beta", (K, A))
        d.add("alpha_b", (K, A))
        d.add("beta_b", (K, A))
        d.add("Gb", (K * self.Tb, A))
        d.add("proj", (1,))
        d.add("prior_c", (self.nf,))
        d.add("prior_w", (self.nf,))
        self.xl, self.dl = x, d
        self.nR = K * A

    def _start_and_data(self):
        pb, n, A, K = self.pb, self.n, self.A, self.K
        th0 = self.theta0
        R0 = pb.grid_aps(th0)  # (n, A, K)
        Rbar0 = pb.project(R0.mean(axis=0))
        C0 = np.einsum("nak,kd->nad", R0 - Rbar0[None], pb.Q)
        self.s_R = float(np.sqrt(np.mean(Rbar0**2))) or pb.sigma
        Rbar0 = Rbar0 + np.einsum("kd,ad->ak", pb.Q, C0[0])  # absorbs run 0's polynomial
        X0 = np.zeros((self.xl.size, n))
        D = np.zeros((self.dl.size, n))
        lo = np.full((self.xl.size, n), -np.inf)
        hi = np.full((self.xl.size, n), np.inf)
        ref, free = pb.theta_ref, pb.free
        d_all = pb.grid[None, :] + pb.offsets[:, None]  # (A, K)
        zsl = self.xl.slices["z"][0]
        for i in range(n):
            X0[zsl, i] = (th0[i] / ref[i])[free]
            lo[zsl, i] = (pb.lower[i] / ref[i])[free]
            hi[zsl, i] = (pb.upper[i] / ref[i])[free]
            self.dl.put(D[:, i], "proj", float(i > 0))  # run 0's nuisances: zero, the gauge
            self.dl.put(D[:, i], "prior_c", (pb.prior_mean[i] / ref[i])[free])
            self.dl.put(D[:, i], "prior_w", (ref[i] / pb.prior_sd[i])[free])
            v_ref = ref[i, 2]
            self.dl.put(D[:, i], "alpha_b", (pb.t_entry[i] / pb.dt_base - self.first_b[i]).T)
            self.dl.put(D[:, i], "beta_b", np.broadcast_to(d_all / (v_ref * pb.dt_base), (A, K)).T)
            taps = self.first_b[i][:, :, None] + np.arange(self.Tb)  # (A, K, Tb)
            gb = pb.base_coef[i][np.arange(A)[:, None, None], taps]  # (A, K, Tb)
            self.dl.put(D[:, i], "Gb", gb.transpose(2, 1, 0).reshape(self.Tb * K, A))
        if self.J:
            self._body_start(X0, D, d_all)
        self.X0, self.D, self.lo, self.hi = X0, D, lo, hi
        self.Rbar0 = (Rbar0 / self.s_R).T  # (K, A)

    def template_force(self):
        """Each run's body forcing on the template's samples (n, J, Nt): zero before its
        record (``pad``), its last value after."""
        pb, Nt = self.pb, self.Nt
        Nb = pb.body_force.shape[-1]
        f = np.zeros((self.n, self.J, Nt))
        for i, p in enumerate(self.pad):
            m = min(Nt - p, Nb)
            f[i, :, p : p + m] = pb.body_force[i][:, :m]
            f[i, :, p + m :] = pb.body_force[i][:, m - 1 : m]
        return f

    def _body_start(self, X0, D, d_all):
        """Start values and scales of the node states; forcing and tap positions."""
        pb, J, seg = self.pb, self.J, self.segment
        f = self.template_force()
        u0, v0 = newmark_states(self.theta0[:, :J], pb.body_c, pb.body_k, f, pb.dt_body)
        su = np.maximum(np.sqrt(np.mean(u0**2, axis=-1)), 1e-12)  # (n, J)
        sv = np.maximum(np.sqrt(np.mean(v0**2, axis=-1)), 1e-12)
        nodes = np.arange(1, self.S) * seg
        for i in range(self.n):
            x0, d = X0[:, i], D[:, i]
            self.xl.put(x0, "U", (u0[i][:, nodes] / su[i][:, None]).T)
            self.xl.put(x0, "V", (v0[i][:, nodes] / sv[i][:, None]).T)
            self.dl.put(d, "f", f[i].T)
            self.dl.put(d, "su", su[i])
            self.dl.put(d, "sv", sv[i])
            self.dl.put(d, "m_ref", pb.theta_ref[i, :J])
            s0 = pb.t_entry[i] / pb.dt_body + self.pad[i]
            self.dl.put(d, "alpha", (s0 - self.ufirst).T)
            v_ref = pb.theta_ref[i, 2]
            self.dl.put(d, "beta", (d_all / (v_ref * pb.dt_body)).T)

    # ------------------------------------------------------------------ template
    def _newmark_step(self):
        """One Newmark step (average acceleration) of the J body DOFs, an SX Function:
        ((u, v, ü) at a sample, the force q at the next, the masses) → (u, v, ü) there."""
        import casadi as ca

        J, dt = self.J, self.pb.dt_body
        s, q, m = ca.SX.sym("s", 3 * J), ca.SX.sym("q", J), ca.SX.sym("m", J)
        u, v, a = s[:J], s[J : 2 * J], s[2 * J :]
        c, k = ca.DM(self.pb.body_c), ca.DM(self.pb.body_k)
        a1 = (q - c * (v + dt / 2 * a) - k * (u + dt * v + dt * dt / 4 * a)) / (
            m + c * dt / 2 + k * dt * dt / 4
        )
        nxt = ca.vertcat(u + dt * v + dt * dt / 4 * (a + a1), v + dt / 2 * (a + a1), a1)
        return ca.Function("newmark_step", [s, q, m], [nxt])

    def _body_part(self, z, P, X, g):
        """The body part of every axle's AP at every template sample (Nt·A, axle-major),
        the Newmark steps composed from the nodes; the continuity rows go into ``g``."""
        import casadi as ca

        pb, J, seg, Nt = self.pb, self.J, self.segment, self.Nt
        step = self._newmark_step()
        m = z[:J] * P["m_ref"]
        su, sv, F = P["su"], P["sv"], P["f"].T  # F: (J, Nt)
        c, k = ca.DM(pb.body_c), ca.DM(pb.body_k)
        state = ca.vertcat(ca.SX.zeros(2 * J), F[:, 0] / m)  # from rest
        cols = [state]
        for t0 in range(0, Nt - 1, seg):
            L = min(seg, Nt - 1 - t0)
            out = step.mapaccum(L)(state, F[:, t0 + 1 : t0 + 1 + L], ca.repmat(m, 1, L))
            if L < seg:  # the last, short segment
                cols.append(out)
                break
            # a node: its state is a variable, the segment's end must meet it
            node = (t0 + L) // seg - 1
            un, vn = su * X["U"][node, :].T, sv * X["V"][node, :].T
            g += [(out[:J, -1] - un) / su, (out[J : 2 * J, -1] - vn) / sv]
            state = ca.vertcat(un, vn, (F[:, t0 + L] - c * vn - k * un) / m)
            cols += [out[:, :-1], state]
        S = ca.horzcat(*cols)
        b = ca.mtimes(ca.DM(pb.Pc), S[J : 2 * J, :]) + ca.mtimes(ca.DM(pb.Pk), S[:J, :])
        return ca.vec(b.T)

    def template(self):
        """One run block: (x_run, R̄, data) → (constraints g, residuals r, objective f)."""
        import casadi as ca

        pb, A, K = self.pb, self.A, self.K
        x = ca.SX.sym("x", self.xl.size)
        rbar = ca.SX.sym("rbar", self.nR)
        d = ca.SX.sym("d", self.dl.size)
        X = {k: self.xl.view(x, k) for k in self.xl.slices}
        P = {k: self.dl.view(d, k) for k in self.dl.slices}
        z = X["z"]
        rho = 1 / z[self.nf - 1]  # v_ref / v
        g = []
        # grid point k of axle h at h K + k
        Gb = P["Gb"]  # tap t of grid point k, axle h at (t K + k, h)
        R = _spline(
            ca.vec(P["alpha_b"] + P["beta_b"] * rho),
            np.full(K * A, self.Tb),
            lambda t, sel: ca.vec(Gb[t * K : (t + 1) * K, :])[sel],
        )
        if self.J:
            b = self._body_part(z, P, X, g)
            first = self.ufirst.ravel() + np.repeat(np.arange(A), K) * self.Nt
            R += _spline(
                ca.vec(P["alpha"] + P["beta"] * rho),
                self.Tu.ravel(),
                lambda t, sel: b[(first[sel] + t).tolist()],
            )
        Y = ca.reshape(R - self.s_R * rbar, K, A)
        Q = ca.DM(pb.Q)
        r = ca.vec(Y - P["proj"] * ca.mtimes(Q, ca.mtimes(Q.T, Y))) / pb.sigma
        f = 0.5 * (ca.sumsqr(r) + ca.sumsqr((z - P["prior_c"]) * P["prior_w"]))
        return x, rbar, d, (ca.vertcat(*g) if g else ca.SX(0, 1)), r, f

    def x0(self):
        return np.concatenate([self.Rbar0.ravel(order="F"), self.X0.ravel(order="F")])

    def bounds(self):
        inf = np.full(self.nR, np.inf)
        return (
            np.concatenate([-inf, self.lo.ravel(order="F")]),
            np.concatenate([inf, self.hi.ravel(order="F")]),
        )

    def theta(self, xsol):
        """The properties (n, 3) of a solution vector."""
        pb = self.pb
        X = np.asarray(xsol).ravel()[self.nR :].reshape(self.xl.size, self.n, order="F")
        th = self.theta0.copy()
        th[:, pb.free] = X[self.xl.slices["z"][0]].T * pb.theta_ref[:, pb.free]
        return th

    def col_map(self):
        """Global index (nrun + nR, n) of each run's local variables (x_run, R̄)."""
        n, nrun = self.n, self.xl.size
        return np.vstack(
            [
                self.nR + np.arange(n)[None, :] * nrun + np.arange(nrun)[:, None],
                np.repeat(np.arange(self.nR)[:, None], n, axis=1),
            ]
        )


def ipopt_constrained(
    problem: CalibrationProblem,
    start=None,
    max_iter: int = 200,
    tol: float = 1e-8,
    acceptable_tol: float = 1e-6,
    print_level: int = 0,
    linear_solver: str = LINEAR_SOLVER,
    segment: int = SEGMENT_SAMPLES,
    dense_rbar: bool = DENSE_RBAR,
    hessian: str = "exact",
    extra_ipopt: dict | None = None,
):
    """IPOPT on the Newmark-constrained NLP (module doc), exact sparse derivatives.

    Parameters
    ----------
    problem : CalibrationProblem
    start : ndarray (n, 3), optional
        Initial properties (default the prior centre).
    max_iter, tol, acceptable_tol, print_level, linear_solver, extra_ipopt
        IPOPT options.
    segment : int
        Body samples per shooting segment (:data:`SEGMENT_SAMPLES`; 1: every sample).
    dense_rbar : bool
        Declare R̄'s Hessian block dense (:data:`DENSE_RBAR`).
    hessian : {"exact", "gauss-newton"}
        The Lagrangian's exact Hessian, or the residuals' JᵀJ (and the priors').

    Returns
    -------
    theta : ndarray (n, 3)
    report : dict
        objective, converged, history, evaluations, iterations, status, seconds and
        cpu_seconds (build + solve), build_cpu_seconds, n_variables, n_constraints,
        segment_samples, ``timings`` (IPOPT's CPU seconds per part: derivatives, linear
        algebra).
    """
    import casadi as ca

    t0, c0 = time.perf_counter(), time.process_time()
    nlp = ConstrainedNLP(problem, start, segment)
    X, f, gg, derivs = _nlp_functions(nlp, dense_rbar, hessian == "exact")
    history = []
    opts = {
        **derivs,
        "print_time": 0,
        "ipopt.print_level": print_level,
        "ipopt.max_iter": max_iter,
        "ipopt.tol": tol,
        "ipopt.acceptable_tol": acceptable_tol,
        "ipopt.linear_solver": linear_solver,
        "ipopt.sb": "yes",
        "iteration_callback": iteration_callback(X.shape[0], gg.shape[0], history, t0),
        **(extra_ipopt or {}),
    }
    solver = ca.nlpsol("calib_constrained", "ipopt", {"x": X, "f": f, "g": gg}, opts)
    lbx, ubx = nlp.bounds()
    build_cpu = time.process_time() - c0
    sol = solver(x0=nlp.x0(), lbx=lbx, ubx=ubx, lbg=0, ubg=0)
    stats = solver.stats()
    return nlp.theta(sol["x"]), ipopt_report(sol, stats, history, t0, c0) | {
        "build_cpu_seconds": build_cpu,
        "n_variables": int(X.shape[0]),
        "n_constraints": int(gg.shape[0]),
        "segment_samples": nlp.segment,
        "timings": {k: round(v, 3) for k, v in stats.items() if k.startswith("t_proc")},
    }
