"""Gradient solvers of the calibration problem: CasADi + IPOPT, and scipy least squares.

*Full discretisation* (:func:`ipopt_full`), as the issue asks: the decision variables
are, per run, the scaled local properties z = θ/θ_ref, the body states over time
(displacement, velocity, acceleration of each body DOF at every body sample), and the
nuisance polynomial coefficients of every axle; shared by all runs, the mean profile
R̄_h on the grid. The constraints are the body's equation of motion at every sample
(m ü + c u̇ + k u = q, Appendix A9-A16; bilinear in the mass) and the two Newmark update
equations between samples (average acceleration), from rest. The objective is that of
:mod:`.problem` written with explicit nuisance terms,
``½ Σ ((R_ih − R̄_h − Q c_ih)/σ)² + priors`` with ``Qᵀ R̄_h = 0`` (gauge); minimising over
c and R̄ gives exactly the projected Eq 11 (the CE objective). The AP on the grid uses the
same cubic B-spline of ``base`` (``casadi.bspline`` with the problem's coefficients) and
the same cubic B-spline weights of the body part; the interpolation taps that a run's
speed box can reach are enumerated once, so the expression is exact inside the box.

Every variable is scaled to O(1); IPOPT gets exact first and second derivatives from
CasADi (``hessian="exact"``), a Gauss-Newton Hessian of the objective with the
constraints' curvature dropped (``"gauss-newton"``, through ``hess_lag``), or L-BFGS
(``"limited-memory"``).

To keep the KKT system and the derivative generation sparse: the residuals are lifted
(variables tied by equality constraints, so no clique through the mean profile), run 0's
nuisances are fixed at zero (the gauge), and what depends on the speed numerically — the
base AP on the grid and the B-spline weights of the body samples — is expanded in
Chebyshev polynomials of the speed over its box (degree 16: < 1e-3 σ for the base,
~2e-3 for the weights), so each is one sparse matrix product in the CasADi graph.

*Condensed* (the states eliminated by the body filters of
:class:`~.problem.CalibrationProblem`, the mean profile and nuisances projected out,
analytic Jacobian of the condensed residuals): :func:`ipopt_condensed` (IPOPT through
CasADi callbacks: exact gradient, Gauss-Newton Hessian JᵀJ) and
:func:`least_squares_condensed` (``scipy.optimize.least_squares``, trust-region
reflective). On a 50-run blind-test batch both reach the full NLP's optimum (to 1e-7
in the properties) in 10-20 s where the full NLP needs ~300 s, almost all of it in the
sparse factorisation of its KKT system (~110k unknowns; every run's elimination
updates the shared mean profile densely); so ``method="ipopt"`` is the condensed form.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.optimize import least_squares

from .problem import CalibrationProblem


def least_squares_condensed(problem: CalibrationProblem, start=None, max_nfev: int = 100, **kw):
    """``scipy.optimize.least_squares`` on the condensed residuals (analytic Jacobian).

    Returns
    -------
    theta : ndarray (n, 3)
    report : dict  (objective, converged, history, evaluations, iterations, status, seconds)
    """
    free = problem.free
    ref = problem.theta_ref
    n = problem.n_runs
    nf = int(free.sum())
    theta0 = problem.anchored_if_asked(
        np.asarray(start if start is not None else problem.start(), float)
    )
    history = []
    t0 = time.perf_counter()
    # Anchoring by elimination: the last run's scaled masses are n − Σ of the others'.
    E = np.eye(n * nf)
    dep = [(n - 1) * nf + j for j in range(problem.n_anchor)]
    for k in dep:
        E[k, k % nf :: nf] = -1.0
        E[k, k] = 0.0
    keep = [k for k in range(n * nf) if k not in dep]
    E = E[:, keep]  # z = z0 + E (y − y0)
    z0 = (theta0 / ref)[:, free].ravel()

    def unpack(y):
        th = theta0.copy()
        th[:, free] = (z0 + E @ (y - z0[keep])).reshape(n, nf) * ref[:, free]
        return th

    def fun(y):
        r = problem.residuals(unpack(y))
        history.append((time.perf_counter() - t0, 0.5 * float(r @ r)))
        return r

    def jac(y):
        _, J = problem.residuals(unpack(y), jacobian=True)
        return (J * ref[:, free].ravel()[None, :]) @ E

    lo = (problem.lower / ref)[:, free].ravel()[keep]
    hi = (problem.upper / ref)[:, free].ravel()[keep]
    res = least_squares(
        fun,
        np.clip(z0[keep], lo, hi),
        jac=jac,
        bounds=(lo, hi),
        x_scale="jac",
        method="trf",
        max_nfev=max_nfev,
        **kw,
    )
    best = []
    for s, f in history:
        best.append((s, min(f, best[-1][1]) if best else f))
    return unpack(res.x), {
        "objective": float(res.cost),
        "converged": bool(res.status > 0),
        "history": best,
        "evaluations": int(res.nfev),
        "iterations": int(res.njev or 0),
        "status": res.message,
        "seconds": time.perf_counter() - t0,
    }


def _cheb_nodes(n_nodes):
    return np.cos(np.pi * (np.arange(n_nodes) + 0.5) / n_nodes)[::-1]


def speed_expansion(problem: CalibrationProblem, i: int, degree: int = 16):
    """Chebyshev expansions in the speed of run ``i`` of what depends on it numerically.

    Over the speed box, y = (2 ξ − ξ_lo − ξ_hi) / (ξ_hi − ξ_lo) ∈ [−1, 1] with ξ = v / v_ref:

    - ``base`` on the grid: ``R_base(y) = Σ_d T_d(y) Cb[d]`` (Cb: (D+1, A, K));
    - the cubic B-spline weights of the body samples: ``W(y) = Σ_d T_d(y) W[d]``, with
      ``W[d]`` (A, K, T) acting on the taps ``taps`` (A, K, T) of the body samples.

    Both are analytic (base, C² B-spline) functions of y on a box of a few samples'
    shift; ``max_error`` reports the largest deviation from the direct evaluation at
    off-node test speeds (base, m; weights, dimensionless).
    """
    from numpy.polynomial import chebyshev as C

    from .problem import _cubic_weights

    pb = problem
    xi_lo = pb.lower[i, 2] / pb.theta_ref[i, 2]
    xi_hi = pb.upper[i, 2] / pb.theta_ref[i, 2]
    nodes = _cheb_nodes(degree + 1)
    test = np.linspace(-1, 1, 2 * degree + 7)[1:-1]

    def speeds(y):
        return pb.theta_ref[i, 2] * (xi_lo + (y + 1) / 2 * (xi_hi - xi_lo))

    def tau(y):  # (Q, A, K)
        v = speeds(y)
        return (
            pb.t_entry[i] + (pb.grid[None, None, :] + pb.offsets[None, :, None]) / v[:, None, None]
        )

    def base_at(y):
        s_ = tau(y) / pb.dt_base
        i0 = np.floor(s_).astype(int)
        w, _ = _cubic_weights(s_ - i0)
        ax = np.arange(pb.n_axles)[None, :, None]
        return sum(w[j] * pb.base_coef[i][ax, i0 + j - 1] for j in range(4))

    vals = base_at(nodes)  # (Q, A, K)
    Cb = C.chebfit(nodes, vals.reshape(len(nodes), -1), degree).reshape(
        (degree + 1,) + vals.shape[1:]
    )
    err_base = np.max(
        np.abs(
            C.chebval(test, Cb.reshape(degree + 1, -1)).T.reshape((len(test),) + vals.shape[1:])
            - base_at(test)
        )
    )
    out = {"Cb": Cb, "err_base": float(err_base), "xi_lo": xi_lo, "xi_hi": xi_hi}
    if len(pb.body_c):
        s_all = np.concatenate([tau(nodes), tau(test)]) / pb.dt_body
        first = np.floor(s_all.min(axis=0)).astype(int) - 1  # (A, K)
        T = int(np.max(np.floor(s_all.max(axis=0)).astype(int) + 3 - first))
        taps = first[..., None] + np.arange(T)  # (A, K, T)

        def weights(y):
            s_ = tau(y) / pb.dt_body  # (Q, A, K)
            k0 = np.floor(s_).astype(int)
            w, _ = _cubic_weights(s_ - k0)
            W = np.zeros(s_.shape + (T,))
            for j in range(4):
                col = k0 + j - 1 - first[None]
                np.put_along_axis(W, col[..., None], w[j][..., None], axis=-1)
            return W

        Wn = weights(nodes)
        Wc = C.chebfit(nodes, Wn.reshape(len(nodes), -1), degree).reshape(
            (degree + 1,) + Wn.shape[1:]
        )
        approx = C.chebval(test, Wc.reshape(degree + 1, -1)).T.reshape((len(test),) + Wn.shape[1:])
        out.update(W=Wc, taps=taps, err_weights=float(np.max(np.abs(approx - weights(test)))))
    return out


def ipopt_full(
    problem: CalibrationProblem,
    hessian: str = "exact",
    start=None,
    max_iter: int = 200,
    tol: float = 1e-8,
    print_level: int = 0,
    linear_solver: str = "mumps",
    cheb_degree: int = 16,
    extra_ipopt: dict | None = None,
    symbolic: str = "MX",
    lifted: bool = True,
    lift_body: bool = True,
    _debug: bool = False,
):
    """Full-discretisation NLP in CasADi, solved by IPOPT (see module doc).

    Parameters
    ----------
    problem : CalibrationProblem
    hessian : {"exact", "gauss-newton", "limited-memory"}
    start : ndarray (n, 3), optional
        Initial properties (default the prior centre); states, mean profile and
        nuisances start at their values for it.
    max_iter, tol, print_level, linear_solver
        IPOPT options.

    Returns
    -------
    theta : ndarray (n, 3)
    report : dict  (objective, converged, history, evaluations, iterations, status,
        seconds, build_seconds, n_variables, n_constraints)
    """
    import casadi as ca

    t_build = time.perf_counter()
    Sym = ca.SX if symbolic == "SX" else ca.MX
    pb = problem
    free = pb.free
    nf = int(free.sum())
    n, A, K = pb.n_runs, pb.n_axles, len(pb.grid)
    Jb = len(pb.body_c)
    ref = pb.theta_ref
    theta0 = pb.anchored_if_asked(np.asarray(start if start is not None else pb.start(), float))
    R0 = pb.grid_aps(theta0)  # (n, A, K)
    Rbar0 = pb.project(R0.mean(axis=0))  # gauge: Qᵀ R̄ = 0
    C0 = np.einsum("nak,kd->nad", R0 - Rbar0[None], pb.Q)
    s_R = float(np.sqrt(np.mean(Rbar0**2))) or pb.sigma
    s_C = float(np.sqrt(np.mean(C0**2))) or s_R
    deg1 = pb.Q.shape[1]

    xs, x0, lbx, ubx, names = [], [], [], [], []
    g, lbg, ubg = [], [], []
    resid = []
    Rdbg = []
    prior = []

    def var(name, size, init, lo=-np.inf, hi=np.inf):
        v = Sym.sym(name, size)
        xs.append(v)
        names.append(name)
        x0.append(np.broadcast_to(np.asarray(init, float).ravel(), (size,)))
        lbx.append(np.broadcast_to(np.asarray(lo, float).ravel(), (size,)))
        ubx.append(np.broadcast_to(np.asarray(hi, float).ravel(), (size,)))
        return v

    max_err = 0.0
    zvars = []
    Rbar0 = Rbar0 + np.einsum("kd,ad->ak", pb.Q, C0[0])  # absorbs run 0's polynomial
    Rbar = var("Rbar", A * K, (Rbar0 / s_R).ravel())
    Rbar_m = ca.reshape(Rbar, K, A)  # column h = axle h (column-major)
    # Gauge: R̄ and the nuisances are defined up to a common polynomial; run 0's
    # nuisances are fixed at zero (cheaper for the KKT solver than Qᵀ R̄ = 0, same value).
    if Jb:
        u0, v0 = pb.body_states(theta0[None, :, :Jb])
        u0, v0 = u0[0], v0[0]
    for i in range(n):
        zlo = (pb.lower[i] / ref[i])[free]
        zhi = (pb.upper[i] / ref[i])[free]
        z = var(f"z{i}", nf, (theta0[i] / ref[i])[free], zlo, zhi)
        zvars.append(z)
        zz = [None, None, None]
        k_free = 0
        for j in range(3):
            if free[j]:
                zz[j] = z[k_free]
                k_free += 1
        prior.append((z - (pb.prior_mean[i] / ref[i])[free]) * (ref[i] / pb.prior_sd[i])[free])
        ex = speed_expansion(pb, i, cheb_degree)
        max_err = max(max_err, ex["err_base"] / pb.sigma, ex.get("err_weights", 0.0))
        ycheb = (2 * zz[2] - ex["xi_lo"] - ex["xi_hi"]) / (ex["xi_hi"] - ex["xi_lo"])
        Tv = [Sym(1), ycheb]
        for _ in range(cheb_degree - 1):
            Tv.append(2 * ycheb * Tv[-1] - Tv[-2])
        Tvec = ca.vertcat(*Tv[: cheb_degree + 1])  # (D+1,)
        Cb = ex["Cb"]  # (D+1, A, K)
        # R (K, A) column-major = vec over (h, k): rows h*K + k
        Cb_mat = Cb.transpose(1, 2, 0).reshape(A * K, cheb_degree + 1)
        R = ca.reshape(ca.mtimes(ca.DM(Cb_mat), Tvec), K, A)
        if Jb:
            taps = ex["taps"]  # (A, K, T)
            W = ex["W"]  # (D+1, A, K, T)
            Nb = int(taps.max()) + 1
            su = np.maximum(np.sqrt(np.mean(u0[i][:, :Nb] ** 2, axis=-1)), 1e-12)
            sv = np.maximum(np.sqrt(np.mean(v0[i][:, :Nb] ** 2, axis=-1)), 1e-12)
            f_i = pb.body_force[i][:, :Nb]
            sf = np.maximum(np.sqrt(np.mean(f_i**2, axis=-1)), 1e-12)
            m_ref = ref[i, :Jb]
            a0 = f_i - pb.body_c[:, None] * v0[i][:, :Nb] - pb.body_k[:, None] * u0[i][:, :Nb]
            a0 = a0 / (theta0[i, :Jb, None])
            sa = np.maximum(np.sqrt(np.mean(a0**2, axis=-1)), 1e-12)
            dt = pb.dt_body
            states = []
            for j in range(Jb):
                lo0 = np.full(Nb, -np.inf)
                hi0 = np.full(Nb, np.inf)
                lo0[0] = hi0[0] = 0.0
                U = var(f"u{i}_{j}", Nb, u0[i][j, :Nb] / su[j], lo0, hi0)
                V = var(f"v{i}_{j}", Nb, v0[i][j, :Nb] / sv[j], lo0, hi0)
                Aa = var(f"a{i}_{j}", Nb, a0[j] / sa[j])
                m_j = zz[j] * m_ref[j]
                g.append(
                    (
                        m_j * sa[j] * Aa
                        + pb.body_c[j] * sv[j] * V
                        + pb.body_k[j] * su[j] * U
                        - f_i[j]
                    )
                    / sf[j]
                )
                asum = sa[j] * (Aa[:-1] + Aa[1:])
                g.append(
                    (su[j] * (U[1:] - U[:-1]) - dt * sv[j] * V[:-1] - dt * dt / 4 * asum) / su[j]
                )
                g.append((sv[j] * (V[1:] - V[:-1]) - dt / 2 * asum) / sv[j])
                lbg += [np.zeros(Nb), np.zeros(Nb - 1), np.zeros(Nb - 1)]
                ubg += [np.zeros(Nb), np.zeros(Nb - 1), np.zeros(Nb - 1)]
                states.append((U, V))
            for h in range(A):
                bh = sum(
                    pb.Pc[h, j] * sv[j] * states[j][1] + pb.Pk[h, j] * su[j] * states[j][0]
                    for j in range(Jb)
                )  # (Nb,) body part of axle h at the body samples
                if lift_body:
                    # the body part as variables: each residual then touches T of them
                    # instead of 4 T states (a sparser KKT system)
                    sb = (
                        float(
                            np.sqrt(
                                np.mean(
                                    np.asarray(
                                        sum(
                                            pb.Pc[h, j] * v0[i][j, :Nb]
                                            + pb.Pk[h, j] * u0[i][j, :Nb]
                                            for j in range(Jb)
                                        )
                                    )
                                    ** 2
                                )
                            )
                        )
                        or 1.0
                    )
                    b0 = sum(
                        pb.Pc[h, j] * v0[i][j, :Nb] + pb.Pk[h, j] * u0[i][j, :Nb] for j in range(Jb)
                    )
                    Bv = var(f"b{i}_{h}", Nb, b0 / sb)
                    g.append((bh - sb * Bv) / sb)
                    lbg.append(np.zeros(Nb))
                    ubg.append(np.zeros(Nb))
                    bh = sb * Bv
                # sparse (K (D+1)) × Nb operator: row d*K + k holds W[d, h, k, :] at taps[h, k]
                rows = (
                    np.arange(cheb_degree + 1)[:, None, None] * K + np.arange(K)[None, :, None]
                ) + 0 * taps[h][None]
                cols = np.broadcast_to(taps[h][None], rows.shape)
                Wsp = ca.DM.triplet(
                    rows.ravel().tolist(),
                    cols.ravel().tolist(),
                    ca.DM(W[:, h].ravel()),
                    (cheb_degree + 1) * K,
                    Nb,
                )
                Y = ca.reshape(ca.mtimes(Wsp, bh), K, cheb_degree + 1)
                R[:, h] = R[:, h] + ca.mtimes(Y, Tvec)
        if i == 0:
            C = ca.DM.zeros(deg1 * A)
        else:
            C = var(f"c{i}", deg1 * A, ((C0[i] - C0[0]) / s_C).ravel())
        C_m = ca.reshape(C, deg1, A)
        expr = ca.vec((R - s_R * Rbar_m - s_C * ca.mtimes(pb.Q, C_m)) / pb.sigma)
        if lifted:
            # Residuals as variables tied by equality constraints: the objective's
            # Hessian is then the identity, and the Lagrangian's stays sparse (no
            # clique over every grid point of every run through the mean profile).
            E0 = (pb.project(R0[i] - R0.mean(axis=0)) / pb.sigma).ravel()
            E = var(f"e{i}", A * K, E0)
            g.append(expr - E)
            lbg.append(np.zeros(A * K))
            ubg.append(np.zeros(A * K))
            resid.append(E)
        else:
            resid.append(expr)
        Rdbg.append(ca.vec(R))
    for j in range(pb.n_anchor):  # batch mean of each scaled mass = 1 (site mean)
        g.append(sum(zvars[i][j] for i in range(n)) / n - 1)
        lbg.append(np.zeros(1))
        ubg.append(np.zeros(1))
    x = ca.vertcat(*xs)
    r_data = ca.vertcat(*resid)
    r_prior = ca.vertcat(*prior)
    f = 0.5 * (ca.sumsqr(r_data) + ca.sumsqr(r_prior))
    gg = ca.vertcat(*g)
    opts = {
        "ipopt.print_level": print_level,
        "print_time": 0,
        "ipopt.max_iter": max_iter,
        "ipopt.tol": tol,
        "ipopt.linear_solver": linear_solver,
        "ipopt.sb": "yes",
        "ipopt.mumps_pivot_order": 7,
        **(extra_ipopt or {}),
    }
    if hessian == "limited-memory":
        opts["ipopt.hessian_approximation"] = "limited-memory"
    elif hessian == "gauss-newton":
        r_all = ca.vertcat(r_data, r_prior)
        Jr = ca.jacobian(r_all, x)
        p = Sym.sym("p", 0)
        lam_f = Sym.sym("lam_f")
        lam_g = Sym.sym("lam_g", gg.shape[0])
        H = lam_f * ca.mtimes(Jr.T, Jr)
        opts["hess_lag"] = ca.Function(
            "hess_gn",
            [x, p, lam_f, lam_g],
            [ca.triu(H)],
            ["x", "p", "lam_f", "lam_g"],
            ["triu_hess_gamma_x_x"],
        )
    elif hessian != "exact":
        raise ValueError(f"unknown hessian {hessian!r}")
    history = []
    t_solve = [0.0]

    class _Iter(ca.Callback):
        def __init__(self, nx, ng):
            ca.Callback.__init__(self)
            self.nx, self.ng = nx, ng
            self.construct("iter_cb", {})

        def get_n_in(self):
            return ca.nlpsol_n_out()

        def get_n_out(self):
            return 1

        def get_name_in(self, i):
            return ca.nlpsol_out(i)

        def get_name_out(self, i):
            return "ret"

        def get_sparsity_in(self, i):
            name = ca.nlpsol_out(i)
            if name == "f":
                return ca.Sparsity.scalar()
            if name in ("x", "lam_x"):
                return ca.Sparsity.dense(self.nx)
            if name in ("g", "lam_g"):
                return ca.Sparsity.dense(self.ng)
            return ca.Sparsity(0, 0)

        def eval(self, arg):
            history.append((time.perf_counter() - t_solve[0], float(arg[1])))
            return [0]

    cb = _Iter(x.shape[0], gg.shape[0])
    opts["iteration_callback"] = cb
    if _debug:
        return ca.Function("dbg", [x], [f, gg, r_data, ca.vertcat(*Rdbg)]), np.concatenate(x0)
    solver = ca.nlpsol("calib", "ipopt", {"x": x, "f": f, "g": gg}, opts)
    build_s = time.perf_counter() - t_build
    t_solve[0] = time.perf_counter()
    sol = solver(
        x0=np.concatenate(x0),
        lbx=np.concatenate(lbx),
        ubx=np.concatenate(ubx),
        lbg=np.concatenate(lbg),
        ubg=np.concatenate(ubg),
    )
    solve_s = time.perf_counter() - t_solve[0]
    stats = solver.stats()
    xsol = np.asarray(sol["x"]).ravel()
    # unpack the properties
    theta = theta0.copy()
    offs = np.cumsum([0] + [int(v.shape[0]) for v in xs])
    for i in range(n):
        k = names.index(f"z{i}")
        theta[i, free] = xsol[offs[k] : offs[k + 1]] * ref[i, free]
    status = stats.get("return_status", "")
    best = []
    for s_, f_ in history:
        best.append((s_, min(f_, best[-1][1]) if best else f_))
    return theta, {
        "objective": float(sol["f"]),
        "converged": bool(stats.get("success", False)),
        "history": best,
        "evaluations": int(stats.get("n_call_nlp_f", 0)),
        "iterations": int(stats.get("iter_count", 0)),
        "status": status,
        "seconds": solve_s + build_s,
        "solve_seconds": solve_s,
        "build_seconds": build_s,
        "n_variables": int(x.shape[0]),
        "n_constraints": int(gg.shape[0]),
        "speed_expansion_error": max_err,
        "timings": {k: round(v, 3) for k, v in stats.items() if k.startswith("t_wall")},
    }


def ipopt_condensed(
    problem: CalibrationProblem,
    start=None,
    max_iter: int = 300,
    tol: float = 1e-8,
    print_level: int = 0,
    acceptable_tol: float = 1e-4,
):
    """IPOPT on the condensed problem: the states, mean profile and nuisances eliminated.

    The unknowns are the scaled local properties only; the objective, its exact gradient
    and a Gauss-Newton Hessian JᵀJ come from the condensed residuals of
    :meth:`CalibrationProblem.residuals` (analytic Jacobian) through CasADi callbacks.

    ``acceptable_tol`` is IPOPT's: it stops once the scaled NLP error has stayed below it
    for 15 iterations. The fleet's APs never agree exactly (a large-residual problem), so
    with a Gauss-Newton Hessian the dual infeasibility falls only linearly after the
    properties have stopped moving: on a second vehicle (``problems/blind-test-coach.toml``)
    4 of 6 batches hit 100 iterations (and 300) short of ``tol``; with 1e-4 they stop at
    63-111 iterations with the same properties to 2e-7 relative (the blind test's batches
    unchanged to 5e-11). Hence also ``max_iter`` 300: a limit, not a cost, where the stop
    comes earlier.

    Returns
    -------
    theta : ndarray (n, 3)
    report : dict
    """
    import casadi as ca

    pb = problem
    free = pb.free
    n, nf = pb.n_runs, int(free.sum())
    ref = pb.theta_ref
    theta0 = pb.anchored_if_asked(np.asarray(start if start is not None else pb.start(), float))
    cache = {}
    history = []
    t0 = time.perf_counter()

    def theta_of(z):
        th = theta0.copy()
        th[:, free] = np.asarray(z).reshape(n, nf) * ref[:, free]
        return th

    def evaluate(z, need_jac):
        key = (np.asarray(z).tobytes(), need_jac)
        if key not in cache:
            if len(cache) > 8:
                cache.clear()
            if need_jac:
                r, J = pb.residuals(theta_of(z), jacobian=True)
                cache[key] = (r, J * ref[:, free].ravel()[None, :])
            else:
                cache[key] = (pb.residuals(theta_of(z)), None)
        return cache[key]

    N = n * nf

    class Hess(ca.Callback):
        def __init__(self):
            ca.Callback.__init__(self)
            self.construct("gn_hess", {})

        def get_n_in(self):
            return 4

        def get_n_out(self):
            return 1

        def get_name_in(self, i):
            return ("x", "p", "lam_f", "lam_g")[i]

        def get_name_out(self, i):
            return "triu_hess_gamma_x_x"

        def get_sparsity_in(self, i):
            return [
                ca.Sparsity.dense(N),
                ca.Sparsity(0, 0),
                ca.Sparsity.scalar(),
                ca.Sparsity.dense(pb.n_anchor),
            ][i]

        def get_sparsity_out(self, i):
            return ca.Sparsity.upper(N)

        def eval(self, arg):
            z = np.asarray(arg[0]).ravel()
            _, J = evaluate(z, True)
            H = float(arg[2]) * (J.T @ J)
            return [ca.triu(ca.DM(H))]

    class Grad(ca.Callback):
        def __init__(self):
            ca.Callback.__init__(self)
            self.construct("grad_f", {})

        def get_n_in(self):
            return 2

        def get_n_out(self):
            return 2

        def get_name_in(self, i):
            return ("x", "p")[i]

        def get_name_out(self, i):
            return ("f", "grad_f_x")[i]

        def get_sparsity_in(self, i):
            return [ca.Sparsity.dense(N), ca.Sparsity(0, 0)][i]

        def get_sparsity_out(self, i):
            return [ca.Sparsity.scalar(), ca.Sparsity.dense(N)][i]

        def eval(self, arg):
            z = np.asarray(arg[0]).ravel()
            r, J = evaluate(z, True)
            return [0.5 * float(r @ r), J.T @ r]

    class Obj(ca.Callback):
        def __init__(self):
            ca.Callback.__init__(self)
            self.construct("f", {})

        def get_n_in(self):
            return 1

        def get_n_out(self):
            return 1

        def get_sparsity_in(self, i):
            return ca.Sparsity.dense(N)

        def get_sparsity_out(self, i):
            return ca.Sparsity.scalar()

        def eval(self, arg):
            r, _ = evaluate(np.asarray(arg[0]).ravel(), False)
            f = 0.5 * float(r @ r)
            history.append((time.perf_counter() - t0, f))
            return [f]

        def has_jacobian(self):
            return True

        def get_jacobian(self, name, inames, onames, opts):
            self._jac = Jac(name, opts)
            return self._jac

    class Jac(ca.Callback):
        def __init__(self, name, opts):
            ca.Callback.__init__(self)
            self.construct(name, opts)

        def get_n_in(self):
            return 2

        def get_n_out(self):
            return 1

        def get_sparsity_in(self, i):
            return [ca.Sparsity.dense(N), ca.Sparsity.scalar()][i]

        def get_sparsity_out(self, i):
            return ca.Sparsity.dense(1, N)

        def eval(self, arg):
            r, J = evaluate(np.asarray(arg[0]).ravel(), True)
            return [ca.DM(J.T @ r).T]

    obj, grad, hess = Obj(), Grad(), Hess()
    x = ca.MX.sym("z", N)
    g = []
    for j in range(pb.n_anchor):
        g.append(ca.sum1(x[j::nf]) / n - 1)
    gg = ca.vertcat(*g) if g else ca.MX(0, 1)
    solver = ca.nlpsol(
        "calib_condensed",
        "ipopt",
        {"x": x, "f": obj(x), "g": gg},
        {
            "grad_f": grad,
            "hess_lag": hess,
            "ipopt.print_level": print_level,
            "print_time": 0,
            "ipopt.max_iter": max_iter,
            "ipopt.tol": tol,
            "ipopt.acceptable_tol": acceptable_tol,
            "ipopt.sb": "yes",
        },
    )
    z0 = (theta0 / ref)[:, free].ravel()
    sol = solver(
        x0=z0,
        lbx=(pb.lower / ref)[:, free].ravel(),
        ubx=(pb.upper / ref)[:, free].ravel(),
        lbg=np.zeros(pb.n_anchor),
        ubg=np.zeros(pb.n_anchor),
    )
    stats = solver.stats()
    best = []
    for s_, f_ in history:
        best.append((s_, min(f_, best[-1][1]) if best else f_))
    return theta_of(np.asarray(sol["x"]).ravel()), {
        "objective": float(sol["f"]),
        "converged": bool(stats.get("success", False)),
        "history": best,
        "evaluations": int(stats.get("n_call_nlp_f", 0)),
        "iterations": int(stats.get("iter_count", 0)),
        "status": stats.get("return_status", ""),
        "seconds": time.perf_counter() - t0,
    }
