"""The calibration as a Newmark-constrained NLP in CasADi, solved by IPOPT (the default).

Decision variables: shared by all runs, the mean profile R̄_h on the grid; per run i,
the scaled local properties z = θ/θ_ref, the body states (displacement, velocity,
acceleration of each body DOF at every body sample, from rest), the body part of each
axle's AP at the body samples, the nuisance polynomial coefficients of every axle and
the residuals. Constraints per run: the body's equation of motion at every sample
(m ü + c u̇ + k u = q, Appendix A9-A16; bilinear in the mass), the two Newmark updates
(average acceleration), the body part of each axle (linear in the states) and the
residual definition ``e = (R_ih − R̄_h − Q c_ih)/σ``. Objective ``½ Σ e² + priors``;
minimising over c and R̄ gives exactly the projected Eq 11 of :mod:`.problem`, the
objective of every other solver. Run 0's nuisances are fixed at zero (the gauge).

The AP on the grid is the problem's own cubic B-spline interpolation, written exactly:
the weight of a sample is the cardinal cubic B-spline B(s − tap) of the fractional
sample position ``s = (t_e + (x_k + offset_h)/v)/Δt``, over the taps that the run's speed
box can reach (a window per grid point), so the NLP and the condensed problem are the
same function of θ inside the box.

*Structure.* Every run is one block with the same layout (the records are padded to
one length), coupled to the others only through R̄. The block is one SX template
(``Function``), its exact sparse Jacobian and Lagrangian Hessian are generated once
from it symbolically, and the three are evaluated over the runs by ``Function.map``;
the global sparse Jacobian and (upper) Hessian are assembled from the mapped nonzeros
by one fixed permutation / summation matrix, and handed to IPOPT as ``jac_g`` and
``hess_lag``. The window of taps differs between runs; it enters as a gather of the
body-part variables (one MX indexing node), so the template stays the same. Build cost
is therefore nearly independent of the number of runs, and the derivative evaluation
linear in it. Variables are scaled to O(1) by their values at the start point.

*Where the time goes* (blind-test batches, CPU, idle machine): the build (template, its
derivatives, the global sparsity) 4-5 s whatever the runs; the derivative evaluations
about 0.1 s per run; the rest, 0.7 s per factorisation at 10 runs and 3.5 s at 50, is
MUMPS. A run's
Schur complement onto the mean profile (A·K values) is dense, through its speed and
its nuisances, so every run's elimination updates a front of that size; the mean
profile is declared a dense block (structural zeros) so that the ordering keeps it
last: without it the fill joined the runs and grew quadratically with their number
(20 runs: 9.6 s a factorisation).
"""

from __future__ import annotations

import time

import numpy as np

from .problem import CalibrationProblem
from .solution import ipopt_report, iteration_callback

#: IPOPT's linear solver for the KKT system: MUMPS (it ships with CasADi's IPOPT; the
#: HSL solvers are not in the registries). Its automatic ordering: on a 10-run batch
#: METIS was as fast, AMD 20 % and AMF 9 times slower, QAMD and PORD slower still;
#: SPRAL (also in CasADi's IPOPT) had not finished after 7 CPU minutes (MUMPS: 24 s).
LINEAR_SOLVER = "mumps"


