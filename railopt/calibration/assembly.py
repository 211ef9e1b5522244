"""The Newmark-constrained NLP's global functions, assembled from its per-run template.

Every run of :class:`~railopt.calibration.constrained.ConstrainedNLP` is one template
mapped over the runs (``Function.map``); the runs meet only in the mean over runs of
their projected APs. Here: the objective and constraints on all runs' unknowns, the
constraint Jacobian from the runs' SX Jacobians (block diagonal), and the Lagrangian
Hessian for IPOPT (``hess_lag``): Gauss-Newton in the residuals, exact in the
constraints (:mod:`.constrained`, Derivatives).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .constrained import ConstrainedNLP


def _block_diagonal(blocks, n: int, rows: int, cols: int):
    """An MX block-diagonal matrix from the horizontally stacked dense blocks
    ``blocks`` (rows, cols·n)."""
    import casadi as ca

    r = np.tile(np.arange(rows), cols * n)
    c = np.repeat(np.arange(cols * n), rows)
    r = r + rows * (c // cols)
    sp = ca.Sparsity.triplet(rows * n, cols * n, r.tolist(), c.tolist())
    return ca.MX(sp, ca.vec(blocks))  # column-major nonzeros: the blocks' own order


def nlp_functions(nlp: ConstrainedNLP, gram_blas: str = "classic", curvature: bool = True):
    """The global NLP in MX: x, f, g and IPOPT's ``grad_f``, ``jac_g`` and
    ``hess_lag`` Functions; ``gram_blas`` is CasADi's BLAS plugin for the Hessian's
    Gram matrix (``"reference"``: its own triple loop); ``curvature=False`` leaves the
    speed's curvature out of the Hessian (Gauss-Newton alone)."""
    import casadi as ca

    pb, n, nx, nf = nlp.pb, nlp.n, nlp.xl.size, nlp.nf
    body = body_jac = g_run = h_run = None
    if nlp.J:
        body, body_jac, g_run, h_run = nlp.body_functions()
    e_run, jac_run, curv_run = nlp.run_functions(body, body_jac)
    X = ca.MX.sym("x", nx * n)
    Xr, D = ca.reshape(X, nx, n), ca.DM(nlp.D)
    Z = Xr[:nf, :]
    centre, weight = nlp.prior()

    # residuals: the projected APs less their mean over runs (module doc of .constrained)
    def objective(E):
        E = E - ca.repmat(ca.sum2(E) / n, 1, n)
        return E, 0.5 * (ca.sumsqr(E) + ca.sumsqr((Z - ca.DM(centre)) * ca.DM(weight)))

    _, f = objective(e_run.map(n)(Xr, D))
    # its gradient: G_iᵀ e_i per run (the mean's own derivative sums to zero) + priors
    E, G = jac_run.map(n)(Xr, D)  # (A·K, n), (A·K, nx·n)
    E, f_g = objective(E)
    spread = ca.DM(ca.sparsify(ca.DM(np.kron(np.eye(n), np.ones((1, nx))))))
    grad = ca.sum1(G * ca.mtimes(E, spread)).T
    prior = np.zeros((nx, n))
    prior[:nf] = weight**2
    grad += ca.vec(ca.vertcat((Z - ca.DM(centre)) * ca.DM(prior[:nf]), ca.MX(nx - nf, n)))
    grad_f = ca.Function(
        "grad_f", [X, ca.MX.sym("p", 0)], [f_g, grad], ["x", "p"], ["f", "grad_f_x"]
    )
    g, jac = [], []
    ng = g_run.size1_out(0) if g_run is not None else 0
    if ng:
        Gv, Jg = g_run.map(n)(Xr, D)
        g.append(ca.vec(Gv))
        jac.append(_block_diagonal(Jg, n, ng, nx))
    if pb.n_anchor:  # batch mean of each scaled mass = 1 (linear)
        C = np.zeros((pb.n_anchor, nx * n))
        for j in range(pb.n_anchor):
            C[j, j::nx] = 1.0 / n
        g.append(ca.mtimes(ca.DM(C), X) - 1)
        jac.append(ca.DM(ca.sparsify(ca.DM(C))))
    gg = ca.vertcat(*g) if g else ca.MX(0, 1)
    jac_g = ca.Function(
        "jac_g",
        [X, ca.MX.sym("p", 0)],
        [gg, ca.vertcat(*jac) if jac else ca.MX(0, nx * n)],
        ["x", "p"],
        ["g", "jac_g_x"],
    )
    # Hessian: (δ_ij − 1/n) G_iᵀ G_j + the priors + Σ λ ∇²g per run
    lf, lg = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", gg.shape[0])
    mask = np.kron(np.eye(n), np.ones((nx, nx))) - 1.0 / n
    H = ca.mtimes(G.T, G, gram_blas) * ca.DM(mask) + ca.diag(ca.DM(prior.ravel(order="F")))
    if curvature:
        H += _block_diagonal(curv_run.map(n)(Xr, D, E), n, nx, nx)
    H = lf * H
    if ng:
        H += _block_diagonal(h_run.map(n)(Xr, D, ca.reshape(lg[: n * ng], ng, n)), n, nx, nx)
    hess_lag = ca.Function(
        "hess_lag",
        [X, ca.MX.sym("p", 0), lf, lg],
        [ca.triu(H)],
        ["x", "p", "lam_f", "lam_g"],
        ["triu_hess_gamma_x_x"],
    )
    return X, f, gg, {"grad_f": grad_f, "jac_g": jac_g, "hess_lag": hess_lag}
