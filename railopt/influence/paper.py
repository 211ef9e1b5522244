"""Eq 18 (derived) and the paper's Matrix Method on its own."""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from .references import MovingReference
from .regularise import _fit
from .routes import _build_raw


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