def _bspline(u):
    """Cardinal cubic B-spline B(u) (support [−2, 2], C²) of an SX expression."""
    import casadi as ca

    a = ca.fabs(u)
    inner = 2.0 / 3.0 - a * a + a * a * a / 2
    outer = (2 - a) * (2 - a) * (2 - a) / 6
    return ca.if_else(a < 1, inner, ca.if_else(a < 2, outer, 0))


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
    """The NLP of one problem: layout, start point, template functions, global sparsity.

    Parameters
    ----------
    problem : CalibrationProblem
    start : ndarray (n, 3), optional
        Initial properties (default the prior centre: site means, delay-based speeds);
        states, body parts, residuals, mean profile and nuisances start at their values
        for it.
    """

    def __init__(self, problem: CalibrationProblem, start=None):
        pb = self.pb = problem
        self.nf = int(pb.free.sum())
        self.n, self.A, self.K = pb.n_runs, pb.n_axles, len(pb.grid)
        self.J = len(pb.body_c)
        self.deg1 = pb.Q.shape[1]
        th = np.asarray(start if start is not None else pb.start(), float)
        self.theta0 = pb.anchored_if_asked(th)
        self.first_b, self.Tb = tap_windows(pb, pb.dt_base)
        if self.J:
            self.first, self.T = tap_windows(pb, pb.dt_body)
            self.Nb = int(np.max(self.first) + self.T)
        else:
            self.first, self.T, self.Nb = None, 0, 0
        self._layouts()
        self._start_and_data()

    # ------------------------------------------------------------------ layout
    def _layouts(self):
        J, A, K, Nb = self.J, self.A, self.K, self.Nb
        x = _Layout()
        x.add("z", (self.nf,))
        if J:
            for name in ("U", "V", "Acc"):
                x.add(name, (Nb, J))
            x.add("B", (Nb, A))
        x.add("c", (self.deg1, A))
        x.add("e", (K, A))
        d = _Layout()
        if J:
            d.add("f", (Nb, J))
            for name in ("su", "sv", "sa", "sf", "m_ref"):
                d.add(name, (J,))
            d.add("sb", (A,))
            d.add("alpha", (K, A))
            d.add("beta", (K, A))
        d.add("alpha_b", (K, A))
        d.add("beta_b", (K, A))
        d.add("Gb", (K * self.Tb, A))
        self.xl, self.dl = x, d
        self.nR = K * A
        self.nBg = K * self.T * A

    def _start_and_data(self):
        pb, n, J, A, K, Nb = self.pb, self.n, self.J, self.A, self.K, self.Nb
        th0 = self.theta0
        R0 = pb.grid_aps(th0)  # (n, A, K)
        Rbar0 = pb.project(R0.mean(axis=0))
        C0 = np.einsum("nak,kd->nad", R0 - Rbar0[None], pb.Q)
        self.s_R = float(np.sqrt(np.mean(Rbar0**2))) or pb.sigma
        self.s_C = float(np.sqrt(np.mean(C0**2))) or self.s_R
        Rbar0 = Rbar0 + np.einsum("kd,ad->ak", pb.Q, C0[0])  # absorbs run 0's polynomial
        X0 = np.zeros((self.xl.size, n))
        D = np.zeros((self.dl.size, n))
        lo = np.full((self.xl.size, n), -np.inf)
        hi = np.full((self.xl.size, n), np.inf)
        ref = pb.theta_ref
        free = pb.free
        d_all = pb.grid[None, :] + pb.offsets[:, None]  # (A, K)
        E0 = pb.project(R0 - R0.mean(axis=0)) / pb.sigma
        if J:
            u0, v0 = (a[0, :, :, :Nb] for a in pb.body_states(th0[None, :, :J]))
        for i in range(n):
            sl = self.xl.slices["z"][0]
            X0[sl, i] = (th0[i] / ref[i])[free]
            lo[sl, i] = (pb.lower[i] / ref[i])[free]
            hi[sl, i] = (pb.upper[i] / ref[i])[free]
            self.xl.put(X0[:, i], "c", ((C0[i] - C0[0]) / self.s_C).T)
            if i == 0:
                lo[self.xl.slices["c"][0], 0] = hi[self.xl.slices["c"][0], 0] = 0.0
            self.xl.put(X0[:, i], "e", E0[i].T)
            v_ref = ref[i, 2]
            self.dl.put(D[:, i], "alpha_b", (pb.t_entry[i] / pb.dt_base - self.first_b[i]).T)
            self.dl.put(D[:, i], "beta_b", np.broadcast_to(d_all / (v_ref * pb.dt_base), (A, K)).T)
            taps = self.first_b[i][:, :, None] + np.arange(self.Tb)  # (A, K, Tb)
            gb = pb.base_coef[i][np.arange(A)[:, None, None], taps]  # (A, K, Tb)
            self.dl.put(D[:, i], "Gb", gb.transpose(2, 1, 0).reshape(self.Tb * K, A))
            if J:
                self._body_start(i, X0[:, i], D[:, i], lo[:, i], hi[:, i], u0[i], v0[i], d_all)
        self.X0, self.D, self.lo, self.hi = X0, D, lo, hi
        self.Rbar0 = (Rbar0 / self.s_R).T  # (K, A)

    def _body_start(self, i, x0, d, lo, hi, u0, v0, d_all):
        """Start values, scales and forcing of run ``i``'s body states and body parts."""
        pb, J, Nb = self.pb, self.J, self.Nb
        th0 = self.theta0[i]
        f = pb.body_force[i][:, :Nb]
        a0 = (f - pb.body_c[:, None] * v0 - pb.body_k[:, None] * u0) / th0[:J, None]
        scale = {
            name: np.maximum(np.sqrt(np.mean(arr**2, axis=-1)), 1e-12)
            for name, arr in (("su", u0), ("sv", v0), ("sa", a0), ("sf", f))
        }
        b0 = np.einsum("hj,jk->hk", pb.Pc, v0) + np.einsum("hj,jk->hk", pb.Pk, u0)
        sb = np.sqrt(np.mean(b0**2, axis=-1))
        sb = np.where(sb > 0, sb, 1.0)
        for name, arr, s in (("U", u0, "su"), ("V", v0, "sv"), ("Acc", a0, "sa")):
            self.xl.put(x0, name, (arr / scale[s][:, None]).T)
        self.xl.put(x0, "B", (b0 / sb[:, None]).T)
        for name in ("U", "V"):  # from rest
            sl = self.xl.slices[name][0]
            for j in range(J):
                lo[sl.start + j * Nb] = hi[sl.start + j * Nb] = 0.0
        self.dl.put(d, "f", f.T)
        for name, s in scale.items():
            self.dl.put(d, name, s)
        self.dl.put(d, "m_ref", pb.theta_ref[i, :J])
        self.dl.put(d, "sb", sb)
        v_ref = pb.theta_ref[i, 2]
        self.dl.put(d, "alpha", (pb.t_entry[i] / pb.dt_body - self.first[i]).T)
        self.dl.put(d, "beta", np.broadcast_to(d_all / (v_ref * pb.dt_body), d_all.shape).T)

    # ------------------------------------------------------------------ template
    def template(self):
        """The constraints of one run block: (x_run, Bg, R̄, data) → g (SX, exact)."""
        import casadi as ca

        pb, J, A, K = self.pb, self.J, self.A, self.K
        x = ca.SX.sym("x", self.xl.size)
        bg = ca.SX.sym("bg", self.nBg)
        rbar = ca.SX.sym("rbar", self.nR)
        d = ca.SX.sym("d", self.dl.size)
        X = {k: self.xl.view(x, k) for k in self.xl.slices}
        P = {k: self.dl.view(d, k) for k in self.dl.slices}
        rho = 1 / X["z"][self.nf - 1]  # v_ref / v
        g = []
        R = ca.SX.zeros(K, A)
        s_b = P["alpha_b"] + P["beta_b"] * rho
        for t in range(self.Tb):
            R += _bspline(s_b - t) * P["Gb"][t * K : (t + 1) * K, :]
        if J:
            dt = pb.dt_body
            U, V, Acc = X["U"], X["V"], X["Acc"]
            su, sv, sa, sf = P["su"], P["sv"], P["sa"], P["sf"]
            for j in range(J):
                m = X["z"][j] * P["m_ref"][j]
                u, v, a = su[j] * U[:, j], sv[j] * V[:, j], sa[j] * Acc[:, j]
                g.append((m * a + pb.body_c[j] * v + pb.body_k[j] * u - P["f"][:, j]) / sf[j])
                asum = a[:-1] + a[1:]
                g.append((u[1:] - u[:-1] - dt * v[:-1] - dt * dt / 4 * asum) / su[j])
                g.append((v[1:] - v[:-1] - dt / 2 * asum) / sv[j])
            sb = P["sb"]
            for h in range(A):
                bh = sum(
                    pb.Pc[h, j] * sv[j] * V[:, j] + pb.Pk[h, j] * su[j] * U[:, j] for j in range(J)
                )
                g.append((bh - sb[h] * X["B"][:, h]) / sb[h])
            s = P["alpha"] + P["beta"] * rho
            Bg = ca.reshape(bg, K * self.T, A)
            for t in range(self.T):
                R += _bspline(s - t) * ca.mtimes(Bg[t * K : (t + 1) * K, :], ca.diag(sb))
        resid = R - self.s_R * ca.reshape(rbar, K, A) - self.s_C * ca.mtimes(ca.DM(pb.Q), X["c"])
        g.append(ca.vec(resid / pb.sigma - X["e"]))
        return x, bg, rbar, d, ca.vertcat(*g)

    def gather_index(self):
        """Global index of every Bg entry (nBg, n): the body part at each run's taps."""
        if not self.J:
            return np.zeros((0, self.n), int)
        K, T, A, Nb = self.K, self.T, self.A, self.Nb
        b0 = self.xl.slices["B"][0].start
        t = np.arange(T)
        # Bg is (K T, A) column-major: entry h (K T) + t K + k
        idx = np.empty((self.n, A, T, K), int)
        for i in range(self.n):
            start = self.nR + i * self.xl.size + b0
            idx[i] = (
                start
                + np.arange(A)[:, None, None] * Nb
                + (self.first[i][:, None, :] + t[None, :, None])
            )
        return idx.reshape(self.n, -1).T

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


