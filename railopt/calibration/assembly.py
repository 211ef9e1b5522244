"""The Newmark-constrained NLP's global derivatives, assembled from its per-run template.

Every run of :class:`~railopt.calibration.constrained.ConstrainedNLP` is one SX template
mapped over the runs (``Function.map``); the functions here generate the template's exact
sparse Jacobian and Lagrangian Hessian once, map them, and assemble the global sparse
Jacobian and (upper) Hessian from the mapped nonzeros by one fixed permutation /
summation matrix, as IPOPT's ``jac_g`` and ``hess_lag``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .constrained import ConstrainedNLP

#: Declare the mean profile's Hessian block dense (:func:`_hessian_map`): slower here
#: (module doc, where the time goes), needed when many per-run unknowns touched it.
DENSE_RBAR = False


def _derivatives(nlp: ConstrainedNLP, funcs, exact: bool = True):
    """The template's derivatives: constraint Jacobian, gradient, Lagrangian Hessian.

    Given z, the residuals are linear in every other variable (the node states through
    the Newmark steps, R̄) and so are the constraints: outside the rows and columns of z
    the Hessian of L = λ_f f + λᵀg is λ_f JᵀJ of the residuals (their Jacobian in R̄ is
    −s_R/σ P⊥, and P⊥ J = J: the R̄ block itself is global, :func:`_hessian_map`), and
    the rows of z are ∂/∂z of the gradient of L (forward over reverse). ``exact=False``:
    the Gauss-Newton λ_f JᵀJ (with the priors) everywhere instead.
    """
    import casadi as ca

    x, rbar, d, g, r, f = funcs
    pb, nf, nR = nlp.pb, nlp.nf, nlp.nR
    w = ca.vertcat(x, rbar)
    lam_f, lam = ca.SX.sym("lam_f"), ca.SX.sym("lam", g.shape[0])
    grad = ca.gradient(f, w)
    Jo = ca.jacobian(r, x[nf:] if exact else x)
    Jr = -nlp.s_R / pb.sigma * Jo
    Hoo = ca.blockcat([[ca.mtimes(Jo.T, Jo), Jr.T], [Jr, ca.SX(nR, nR)]])
    if not exact:
        prior = ca.diag(ca.vertcat(nlp.dl.view(d, "prior_w") ** 2, ca.SX.zeros(x.shape[0] - nf)))
        Hoo[: x.shape[0], : x.shape[0]] += prior
        return ca.jacobian(g, x), grad, lam_f * Hoo, lam_f, lam
    Hz = ca.jacobian(lam_f * grad + ca.gradient(ca.dot(lam, g), w), x[:nf]).T
    H = ca.blockcat([[Hz[:, :nf], Hz[:, nf:]], [Hz[:, nf:].T, lam_f * Hoo]])
    return ca.jacobian(g, x), grad, H, lam_f, lam


def _jacobian_map(nlp: ConstrainedNLP, jac, ng: int):
    """Global constraint-Jacobian sparsity, the order of its mapped nonzeros, the constant
    nonzeros of the anchoring rows."""
    import casadi as ca

    r, c = (np.asarray(a, int) for a in jac.sparsity().get_triplet())
    n, nrun, pb = nlp.n, nlp.xl.size, nlp.pb
    rows = (r[:, None] + ng * np.arange(n)[None, :]).ravel(order="F")
    cols = nlp.col_map()[c].ravel(order="F")
    consts = []
    zsl = nlp.xl.slices["z"][0]
    for j in range(pb.n_anchor):  # batch mean of each scaled mass = 1 (linear)
        rows = np.append(rows, np.full(n, n * ng + j))
        cols = np.append(cols, nlp.nR + np.arange(n) * nrun + zsl.start + j)
        consts.append(np.full(n, 1.0 / n))
    order = np.lexsort((rows, cols))
    sp = ca.Sparsity.triplet(
        n * ng + pb.n_anchor, nlp.nR + n * nrun, rows[order].tolist(), cols[order].tolist()
    )
    return sp, order, np.concatenate(consts) if consts else np.zeros(0)


def _hessian_map(nlp: ConstrainedNLP, H, dense_rbar: bool):
    """Global upper-Hessian sparsity and the summation matrix of the mapped nonzeros and
    λ_f (the last input: the mean profile's block, the same in every iteration)."""
    import casadi as ca
    from scipy import sparse

    pb, n, nR = nlp.pb, nlp.n, nlp.nR
    nx = nR + n * nlp.xl.size
    r, c = (np.asarray(a, int) for a in H.sparsity().get_triplet())
    cm = nlp.col_map()
    R, C = cm[r].ravel(order="F"), cm[c].ravel(order="F")
    src = np.flatnonzero(R <= C)  # the full local block, its upper half globally
    R, C = R[src], C[src]
    # ½ Σ_i |P⊥_i (R_i − s_R R̄)|²/σ² in R̄: (s_R/σ)² (n I − (n − 1) P), P the projection
    # onto each axle's polynomials (run 0 is not projected: its nuisances are the gauge)
    P = np.kron(np.eye(nlp.A), pb.Q @ pb.Q.T)
    block = (nlp.s_R / pb.sigma) ** 2 * (n * np.eye(nR) - (n - 1) * P)
    if not dense_rbar:  # the per-axle blocks only
        block = block * np.kron(np.eye(nlp.A), np.ones((nlp.K, nlp.K)))
    rb_r, rb_c = np.nonzero(np.triu(np.ones((nR, nR)) if dense_rbar else block))
    # dense_rbar: R̄ as one dense block (zeros between the axles) so that the KKT
    # ordering eliminates it last instead of joining the runs early through it
    n_in = len(r) * n + 1
    R, C = np.concatenate([R, rb_r]), np.concatenate([C, rb_c])
    src = np.concatenate([src, np.full(len(rb_r), n_in - 1)])
    vals = np.concatenate([np.ones(len(src) - len(rb_r)), block[rb_r, rb_c]])
    key, inv = np.unique(C * nx + R, return_inverse=True)  # column-major order
    Cu, Ru = np.divmod(key, nx)
    sp = ca.Sparsity.triplet(nx, nx, Ru.tolist(), Cu.tolist())
    M = sparse.csc_matrix((vals, (inv, src)), shape=(len(key), n_in))
    return sp, M


def _dm_sparse(M):
    """A scipy sparse matrix as a CasADi DM."""
    import casadi as ca

    M = M.tocsc()
    sp = ca.Sparsity(M.shape[0], M.shape[1], M.indptr.tolist(), M.indices.tolist())
    return ca.DM(sp, M.data)


def _nlp_functions(nlp: ConstrainedNLP, dense_rbar: bool = DENSE_RBAR, exact: bool = True):
    """The global NLP in MX: x, f, g and IPOPT's grad_f, jac_g, hess_lag Functions."""
    import casadi as ca

    pb, n, nrun, nR = nlp.pb, nlp.n, nlp.xl.size, nlp.nR
    funcs = nlp.template()
    xs, rbar, d, g, r, f = funcs
    ng = g.shape[0]
    jac, grad, H, lam_f, lam = _derivatives(nlp, funcs, exact)
    sp_j, order_j, const_j = _jacobian_map(nlp, jac, ng)
    sp_h, M_h = _hessian_map(nlp, H, dense_rbar)
    args = [xs, rbar, d]
    # g apart from f: the constraints need the Newmark steps only, not the taps
    Fg = ca.Function("g_run", args, [g]).map(n)
    Ff = ca.Function("f_run", args, [f]).map(n)
    Fj = ca.Function("jac_run", args, [jac.nz[:]]).map(n)
    Fd = ca.Function("grad_run", args, [f, grad]).map(n)
    Fh = ca.Function("hess_run", [*args, lam_f, lam], [H.nz[:]]).map(n)

    X, Pm = ca.MX.sym("x", nR + n * nrun), ca.MX.sym("p", 0)
    Xr, Rb, D = ca.reshape(X[nR:], nrun, n), X[:nR], ca.DM(nlp.D)
    z_all = Xr[nlp.xl.slices["z"][0], :]
    anchor = [ca.sum2(z_all[j, :]) / n - 1 for j in range(pb.n_anchor)]
    gg = ca.vertcat(ca.vec(Fg(Xr, Rb, D)), *anchor)
    f_val, G = Fd(Xr, Rb, D)
    grad_f = ca.Function(
        "grad_f",
        [X, Pm],
        [ca.sum2(f_val), ca.vertcat(ca.sum2(G[nrun:, :]), ca.vec(G[:nrun, :]))],
        ["x", "p"],
        ["f", "grad_f_x"],
    )
    nz_j = ca.vertcat(ca.vec(Fj(Xr, Rb, D)), ca.DM(const_j))
    jac_g = ca.Function(
        "jac_g", [X, Pm], [gg, ca.MX(sp_j, nz_j[order_j.tolist()])], ["x", "p"], ["g", "jac_g_x"]
    )
    lf, lg = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", gg.shape[0])
    h_runs = ca.vec(Fh(Xr, Rb, D, lf, ca.reshape(lg[: n * ng], ng, n)))
    nz_h = ca.mtimes(_dm_sparse(M_h), ca.vertcat(h_runs, lf))
    hess_lag = ca.Function(
        "hess_lag",
        [X, Pm, lf, lg],
        [ca.MX(sp_h, nz_h)],
        ["x", "p", "lam_f", "lam_g"],
        ["triu_hess_gamma_x_x"],
    )
    return X, ca.sum2(Ff(Xr, Rb, D)), gg, {"grad_f": grad_f, "jac_g": jac_g, "hess_lag": hess_lag}
