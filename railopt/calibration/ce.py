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
    free, ref = problem.free, problem.theta_ref
    mu0 = problem.anchored_if_asked(
        np.asarray(start if start is not None else problem.start(), float)
    )
    run = _Search(problem, opt, (mu0 / ref)[:, free])
    converged, status, restarts = False, "max_restarts", 0
    for restart in range(opt.max_restarts + 1):
        restarts = restart
        f_before = run.best_f
        ended_by_rule = run.generations(progress)
        run.consider(run.mu)  # the mean itself is a candidate too
        run.mu = run.best_z.copy()
        improvement = (f_before - run.best_f) / max(abs(f_before), 1e-300)
        if restart > 0 and ended_by_rule and improvement < opt.restart_rtol:
            converged, status = True, "converged"
            break
    theta = ref.copy()
    theta[:, free] = run.best_z * ref[:, free]
    theta = problem.anchored_if_asked(theta)
    return CEResult(
        theta=theta,
        objective=run.best_f,
        converged=converged,
        evaluations=run.evals,
        generations=run.gens,
        restarts=restarts,
        seconds=time.perf_counter() - run.t0,
        history=run.history,
        status=status,
    )


@dataclass(eq=False)
class _Search:
    """The state of one Cross-Entropy search (:func:`cross_entropy`) in the free
    properties scaled by their reference: the sampling mean, the best point so far and
    the counts."""

    problem: CalibrationProblem
    opt: CEOptions
    mu: np.ndarray

    def __post_init__(self):
        pr, free, ref = self.problem, self.problem.free, self.problem.theta_ref
        self.rng = np.random.default_rng(self.opt.seed)
        self.lo, self.hi = (pr.lower / ref)[:, free], (pr.upper / ref)[:, free]
        self.sd0 = self.opt.init_sd * (pr.prior_sd / ref)[:, free]
        n, nf = self.mu.shape
        self.P = self.opt.population or max(200, 4 * 30 * nf)
        self.n_elite = max(int(round(self.opt.elite * self.P)), 2)
        self.full = np.array(ref[None], copy=True)
        self.t0 = time.perf_counter()
        self.best_z = self.mu.copy()
        self.best_f = float(self.evaluate(self.best_z[None])[0])
        self.history = [(0.0, self.best_f)]
        self.evals, self.gens = 1, 0

    def anchored(self, z):
        """Scaled points ``z`` (P, n, nf) as full property arrays, and scaled again, with
        the problem's anchoring applied."""
        free, ref = self.problem.free, self.problem.theta_ref
        th = np.repeat(self.full, len(z), axis=0)
        th[:, :, free] = z * ref[None][:, :, free]
        th = self.problem.anchored_if_asked(th)
        return th, (th / ref[None])[:, :, free]

    def evaluate(self, z):
        return self.problem.objective(self.anchored(z)[0])

    def consider(self, z) -> None:
        """Evaluate one scaled point; keep it if it is the best so far."""
        f = float(self.evaluate(z[None])[0])
        self.evals += 1
        if f < self.best_f:
            self.best_f, self.best_z = f, z.copy()

    def generations(self, progress=None) -> bool:
        """Generations from the current mean at the initial spread until the spread falls
        below ``tol`` of it (True) or ``max_generations`` pass (False)."""
        opt, n, nf = self.opt, *self.mu.shape
        sd = self.sd0.copy()
        for _ in range(opt.max_generations):
            z = self.mu[None] + sd[None] * self.rng.standard_normal((self.P, n, nf))
            z = self.anchored(np.clip(z, self.lo[None], self.hi[None]))[1]
            f = self.evaluate(z)
            self.evals += self.P
            self.gens += 1
            order = np.argsort(f)
            elite = z[order[: self.n_elite]]
            if f[order[0]] < self.best_f:
                self.best_f = float(f[order[0]])
                self.best_z = z[order[0]].copy()
            self.mu = opt.alpha * elite.mean(axis=0) + (1 - opt.alpha) * self.mu
            sd = opt.alpha * elite.std(axis=0) + (1 - opt.alpha) * sd
            self.history.append((time.perf_counter() - self.t0, self.best_f))
            if progress is not None:
                progress(self.gens, self.best_f)
            if np.all(sd < opt.tol * self.sd0):
                return True
        return False