def _jacobian_map(nlp: ConstrainedNLP, funcs):
    """Global constraint-Jacobian sparsity and the order of its mapped nonzeros."""
    import casadi as ca

    x, bg, rbar, d, g = funcs
    w = ca.vertcat(x, bg, rbar)
    jac = ca.jacobian(g, w)
    r, c = (np.asarray(a, int) for a in jac.sparsity().get_triplet())
    n, ng, nrun = nlp.n, g.shape[0], nlp.xl.size
    col_map = np.vstack(
        [
            nlp.nR + np.arange(n)[None, :] * nrun + np.arange(nrun)[:, None],
            nlp.gather_index(),
            np.repeat(np.arange(nlp.nR)[:, None], n, axis=1),
        ]
    )  # (len(w), n)
    rows = (r[:, None] + ng * np.arange(n)[None, :]).ravel(order="F")
    cols = col_map[c].ravel(order="F")
    consts = []
    pb = nlp.pb
    zsl = nlp.xl.slices["z"][0]
    for j in range(pb.n_anchor):  # batch mean of each scaled mass = 1 (linear)
        rows = np.append(rows, np.full(n, n * ng + j))
        cols = np.append(cols, nlp.nR + np.arange(n) * nrun + zsl.start + j)
        consts.append(np.full(n, 1.0 / n))
    order = np.lexsort((rows, cols))
    sp = ca.Sparsity.triplet(
        n * ng + pb.n_anchor, nlp.nR + n * nrun, rows[order].tolist(), cols[order].tolist()
    )
    if sp.nnz() != len(rows):
        raise AssertionError("duplicate Jacobian entries")
    return jac, sp, order, np.concatenate(consts) if consts else np.zeros(0)


