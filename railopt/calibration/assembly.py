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

    n, nx = nlp.n, nlp.xl.size
    body = body_jac = g_run = h_run = None
    if nlp.J:
        body, body_jac, g_run, h_run = nlp.body_functions()
    e_run, jac_run, curv_run = nlp.run_functions(body, body_jac)
    X = ca.MX.sym("x", nx * n)
    Xr, D = ca.reshape(X, nx, n), ca.DM(nlp.D)
    _, f = _objective(nlp, Xr, e_run.map(n)(Xr, D))
    E, G = jac_run.map(n)(Xr, D)  # (A·K, n), (A·K, nx·n)
    E, f_g, grad = _gradient(nlp, Xr, E, G)
    grad_f = ca.Function(
        "grad_f", [X, ca.MX.sym("p", 0)], [f_g, grad], ["x", "p"], ["f", "grad_f_x"]
    )
    gg, jac = _constraints(nlp, X, Xr, D, g_run)
    jac_g = ca.Function("jac_g", [X, ca.MX.sym("p", 0)], [gg, jac], ["x", "p"], ["g", "jac_g_x"])
    lf, lg = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", gg.shape[0])
    H = _hessian(nlp, G, gram_blas)
    if curvature:
        H += _block_diagonal(curv_run.map(n)(Xr, D, E), n, nx, nx)
    H = lf * H
    if g_run is not None and (ng := g_run.size1_out(0)):
        H += _block_diagonal(h_run.map(n)(Xr, D, ca.reshape(lg[: n * ng], ng, n)), n, nx, nx)
    hess_lag = ca.Function(
        "hess_lag",
        [X, ca.MX.sym("p", 0), lf, lg],
        [ca.triu(H)],
        ["x", "p", "lam_f", "lam_g"],
        ["triu_hess_gamma_x_x"],
    )
    return X, f, gg, {"grad_f": grad_f, "jac_g": jac_g, "hess_lag": hess_lag}


def _objective(nlp: ConstrainedNLP, Xr, E):
    """The residuals (the projected APs less their mean over runs, module doc of
    :mod:`.constrained`) and the objective with the priors."""
    import casadi as ca

    centre, weight = nlp.prior()
    E = E - ca.repmat(ca.sum2(E) / nlp.n, 1, nlp.n)
    Z = Xr[: nlp.nf, :]
    return E, 0.5 * (ca.sumsqr(E) + ca.sumsqr((Z - ca.DM(centre)) * ca.DM(weight)))


def _gradient(nlp: ConstrainedNLP, Xr, E, G):
    """Residuals, objective and gradient: G_iᵀ e_i per run (the mean's own derivative
    sums to zero over the runs) plus the priors'."""
    import casadi as ca

    n, nx, nf = nlp.n, nlp.xl.size, nlp.nf
    E, f = _objective(nlp, Xr, E)
    spread = ca.DM(ca.sparsify(ca.DM(np.kron(np.eye(n), np.ones((1, nx))))))
    grad = ca.sum1(G * ca.mtimes(E, spread)).T
    centre, weight = nlp.prior()
    prior = (Xr[:nf, :] - ca.DM(centre)) * ca.DM(weight**2)
    return E, f, grad + ca.vec(ca.vertcat(prior, ca.MX(nx - nf, n)))


def _constraints(nlp: ConstrainedNLP, X, Xr, D, g_run):
    """The continuity at every node (block diagonal Jacobian) and the anchoring."""
    import casadi as ca

    n, nx, pb = nlp.n, nlp.xl.size, nlp.pb
    g, jac = [], []
    if g_run is not None and (ng := g_run.size1_out(0)):
        Gv, Jg = g_run.map(n)(Xr, D)
        g.append(ca.vec(Gv))
        jac.append(_block_diagonal(Jg, n, ng, nx))
    if pb.n_anchor:  # batch mean of each scaled mass = 1 (linear)
        C = np.zeros((pb.n_anchor, nx * n))
        for j in range(pb.n_anchor):
            C[j, j::nx] = 1.0 / n
        g.append(ca.mtimes(ca.DM(C), X) - 1)
        jac.append(ca.DM(ca.sparsify(ca.DM(C))))
    if not g:
        return ca.MX(0, 1), ca.MX(0, nx * n)
    return ca.vertcat(*g), ca.vertcat(*jac)


def _hessian(nlp: ConstrainedNLP, G, gram_blas: str):
    """The Gauss-Newton part, (δ_ij − 1/n) G_iᵀ G_j over all runs' unknowns, and the
    priors'."""
    import casadi as ca

    n, nx, nf = nlp.n, nlp.xl.size, nlp.nf
    _, weight = nlp.prior()
    prior = np.zeros((nx, n))
    prior[:nf] = weight**2
    mask = np.kron(np.eye(n), np.ones((nx, nx))) - 1.0 / n
    return ca.mtimes(G.T, G, gram_blas) * ca.DM(mask) + ca.diag(ca.DM(prior.ravel(order="F")))
