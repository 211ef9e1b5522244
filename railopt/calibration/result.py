"""Result of a calibration: calibrated properties, solver report, identifiability."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..properties import Properties


@dataclass(frozen=True, eq=False)
class CalibrationResult:
    """What a calibration found.

    Attributes
    ----------
    properties : Properties
        Calibrated per-run m_v, I_v, speed_mps; globals are the batch's reference values.
    method : str
        Solver name (one of :data:`railopt.calibration.METHODS`).
    seconds : float
        Wall time of the solve (problem building excluded; see ``build_seconds``).
    objective : float
        Final value of F (data + priors, halved), dimensionless.
    converged : bool
    history : list of (seconds, objective)
    evaluations : int
        Objective evaluations (CE: population members, each a whole batch of APs;
        gradient solvers: function evaluations as the solver counts them).
    iterations : int
    status : str
    theta : ndarray (n, 3)
        (m_v, I_v, v) per run (the half-car keeps the site means for m_v, I_v).
    posterior_sd : ndarray (n, 3)
        Standard errors from the Gauss-Newton Hessian at the solution (priors included).
    data_info : ndarray (n, 3)
        Fisher information of the data term alone about each unknown (own run), 1/unit².
    data_share : ndarray (n, 3)
        1 − posterior variance / prior variance: 0 = only the prior speaks, 1 = the data.
    determined : ndarray (n, 3) of bool
        ``data_share > 0.5``: the data, not the prior, determine the value.
    delay_speed_mps, gps_speed_mps : ndarray (n,)
    build_seconds : float
        Seconds to build the problem from the batch (before the solver).
    formulation : {"newmark-constrained", "condensed"}
        How the solver posed the problem (:data:`railopt.calibration.FORMULATIONS`).
    extra : dict
    """

    properties: Properties
    method: str
    seconds: float
    objective: float
    converged: bool
    history: list
    evaluations: int
    iterations: int
    status: str
    theta: np.ndarray
    posterior_sd: np.ndarray
    data_info: np.ndarray
    data_share: np.ndarray
    delay_speed_mps: np.ndarray
    gps_speed_mps: np.ndarray
    build_seconds: float = 0.0
    formulation: str = "condensed"
    extra: dict = field(default_factory=dict)

    @property
    def determined(self) -> np.ndarray:
        return np.nan_to_num(self.data_share, nan=0.0) > 0.5

    def to_json(self) -> dict:
        """``calibration.json``: the Properties schema plus the solver report."""
        d = self.properties.to_json()
        d.update(
            method=self.method,
            formulation=self.formulation,
            seconds=round(float(self.seconds), 3),
            objective=float(self.objective),
            converged=bool(self.converged),
            status=self.status,
            iterations=int(self.iterations),
            evaluations=int(self.evaluations),
        )
        if not self.converged:
            d["warning"] = "the solver did not converge: these are its best estimates"
        names = ("m_v", "I_v", "speed_mps")
        for i, r in enumerate(d["runs"]):
            r["sd"] = {k: _num(self.posterior_sd[i, j]) for j, k in enumerate(names)}
            r["data_share"] = {k: _num(self.data_share[i, j]) for j, k in enumerate(names)}
            if "theta_site_level" in self.extra and "m_v" in r:
                r["m_v_site_level"] = _num(self.extra["theta_site_level"][i, 0])
                r["I_v_site_level"] = _num(self.extra["theta_site_level"][i, 1])
            r["speed_delay_mps"] = _num(self.delay_speed_mps[i])
            r["speed_gps_mps"] = _num(self.gps_speed_mps[i])
        return d


def _num(x):
    x = float(x)
    return x if np.isfinite(x) else None