def _hessian_map(nlp: ConstrainedNLP, funcs, lam, dense_rbar=True):
    """Global upper-Hessian sparsity and the summation matrix of the mapped nonzeros."""
    import casadi as ca
    from scipy import sparse

    x, bg, rbar, d, g = funcs
    # Given the properties z the constraints are linear in every other variable (the
    # mass times the acceleration, the B-spline weights of the speed times the body
    # part), so the Lagrangian's Hessian has nonzeros only in the rows and columns of z:
    # the Jacobian of ∂L/∂z, a few dense rows, is all of it (z comes first in a block).
    w = ca.vertcat(x, bg)  # and linear in R̄
    z = x[nlp.xl.slices["z"][0]]
    hess = ca.jacobian(ca.jacobian(ca.dot(lam, g), z).T, w)
    r, c = (np.asarray(a, int) for a in hess.sparsity().get_triplet())
    n, nrun, pb = nlp.n, nlp.xl.size, nlp.pb
    col_map = np.vstack(
        [nlp.nR + np.arange(n)[None, :] * nrun + np.arange(nrun)[:, None], nlp.gather_index()]
    )
    R, C = col_map[r].ravel(order="F"), col_map[c].ravel(order="F")
    src = np.arange(len(R))
    keep = R <= C
    R, C, src = R[keep], C[keep], src[keep]
    # the objective's Hessian: ½ Σ e² + ½ Σ priors², times λ_f (one more input column)
    esl, zsl = nlp.xl.slices["e"][0], nlp.xl.slices["z"][0]
    base = nlp.nR + np.arange(n)[:, None] * nrun
    e_idx = (base + np.arange(esl.start, esl.stop)[None, :]).ravel()
    z_idx = (base + np.arange(zsl.start, zsl.stop)[None, :]).ravel()
    wz = ((pb.theta_ref / pb.prior_sd)[:, pb.free] ** 2).ravel()
    diag = np.concatenate([e_idx, z_idx])
    # The mean profile as one dense block of structural zeros: the runs' Schur
    # complements onto it are dense anyway (through each run's speed and nuisances), and
    # so the KKT ordering eliminates it last instead of joining the runs early through it.
    rb_r, rb_c = np.triu_indices(nlp.nR) if dense_rbar else (np.zeros(0, int),) * 2
    R = np.concatenate([R, diag, rb_r])
    C = np.concatenate([C, diag, rb_c])
    n_in = len(r) * n + 1
    src = np.concatenate([src, np.full(len(diag) + len(rb_r), n_in - 1)])
    vals = np.concatenate([np.ones(int(keep.sum())), np.ones(len(e_idx)), wz, np.zeros(len(rb_r))])
    nx = nlp.nR + n * nrun
    key, inv = np.unique(C * nx + R, return_inverse=True)  # column-major order
    Cu, Ru = np.divmod(key, nx)
    sp = ca.Sparsity.triplet(nx, nx, Ru.tolist(), Cu.tolist())
    M = sparse.csc_matrix((vals, (inv, src)), shape=(len(key), n_in))
    M.eliminate_zeros()
    return hess, sp, M


