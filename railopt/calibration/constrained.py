"""The calibration as a Newmark-constrained NLP in CasADi (multiple shooting), by IPOPT.

*Problem* (:mod:`.problem`): ``F = ½ Σ_i |P⊥(R_i − R̄)|² / σ² + priors`` over the runs'
scaled properties z = θ/θ_ref, R_i the AP of run i on the grid, R̄ the mean profile.

*Transcription* (multiple shooting, as rockit names it; the condensed problem of
:mod:`.condensed` is single shooting): the body states (displacement and velocity of
each body DOF) are decision variables at the shooting nodes, every ``segment``-th body
sample (:data:`SEGMENT_SAMPLES`). Inside a segment the Newmark steps (average
acceleration, m ü + c u̇ + k u = q at every sample, Appendix A9-A16) are composed
symbolically from the node's state (an SX ``mapaccum``); the continuity of the states
at every node is the constraint. The AP on the grid is the problem's cubic B-spline
interpolation of the body samples and of the base coefficients, written exactly: the
four taps around the sample position ``s = (t_e + (x_k + offset_h)/v)/Δt`` are picked
by their index (``floor(s)``, a parametric gather in MX), weighed by the cubic
B-spline of the fraction of s (:func:`_spline`).

The mean profile R̄ and the nuisance polynomials enter linearly and are eliminated in
closed form (variable projection, Golub-Pereyra): for given APs the optimal R̄ is their
mean, so the residuals are ``e_i = P⊥(R_i − mean_j R_j)/σ``, the objective of every
other solver. The unknowns are each run's z and node states, coupled only through the
mean.

*Derivatives*, all exact but for the one approximation of the Hessian. The gradient
is ``G_iᵀ e_i`` per run, with G_i = ∂e_i/∂x_i from the spline's own derivatives and the
body function's SX Jacobian (the mean's own derivative sums to zero over the runs). The
Hessian of the Lagrangian: the Gauss-Newton ``(δ_ij − 1/n) G_iᵀ G_j`` (the centring over
runs; dense over all runs' unknowns, their Gram matrix by BLAS, :data:`GRAM_BLAS`);
plus the residuals' own curvature in the speed's row and column of each run (the
spline's second derivative in its position, analytic), which is where the problem bends
most, the masses' curvature left out (e is linear in the node states given z); plus the
constraints' exact SX Hessian per run.

*Where the time goes* and the choice of the segment: docs/solvers.md (measured by
``scripts/compare_solvers.py``).
"""

from __future__ import annotations

import time

import numpy as np

from .problem import CalibrationProblem, _cubic_weights
from .solution import ipopt_report, iteration_callback

#: IPOPT's linear solver for the KKT system: MUMPS (it ships with CasADi's IPOPT; the
#: HSL solvers are not in the registries). The KKT is dense over the runs' unknowns.
LINEAR_SOLVER = "mumps"

#: Body samples per shooting segment: one or two nodes on the blind test's records; fewer
#: nodes cost less, none leaves no constraint at all (docs/solvers.md, Its choices).
SEGMENT_SAMPLES = 150

#: Most shooting nodes a run gets by default: the Hessian is dense over all runs'
#: unknowns (3 + 2J per node each), so a long record lengthens its segments instead.
MAX_NODES = 4

#: CasADi's BLAS plugin for the Hessian's Gram matrix (OpenBLAS, in CasADi's wheel): the
#: 50-run solve 1.7 times faster than with its reference triple loop (docs/solvers.md).
GRAM_BLAS = "classic"


def _taps(offset, s, size: int):
    """The fraction u of each position and the indices of its four taps (MX).

    Each point's taps are clipped into its own ``size`` samples: the speed box keeps
    them inside, the clip only guards the line search.
    """
    import casadi as ca

    s = ca.fmin(ca.fmax(s, 1), size - 3)
    fl = ca.floor(s)
    return s - fl, [offset + fl + (j - 1) for j in range(4)]


def _spline(values, offset, s, size: int):
    """The uniform cubic B-spline with ``values`` as coefficients at positions ``s``
    (MX): Σ_j w_j(s − ⌊s⌋) values[offset + ⌊s⌋ − 1 + j], j = 0 … 3.

    Parameters
    ----------
    values : MX (A·size,)
    offset : DM (P,)
        Index of each point's sample 0 in ``values``.
    s : MX (P,)
        Positions in samples.
    size : int
        Samples per point.
    """
    u, idx = _taps(offset, s, size)
    w, _ = _cubic_weights(u)
    return sum(w[j] * values[idx[j]] for j in range(4))


