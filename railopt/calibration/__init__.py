"""Fleet self-calibration (paper Section 4): per-run m_v, I_v and speed from off-bridge data.

Public API::

    calibrate(batch, method="ipopt", analysis="carriage", progress=False, **options)
        -> CalibrationResult
    write_calibration(out, batch, result, analysis="carriage")

Methods (:data:`METHODS`; each names its formulation, :data:`FORMULATIONS`, which
``calibration.json`` states): ``"ipopt-constrained"`` (IPOPT through CasADi on the
Newmark-constrained NLP, :mod:`.constrained`: multiple shooting, the body states at
nodes as variables, the Newmark steps between the nodes composed and their continuity
as constraints, the mean profile and nuisances projected out), ``"ipopt-condensed"``
(IPOPT on the condensed problem, :mod:`.condensed`: states, mean profile and nuisances
eliminated, exact gradient, Gauss-Newton Hessian), ``"ipopt"`` (the default: IPOPT on
:data:`IPOPT_FORMULATION`, the Newmark-constrained NLP), ``"lsq"``
(``scipy.optimize.least_squares`` on the condensed residuals, analytic Jacobian) and
``"ce"`` (Cross-Entropy, as the paper, on the condensed objective). All minimise
the same objective (:mod:`.problem`). ``analysis="halfcar"``: the half-car standing for
bogie 1 (Section 6.2) keeps the site means for the body (its axle loads) and has no
local mass unknowns: on a carriage batch the speeds are those of the carriage
calibration (the speed belongs to the run, and the half-car's two APs would bias it);
on a 2-axle batch, the speeds are calibrated by the same objective on its two axles.
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..batch import CARRIAGE, Batch, write_json
from ..properties import HALFCAR_MASSES, Properties, RunProperties, default_properties
from .problem import CalibrationError, CalibrationProblem, ProblemOptions
from .result import CalibrationResult
from .transcription import build_problem

__all__ = [
    "METHODS",
    "CalibrationError",
    "CalibrationProblem",
    "CalibrationResult",
    "FORMULATIONS",
    "IPOPT_FORMULATION",
    "ProblemOptions",
    "build_problem",
    "calibrate",
    "solve",
    "write_calibration",
]

METHODS = ("ipopt", "ipopt-constrained", "ipopt-condensed", "lsq", "ce")

#: The formulation ``--method ipopt`` solves: the Newmark-constrained NLP. Both reach the
#: same optimum (θ within 1e-9 relative, F to 1e-12); its CPU time against the condensed
#: problem's is measured in docs/solvers.md (``scripts/compare_solvers.py``).
IPOPT_FORMULATION = "newmark-constrained"

#: What each method solves: the same optimum (the objective of :mod:`.problem`), posed
#: with the Newmark recursion as constraints, or with the states eliminated (condensed).
FORMULATIONS = {
    "ipopt": "newmark-constrained" if IPOPT_FORMULATION == "newmark-constrained" else "condensed",
    "ipopt-constrained": "newmark-constrained",
    "ipopt-condensed": "condensed",
    "lsq": "condensed",
    "ce": "condensed",
}

#: A batch whose calibrated masses sit on average this many prior sds from the site
#: mean says the site mean (the prior) is wrong; the run-to-run spread of a real fleet
#: (a few per cent) stays far inside it.
PRIOR_CONFLICT_Z = 2.5


def solve(problem: CalibrationProblem, method: str = "ipopt", progress=None, **options):
    """Run one solver on a built problem; returns (theta, report dict)."""
    if method == "ce":
        from .ce import CEOptions, cross_entropy

        res = cross_entropy(problem, CEOptions(**options), progress=progress)
        return res.theta, {
            "objective": res.objective,
            "converged": res.converged,
            "history": res.history,
            "evaluations": res.evaluations,
            "iterations": res.generations,
            "status": res.status,
            "seconds": res.seconds,
            "restarts": res.restarts,
        }
    from . import condensed, constrained

    if method == "lsq":
        return condensed.least_squares_condensed(problem, **options)
    if FORMULATIONS.get(method) == "newmark-constrained":
        return constrained.ipopt_constrained(problem, **options)
    if method in ("ipopt", "ipopt-condensed"):
        return condensed.ipopt_condensed(problem, **options)
    raise CalibrationError(f"unknown calibration method {method!r} (one of {', '.join(METHODS)})")


def calibrate(
    batch: Batch,
    method: str = "ipopt",
    analysis: str = "carriage",
    progress: bool = False,
    problem_options: ProblemOptions | None = None,
    mass_level: str = "data",
    halfcar_masses: str = "site-mean",
    **options,
) -> CalibrationResult:
    """Calibrate every run's local properties from the off-bridge data of a batch.

    Parameters
    ----------
    batch : Batch
    method : {"ipopt", "ipopt-constrained", "ipopt-condensed", "lsq", "ce"}
        The solver of the runs' m_v, I_v and speeds (:data:`METHODS`).
    analysis : {"carriage", "halfcar"}
    progress : bool
        Show a progress bar (CE generations) on stderr.
    problem_options : ProblemOptions, optional
        Discretisation and priors (see :class:`ProblemOptions`).
    mass_level : {"data", "site-mean"}
        Batch level of m_v and I_v in ``properties``. The data fix the ratios between
        runs but not the level, which a common error of the reference k_s moves (see
        :mod:`.problem`). ``"data"`` (default) keeps the fit: with the reference globals
        these *effective* masses reproduce the body's dynamics, so the APs are right
        (blind test: 4.6-5.0 % band error against 9-11 % at the site-mean level), and a
        common bias of the axle loads cancels in damage ratios against a baseline of the
        same vehicle. ``"site-mean"`` scales them by one factor per unknown so that their
        batch mean is the site mean: the best estimate of the *physical* masses. Both are
        in the result (``theta`` and ``extra["theta_site_level"]`` / ``theta_fit``) and in
        ``calibration.json`` (``m_v``, ``I_v`` and ``m_v_site_level``, ``I_v_site_level``).
    halfcar_masses : {"site-mean", "calibrated"}
        Half-car analysis of a carriage batch: keep the site-mean m_v, I_v (default, the
        paper's Section 6.2: the half-car is not given the runs' masses) or report the
        masses of the carriage problem that is solved for the speeds anyway. The axle
        loads scale the MR-IL, so a batch's mean load error is a damage error of about
        as many points (README, Blind test: where the error comes from).
    **options
        Passed to the solver (e.g. ``population``, ``seed`` for CE; ``max_iter`` for IPOPT).

    Returns
    -------
    CalibrationResult

    Raises
    ------
    CalibrationError
        Too short an off-bridge stretch, an unknown method, or site means that the data
        contradict (a wrong prior).
    """
    _check_options(method, mass_level, halfcar_masses)
    t0 = time.perf_counter()
    # The speed is the run's, whatever the analysis model. The half-car standing for
    # bogie 1 is only an approximation of the carriage's bogie (no body coupling), and
    # fitting the speeds through its two APs biases them (0.3-0.7 % on a synthetic batch
    # against 0.04 % with the carriage); so on a carriage batch the speeds come from the
    # carriage problem (its masses as nuisances) and the half-car keeps the site means.
    fit_model = "carriage" if batch.vehicle.model == CARRIAGE else analysis
    problem = build_problem(batch, fit_model, problem_options)
    build_s = time.perf_counter() - t0
    problem, theta, rep = _solve_widening(batch, fit_model, problem, method, progress, options)
    _check_prior(problem, theta, batch)
    fisher = problem.fisher(theta)
    theta_fit = theta
    if mass_level == "site-mean":
        theta = problem.anchor(theta_fit)
    own = analysis == "carriage" or (fit_model == "carriage" and halfcar_masses == "calibrated")
    keys = problem.local_keys if own else ()
    if not keys:  # the half-car reports the site means
        theta = theta.copy()
        theta[:, :2] = problem.theta_ref[:, :2]
    props = _properties(batch, keys, theta)
    return CalibrationResult(
        properties=props,
        method=method,
        formulation=FORMULATIONS[method],
        seconds=rep["seconds"],
        objective=float(problem.objective(theta_fit)),
        converged=bool(rep["converged"]),
        history=list(rep["history"]),
        evaluations=int(rep["evaluations"]),
        iterations=int(rep.get("iterations", 0)),
        status=str(rep.get("status", "")),
        theta=theta,
        posterior_sd=fisher["posterior_sd"],
        data_info=fisher["data_info"],
        data_share=fisher["data_share"],
        delay_speed_mps=problem.delay_speed.copy(),
        gps_speed_mps=problem.gps.copy(),
        build_seconds=build_s,
        extra={k: v for k, v in rep.items() if k not in ("history",)}
        | {"theta_fit": theta_fit, "theta_site_level": problem.anchor(theta_fit)},
    )


def _check_options(method: str, mass_level: str, halfcar_masses: str) -> None:
    if halfcar_masses not in HALFCAR_MASSES:
        raise CalibrationError(
            f"halfcar_masses must be one of {', '.join(HALFCAR_MASSES)}, not {halfcar_masses!r}"
        )
    if method not in METHODS:
        raise CalibrationError(
            f"unknown calibration method {method!r} (one of {', '.join(METHODS)})"
        )
    if mass_level not in ("site-mean", "data"):
        raise CalibrationError(f"mass_level must be 'site-mean' or 'data', got {mass_level!r}")


def _solve_widening(batch, fit_model, problem, method, progress, options):
    """:func:`solve`, again on a wider speed box (up to twice) where a speed ends on its
    edge: the box was too tight for this batch. CE shows its generations if ``progress``."""
    cb = bar = None
    if progress and method == "ce":
        import sys

        from tqdm import tqdm

        bar = tqdm(desc="CE generations", unit="gen", leave=False, file=sys.stderr)

        def cb(gen, best):
            bar.update(1)
            bar.set_postfix(objective=f"{best:.4g}")

    try:
        theta, rep = solve(problem, method, progress=cb, **options)
        for _ in range(2):
            if not _on_speed_edge(problem, theta).any():
                break
            opt = replace(problem.options, speed_bound=3 * problem.options.speed_bound)
            problem = build_problem(batch, fit_model, opt)
            theta, rep2 = solve(problem, method, progress=cb, **options)
            rep2["seconds"] += rep["seconds"]
            rep2["evaluations"] += rep["evaluations"]
            rep = rep2
    finally:
        if bar is not None:
            bar.close()
    return problem, theta, rep


def _on_speed_edge(problem, theta, rtol=1e-4):
    v = theta[:, 2]
    span = problem.upper[:, 2] - problem.lower[:, 2]
    return (v - problem.lower[:, 2] < rtol * span) | (problem.upper[:, 2] - v < rtol * span)


def _check_prior(problem: CalibrationProblem, theta, batch: Batch) -> None:
    """A wrong site mean shows as calibrated masses far from it on average."""
    for j, key in enumerate(problem.local_keys):
        z = (theta[:, j] - problem.prior_mean[:, j]) / problem.prior_sd[:, j]
        if abs(z.mean()) > PRIOR_CONFLICT_Z:
            ref = problem.prior_mean[0, j]
            rel = theta[:, j].mean() / ref - 1
            raise CalibrationError(
                f"{batch.path / 'batch.json'}: vehicle.local_mean.{key} = {ref:.4g} disagrees "
                f"with the data: the calibrated values are {rel:+.0%} from it on average "
                f"({z.mean():+.1f} prior sd); check the site mean"
            )


def _properties(batch: Batch, keys, theta) -> Properties:
    base = default_properties(batch)
    runs = []
    for i, r in enumerate(base.runs):
        local = dict(r.local)
        for j, key in enumerate(keys):
            local[key] = float(theta[i, j])
        runs.append(RunProperties(r.file, local, float(theta[i, 2])))
    return Properties(base.model, base.global_, tuple(runs))


def write_calibration(out: Path, batch: Batch, result: CalibrationResult, analysis="carriage"):
    """Write ``out/calibration.json`` and ``out/profiles/`` (as ``railopt profile`` does).

    Parameters
    ----------
    out : Path
        Output folder (created).
    batch : Batch
    result : CalibrationResult
    analysis : {"carriage", "halfcar"}
    """
    from ..profiles import profile_batch, write_profiles

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "calibration.json", result.to_json())
    write_profiles(out, profile_batch(batch, result.properties, analysis))


def speed_errors(theta, truth_runs) -> np.ndarray:
    """Relative errors (n, 3) of (m_v, I_v, v) against ``truth.json`` runs."""
    tr = np.array([[r["m_v"], r["I_v"], r["speed_mps"]] for r in truth_runs])
    return np.asarray(theta) / tr - 1