def _dm_sparse(M):
    """A scipy sparse matrix as a CasADi DM."""
    import casadi as ca

    M = M.tocsc()
    sp = ca.Sparsity(M.shape[0], M.shape[1], M.indptr.tolist(), M.indices.tolist())
    return ca.DM(sp, M.data)


def ipopt_constrained(
    problem: CalibrationProblem,
    start=None,
    max_iter: int = 200,
    tol: float = 1e-8,
    acceptable_tol: float = 1e-6,
    print_level: int = 0,
    linear_solver: str = LINEAR_SOLVER,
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

    Returns
    -------
    theta : ndarray (n, 3)
    report : dict
        objective, converged, history, evaluations, iterations, status, seconds and
        cpu_seconds (build + solve), build_cpu_seconds, n_variables, n_constraints,
        ``timings`` (IPOPT's CPU seconds per part: derivatives, linear algebra).
    """
    import casadi as ca

    t0, c0 = time.perf_counter(), time.process_time()
    nlp = ConstrainedNLP(problem, start)
    pb, n, nrun = problem, nlp.n, nlp.xl.size
    funcs = nlp.template()
    xs, bg, rbar, d, g = funcs
    ng = g.shape[0]
    lam = ca.SX.sym("lam", ng)
    jac, sp_j, order_j, const_j = _jacobian_map(nlp, funcs)
    hess, sp_h, M_h = _hessian_map(nlp, funcs, lam)
    args = [xs, bg, rbar, d]
    Fg = ca.Function("g_run", args, [g]).map(n)
    Fj = ca.Function("jac_run", args, [jac.nz[:]]).map(n)
    Fh = ca.Function("hess_run", args + [lam], [hess.nz[:]]).map(n)

    nx = nlp.nR + n * nrun
    X = ca.MX.sym("x", nx)
    Pm = ca.MX.sym("p", 0)
    Xr = ca.reshape(X[nlp.nR :], nrun, n)
    Rb = X[: nlp.nR]
    Bg = (
        ca.reshape(X[nlp.gather_index().ravel(order="F").tolist()], nlp.nBg, n)
        if nlp.J
        else ca.MX(0, n)
    )
    D = ca.DM(nlp.D)
    zsl, esl = nlp.xl.slices["z"][0], nlp.xl.slices["e"][0]
    z_all = Xr[zsl.start : zsl.stop, :]
    prior_c = ca.DM(((pb.prior_mean / pb.theta_ref)[:, pb.free]).T)
    prior_w = ca.DM(((pb.theta_ref / pb.prior_sd)[:, pb.free]).T)
    anchor = [ca.sum2(z_all[j, :]) / n - 1 for j in range(pb.n_anchor)]
    gg = ca.vertcat(ca.vec(Fg(Xr, Bg, Rb, D)), *anchor)
    f = 0.5 * (ca.sumsqr(Xr[esl.start : esl.stop, :]) + ca.sumsqr((z_all - prior_c) * prior_w))
    nz_j = ca.vertcat(ca.vec(Fj(Xr, Bg, Rb, D)), ca.DM(const_j))
    jac_g = ca.Function(
        "jac_g", [X, Pm], [gg, ca.MX(sp_j, nz_j[order_j.tolist()])], ["x", "p"], ["g", "jac_g_x"]
    )
    lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", gg.shape[0])
    Lg = ca.reshape(lam_g[: n * ng], ng, n)
    nz_h = ca.mtimes(_dm_sparse(M_h), ca.vertcat(ca.vec(Fh(Xr, Bg, Rb, D, Lg)), lam_f))
    hess_lag = ca.Function(
        "hess_lag",
        [X, Pm, lam_f, lam_g],
        [ca.MX(sp_h, nz_h)],
        ["x", "p", "lam_f", "lam_g"],
        ["triu_hess_gamma_x_x"],
    )
    history = []
    opts = {
        "jac_g": jac_g,
        "hess_lag": hess_lag,
        "print_time": 0,
        "ipopt.print_level": print_level,
        "ipopt.max_iter": max_iter,
        "ipopt.tol": tol,
        "ipopt.acceptable_tol": acceptable_tol,
        "ipopt.linear_solver": linear_solver,
        "ipopt.sb": "yes",
        "iteration_callback": iteration_callback(nx, gg.shape[0], history, t0),
        **(extra_ipopt or {}),
    }
    solver = ca.nlpsol("calib_constrained", "ipopt", {"x": X, "f": f, "g": gg}, opts)
    lbx, ubx = nlp.bounds()
    build_cpu = time.process_time() - c0
    sol = solver(x0=nlp.x0(), lbx=lbx, ubx=ubx, lbg=0, ubg=0)
    stats = solver.stats()
    return nlp.theta(sol["x"]), ipopt_report(sol, stats, history, t0, c0) | {
        "build_cpu_seconds": build_cpu,
        "n_variables": nx,
        "n_constraints": int(gg.shape[0]),
        "timings": {k: round(v, 3) for k, v in stats.items() if k.startswith("t_proc")},
    }