def _spline_derivatives(values, offset, s, size: int, s_z, v: int, nx: int, jac=None,
                        weights=None, s_zz=None):  # fmt: skip
    """The spline of :func:`_spline`, its Jacobian in x, and its curvature in x_v.

    The positions depend on x only through x_v (the scaled speed), the values only
    through the others (body samples and base coefficients do not move with the speed).

    Parameters
    ----------
    values, offset, s, size
        As :func:`_spline`.
    s_z : MX (P,)
        ∂s/∂x_v.
    v, nx : int
        Index of x_v; length of x.
    jac : MX (A·size, nx), optional
        ∂values/∂x (None: the values do not depend on x).
    weights : MX (P,), optional
        w: with it the curvature h is returned too.
    s_zz : MX (P,)
        ∂²s/∂x_v² (with ``weights``).

    Returns
    -------
    y : MX (P,)
    dy : MX (P, nx)
    h : MX (nx,) (with ``weights`` w, P): Σ_p w_p ∂²y_p/∂x ∂x_v, the speed's column of
        the curvature of wᵀy (y'' s_z² + y' s_zz in x_v, s_z Σ_j w_j' ∂tap_j/∂x across)
    """
    import casadi as ca

    u, idx = _taps(offset, s, size)
    w, dw = _cubic_weights(u)
    taps = [values[i] for i in idx]
    y = sum(w[j] * taps[j] for j in range(4))
    dy_ds = sum(dw[j] * taps[j] for j in range(4))
    unit = np.zeros((1, nx))
    unit[0, v] = 1.0
    dy = ca.mtimes(dy_ds * s_z, ca.DM(unit))
    gathered = None
    if jac is not None:  # the taps' rows of ∂values/∂x, all columns in one gather per
        # tap (flat index = row + column · rows)
        flat = ca.vec(jac)
        col = ca.DM(np.arange(nx)[None, :] * jac.shape[0] * np.ones((s.shape[0], 1)))
        gathered = [flat[ca.repmat(i, 1, nx) + col] for i in idx]
        dy += sum(ca.repmat(w[j], 1, nx) * gathered[j] for j in range(4))
    if weights is None:
        return y, dy
    ddw = (1 - u, 3 * u - 2, 1 - 3 * u, u)  # the weights' second derivatives
    d2y_ds2 = sum(ddw[j] * taps[j] for j in range(4))
    h = ca.mtimes(ca.DM(unit).T, ca.dot(weights, d2y_ds2 * s_z * s_z + dy_ds * s_zz))
    if gathered is not None:
        cross = sum(ca.repmat(dw[j], 1, nx) * gathered[j] for j in range(4))
        h += ca.mtimes(cross.T, weights * s_z)
    return y, dy, h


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


