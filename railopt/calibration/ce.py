"""Cross-Entropy optimisation of the calibration problem (paper Section 4).

A Gaussian with independent components over all free local unknowns (3·n_b for the
carriage: m_v, I_v, v of every run), in the scaled variables z = θ / θ_ref:

1. draw a population (clipped to the box) and evaluate it in one vectorised call of
   :meth:`CalibrationProblem.objective`;
2. keep the best ``elite`` fraction (10 %, as the paper) and move the mean and standard
   deviation towards the elite's, with smoothing ``alpha`` (the paper does not smooth;
   smoothing avoids the premature collapse of σ that a 10 % elite of a few hundred
   samples in ~150 dimensions otherwise shows);
3. a run of generations ends when every σ has fallen below ``tol`` times its initial value
   (convergence rule), or after ``max_generations``;
4. restarts (as the paper) keep the mean and reset σ to its initial value; the search
   stops when a restart improves the best objective by less than ``restart_rtol``
   (relative), or after ``max_restarts``.

With ``anchor_masses`` every sample is anchored (each mass scaled so that its batch
mean is the site mean, see :mod:`.problem`) before it is evaluated, so CE searches the
same set as the gradient solvers. The result is the best sample seen; ``converged``
means the last restart ended by the σ rule and did not improve the best value (so
more restarts would not help).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .problem import CalibrationProblem


@dataclass(frozen=True)
class CEOptions:
    """Settings of the Cross-Entropy search (see module doc)."""

    population: int | None = None  # default: max(200, 30 × unknowns per run × 4)
    elite: float = 0.10
    alpha: float = 0.7
    tol: float = 0.02
    max_generations: int = 150
    max_restarts: int = 3
    restart_rtol: float = 1e-4
    init_sd: float = 1.0  # initial σ in prior standard deviations
    seed: int = 0


@dataclass(frozen=True)
class CEResult:
    theta: np.ndarray
    objective: float
    converged: bool
    evaluations: int
    generations: int
    restarts: int
    seconds: float
    history: list
    status: str


def cross_entropy(
    problem: CalibrationProblem, options: CEOptions | None = None, start=None, progress=None
) -> CEResult:
    """Minimise the calibration objective by Cross-Entropy.

    Parameters
    ----------
    problem : CalibrationProblem
    options : CEOptions
    start : ndarray (n, 3), optional
        Initial mean (physical units); default the prior centre.
    progress : callable, optional
        Called as ``progress(generation, best_objective)`` after every generation.

    Returns
    -------
    CEResult
        ``history`` lists (seconds, best objective) per generation.
    """
    opt = options or CEOptions()
    rng = np.random.default_rng(opt.seed)
    free = problem.free
    ref = problem.theta_ref
    lo = (problem.lower / ref)[:, free]
    hi = (problem.upper / ref)[:, free]
    mu0 = problem.anchored_if_asked(
        np.asarray(start if start is not None else problem.start(), float)
    )
    mu = (mu0 / ref)[:, free]
    sd0 = opt.init_sd * (problem.prior_sd / ref)[:, free]
    n, nf = mu.shape
    P = opt.population or max(200, 4 * 30 * nf)
    n_elite = max(int(round(opt.elite * P)), 2)
    full = np.array(ref[None], copy=True)

    def anchored(z):
        th = np.repeat(full, len(z), axis=0)
        th[:, :, free] = z * ref[None][:, :, free]
        th = problem.anchored_if_asked(th)
        return th, (th / ref[None])[:, :, free]

    def evaluate(z):
        return problem.objective(anchored(z)[0])

    t0 = time.perf_counter()
    best_z = mu.copy()
    best_f = float(evaluate(best_z[None])[0])
    history = [(0.0, best_f)]
    evals, gens, restarts = 1, 0, 0
    converged = False
    status = "max_restarts"
    for restart in range(opt.max_restarts + 1):
        restarts = restart
        sd = sd0.copy()
        f_before = best_f
        ended_by_rule = False
        for _ in range(opt.max_generations):
            z = mu[None] + sd[None] * rng.standard_normal((P, n, nf))
            z = anchored(np.clip(z, lo[None], hi[None]))[1]
            f = evaluate(z)
            evals += P
            gens += 1
            order = np.argsort(f)
            elite = z[order[:n_elite]]
            if f[order[0]] < best_f:
                best_f = float(f[order[0]])
                best_z = z[order[0]].copy()
            mu = opt.alpha * elite.mean(axis=0) + (1 - opt.alpha) * mu
            sd = opt.alpha * elite.std(axis=0) + (1 - opt.alpha) * sd
            history.append((time.perf_counter() - t0, best_f))
            if progress is not None:
                progress(gens, best_f)
            if np.all(sd < opt.tol * sd0):
                ended_by_rule = True
                break
        # the mean itself is a candidate too
        f_mu = float(evaluate(mu[None])[0])
        evals += 1
        if f_mu < best_f:
            best_f, best_z = f_mu, mu.copy()
        mu = best_z.copy()
        improvement = (f_before - best_f) / max(abs(f_before), 1e-300)
        if restart > 0 and ended_by_rule and improvement < opt.restart_rtol:
            converged, status = True, "converged"
            break
    theta = ref.copy()
    theta[:, free] = best_z * ref[:, free]
    theta = problem.anchored_if_asked(theta)
    return CEResult(
        theta=theta,
        objective=best_f,
        converged=converged,
        evaluations=evals,
        generations=gens,
        restarts=restarts,
        seconds=time.perf_counter() - t0,
        history=history,
        status=status,
    )