class ConstrainedNLP:
    """The NLP of one problem: layout, start point and the per-run template functions.

    Parameters
    ----------
    problem : CalibrationProblem
    start : ndarray (n, 3), optional
        Initial properties (default the prior centre: site means, delay-based speeds);
        the node states start at their values for it.
    segment : int, optional
        Body samples per shooting segment (1: every sample a node; the record's length
        or more: one segment, no node, single shooting). Default :data:`SEGMENT_SAMPLES`,
        longer where a run would get more than :data:`MAX_NODES` nodes.
    """

    def __init__(self, problem: CalibrationProblem, start=None, segment: int | None = None):
        pb = self.pb = problem
        self.nf = int(pb.free.sum())
        self.n, self.A, self.K = pb.n_runs, pb.n_axles, len(pb.grid)
        self.J = len(pb.body_c)
        self.Nb = pb.body_force.shape[-1] if self.J else 0
        if segment is None:
            segment = max(SEGMENT_SAMPLES, -(-(self.Nb - 1) // (MAX_NODES + 1)))
        self.segment = max(int(segment), 1)
        th = np.asarray(start if start is not None else pb.start(), float)
        self.theta0 = pb.anchored_if_asked(th)
        self.N = pb.base_coef.shape[-1]
        self.nodes = np.arange(self.segment, self.Nb - 1, self.segment) if self.J else []
        self._layouts()
        self._start_and_data()

    # ------------------------------------------------------------------ layout
    def _layouts(self):
        J, A, K, S = self.J, self.A, self.K, len(self.nodes)
        x = _Layout()
        x.add("z", (self.nf,))
        if S:
            x.add("U", (S, J))
            x.add("V", (S, J))
        d = _Layout()
        if J:
            d.add("f", (self.Nb, J))
            for name in ("su", "sv", "m_ref"):
                d.add(name, (J,))
            d.add("beta", (K, A))
        d.add("beta_b", (K, A))
        d.add("entry", (2,))  # bridge entry in body and base samples
        d.add("base", (self.N, A))
        self.xl, self.dl = x, d

    def _start_and_data(self):
        pb, n = self.pb, self.n
        X0 = np.zeros((self.xl.size, n))
        D = np.zeros((self.dl.size, n))
        lo = np.full((self.xl.size, n), -np.inf)
        hi = np.full((self.xl.size, n), np.inf)
        ref, free = pb.theta_ref, pb.free
        d_all = (pb.grid[None, :] + pb.offsets[:, None]).T  # (K, A)
        zsl = self.xl.slices["z"][0]
        dt_body = pb.dt_body if self.J else 1.0
        for i in range(n):
            X0[zsl, i] = (self.theta0[i] / ref[i])[free]
            lo[zsl, i] = (pb.lower[i] / ref[i])[free]
            hi[zsl, i] = (pb.upper[i] / ref[i])[free]
            # s = entry + β ρ with ρ = v_ref / v (the speed's inverse, scaled)
            self.dl.put(D[:, i], "beta_b", d_all / (ref[i, 2] * pb.dt_base))
            self.dl.put(D[:, i], "entry", [pb.t_entry[i] / dt_body, pb.t_entry[i] / pb.dt_base])
            self.dl.put(D[:, i], "base", pb.base_coef[i].T)
            if self.J:
                self.dl.put(D[:, i], "beta", d_all / (ref[i, 2] * pb.dt_body))
        if self.J:
            self._body_start(X0, D)
        self.X0, self.D, self.lo, self.hi = X0, D, lo, hi

    def _body_start(self, X0, D):
        """Start values and scales of the node states; the body forcing."""
        pb, J = self.pb, self.J
        f = pb.body_force
        u0, v0 = (s[0] for s in pb.body_states(self.theta0[None, :, :J]))  # (n, J, Nb)
        su = np.maximum(np.sqrt(np.mean(u0**2, axis=-1)), 1e-12)  # (n, J)
        sv = np.maximum(np.sqrt(np.mean(v0**2, axis=-1)), 1e-12)
        for i in range(self.n):
            if len(self.nodes):
                self.xl.put(X0[:, i], "U", (u0[i][:, self.nodes] / su[i][:, None]).T)
                self.xl.put(X0[:, i], "V", (v0[i][:, self.nodes] / sv[i][:, None]).T)
            self.dl.put(D[:, i], "f", f[i].T)
            self.dl.put(D[:, i], "su", su[i])
            self.dl.put(D[:, i], "sv", sv[i])
            self.dl.put(D[:, i], "m_ref", pb.theta_ref[i, :J])

    # ------------------------------------------------------------------ template
    def _newmark_step(self):
        """One Newmark step (average acceleration) of the J body DOFs, an SX Function:
        ((u, v, ü) at a sample, the force q at the next, 1/m_eff) → (u, v, ü) there."""
        import casadi as ca

        pb, J, dt = self.pb, self.J, self.pb.dt_body
        s, q, inv = ca.SX.sym("s", 3 * J), ca.SX.sym("q", J), ca.SX.sym("inv", J)
        u, v, a = s[:J], s[J : 2 * J], s[2 * J :]
        c1 = ca.DM(pb.body_c + pb.body_k * dt)  # constants folded
        c2 = ca.DM(pb.body_c * dt / 2 + pb.body_k * dt * dt / 4)
        a1 = inv * (q - c1 * v - ca.DM(pb.body_k) * u - c2 * a)
        sa = a + a1
        nxt = ca.vertcat(u + dt * v + dt * dt / 4 * sa, v + dt / 2 * sa, a1)
        return ca.Function("newmark_step", [s, q, inv], [nxt]), c2

    def body_functions(self):
        """The Newmark part of one run (SX): the body samples and the continuity.

        Returns
        -------
        body : Function (x_run, data) → b (A·Nb, axle-major: the AP's body part at
            every body sample)
        body_jac : Function (x_run, data) → b, ∂b/∂x_run (dense)
        g_run : Function (x_run, data) → g, ∂g/∂x_run (dense)
        h_run : Function (x_run, data, λ) → ∇²(λᵀg) in x_run (dense)
        """
        import casadi as ca

        pb, J, Nb = self.pb, self.J, self.Nb
        x, d = ca.SX.sym("x", self.xl.size), ca.SX.sym("d", self.dl.size)
        X = {k: self.xl.view(x, k) for k in self.xl.slices}
        P = {k: self.dl.view(d, k) for k in ("f", "su", "sv", "m_ref")}
        step, c2 = self._newmark_step()
        m = X["z"][:J] * P["m_ref"]
        inv = 1 / (m + c2)  # the effective mass's inverse, once per run
        su, sv, F = P["su"], P["sv"], P["f"].T  # F: (J, Nb)
        c, k = ca.DM(pb.body_c), ca.DM(pb.body_k)
        state = ca.vertcat(ca.SX.zeros(2 * J), F[:, 0] / m)  # from rest
        cols, g = [state], []
        for s, t0 in enumerate([0, *self.nodes]):
            t1 = self.nodes[s] if s < len(self.nodes) else Nb - 1
            out = step.mapaccum(t1 - t0)(state, F[:, t0 + 1 : t1 + 1], ca.repmat(inv, 1, t1 - t0))
            if s == len(self.nodes):
                cols.append(out)
                break
            # a node: its state is a variable, the segment's end must meet it
            un, vn = su * X["U"][s, :].T, sv * X["V"][s, :].T
            g += [(out[:J, -1] - un) / su, (out[J : 2 * J, -1] - vn) / sv]
            state = ca.vertcat(un, vn, (F[:, t1] - c * vn - k * un) / m)
            cols += [out[:, :-1], state]
        S = ca.horzcat(*cols)
        b = ca.mtimes(ca.DM(pb.Pc), S[J : 2 * J, :]) + ca.mtimes(ca.DM(pb.Pk), S[:J, :])
        g = ca.vertcat(*g) if g else ca.SX(0, 1)
        lam = ca.SX.sym("lam", g.shape[0])
        hg = ca.hessian(ca.dot(lam, g), x)[0]
        return (
            ca.Function("body", [x, d], [ca.vec(b.T)]),
            ca.Function("body_jac", [x, d], [ca.vec(b.T), ca.densify(ca.jacobian(ca.vec(b.T), x))]),
            ca.Function("g_run", [x, d], [g, ca.densify(ca.jacobian(g, x))]),
            ca.Function("h_run", [x, d, lam], [ca.densify(hg)]),
        )

    def run_functions(self, body=None, body_jac=None):
        """One run's projected AP, its Jacobian and the speed's curvature (MX; the
        derivatives are the spline's own and the body function's SX Jacobian).

        Returns
        -------
        e_run : Function (x_run, data) → e = P⊥ R_i / σ (A·K, axle-major)
        jac_run : Function (x_run, data) → e, G_i = ∂e/∂x_run (A·K, nx)
        curv_run : Function (x_run, data, w) → the curvature ∇²(wᵀe) in the speed's
            row and column, the rest zero (nx, nx): e is linear in the node states
            given z, and the speed is what bends it most (docs/solvers.md)
        """
        import casadi as ca

        pb, A, K, nx, v = self.pb, self.A, self.K, self.xl.size, self.nf - 1
        x, d, w = ca.MX.sym("x", nx), ca.MX.sym("d", self.dl.size), ca.MX.sym("w", A * K)
        P = {k: self.dl.view(d, k) for k in self.dl.slices}
        Q = ca.DM(pb.Q)

        def project(M):  # P⊥ of every axle's part of every column, / σ
            Y = ca.reshape(M, K, A * M.shape[1])
            return ca.reshape(Y - ca.mtimes(Q, ca.mtimes(Q.T, Y)), A * K, M.shape[1]) / pb.sigma

        zv = x[v]
        # s = entry + β ρ, ρ = v_ref / v = 1 / z_v
        parts = [(ca.vec(P["base"]), self.N, P["entry"][1], ca.vec(P["beta_b"]), None, None)]
        if self.J:  # the objective's AP reads the body samples without their Jacobian
            b, db = body_jac(x, d)
            parts.append((b, self.Nb, P["entry"][0], ca.vec(P["beta"]), db, body(x, d)))
        wp = project(w)  # (P⊥ w)ᵀ R / σ = wᵀ e: P⊥ is symmetric
        R0, R, dR, h = 0, 0, 0, 0
        for values, length, entry, beta, jac, alone in parts:
            offset = ca.DM(np.repeat(np.arange(A) * length, K))
            s = entry + beta / zv
            y, dy, hp = _spline_derivatives(values, offset, s, length, -beta / (zv * zv), v, nx,
                                            jac, wp, 2 * beta / (zv * zv * zv))  # fmt: skip
            R0 += _spline(values if alone is None else alone, offset, s, length)
            R, dR, h = R + y, dR + dy, h + hp
        curv = ca.MX(nx, nx)
        curv[:, v] = h
        curv[v, :] = h.T
        return (
            ca.Function("e_run", [x, d], [project(R0)]),
            ca.Function("jac_run", [x, d], [project(R), project(dR)]),
            ca.Function("curv_run", [x, d, w], [ca.densify(curv)]),
        )

    def x0(self):
        return self.X0.ravel(order="F")

    def bounds(self):
        return self.lo.ravel(order="F"), self.hi.ravel(order="F")

    def theta(self, xsol):
        """The properties (n, 3) of a solution vector."""
        pb = self.pb
        X = np.asarray(xsol).ravel().reshape(self.xl.size, self.n, order="F")
        th = self.theta0.copy()
        th[:, pb.free] = X[self.xl.slices["z"][0]].T * pb.theta_ref[:, pb.free]
        return th

    def prior(self):
        """Prior centres and weights (nf, n) of the scaled unknowns."""
        pb, free = self.pb, self.pb.free
        centre = (pb.prior_mean / pb.theta_ref)[:, free].T
        weight = (pb.theta_ref / pb.prior_sd)[:, free].T
        return centre, weight


def ipopt_constrained(
    problem: CalibrationProblem,
    start=None,
    max_iter: int = 300,
    tol: float = 1e-8,
    acceptable_tol: float = 1e-4,
    print_level: int = 0,
    linear_solver: str = LINEAR_SOLVER,
    segment: int | None = None,
    gram_blas: str = GRAM_BLAS,
    curvature: bool = True,
    extra_ipopt: dict | None = None,
):
    """IPOPT on the Newmark-constrained NLP (module doc).

    Parameters
    ----------
    problem : CalibrationProblem
    start : ndarray (n, 3), optional
        Initial properties (default the prior centre).
    max_iter, tol, acceptable_tol, print_level, linear_solver, extra_ipopt
        IPOPT options (``acceptable_tol`` as the condensed problem's, whose reason
        :func:`.condensed.ipopt_condensed` gives: a large-residual problem with a
        Gauss-Newton Hessian).
    segment : int, optional
        Body samples per shooting segment (default: :class:`ConstrainedNLP`'s).
    gram_blas : str
        CasADi's BLAS plugin for the Hessian's Gram matrix (:data:`GRAM_BLAS`).
    curvature : bool
        The speed's curvature in the Hessian (False: Gauss-Newton alone; module doc).

    Returns
    -------
    theta : ndarray (n, 3)
    report : dict
        objective, converged, history, evaluations, iterations, status, seconds and
        cpu_seconds (build + solve), build_cpu_seconds, n_variables, n_constraints,
        segment_samples, nodes (a run's), ``timings`` (IPOPT's CPU seconds per evaluation).
    """
    import casadi as ca

    from .assembly import nlp_functions

    t0, c0 = time.perf_counter(), time.process_time()
    nlp = ConstrainedNLP(problem, start, segment)
    X, f, gg, derivs = nlp_functions(nlp, gram_blas, curvature)
    history = []
    opts = {
        **derivs,
        "print_time": 0,
        "calc_lam_p": False,  # no parameters: spares nlpsol a derivative of the oracle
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
        "nodes": len(nlp.nodes),
        "timings": {k: round(v, 3) for k, v in stats.items() if k.startswith("t_proc")},
    }
