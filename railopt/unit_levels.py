"""The fleet's units across a network: what many bridges tell of one unit's load level.

No record of one bridge fixes a unit's load level (:mod:`railopt.unit_match`): every
fit of a batch carries its unit's level error of a couple of per cent, and D of a batch
against baselines of other units carries the difference (docs/fleet.md). But a unit
runs over many bridges, and its error is its own, the same on each: in a store of many
sites, the batches a named unit (``vehicle.unit_id``) recorded share it. On the scale
the vehicle acts on, y = −ln(1 − D1/100) (the log-ratio of a batch's line to its
baselines' pooled one, :func:`railopt.damage.widened`), a batch r of site s that is not
a baseline is::

    y_r = b_s + ℓ_u(r) − Σ_V w_s,V ℓ_V + loss_r + e_r  =  β_s + ℓ_u(r) + loss_r + e_r

with ℓ_u the level of unit u (ln), w_s,V the share (by runs) of unit V in the site's
healthy baselines (against which every later batch of the site is assessed), b_s what
the method leaves at that site, and e_r the rest (the runs, the unit's other
properties); β_s gathers the site's constants. A baseline's own D is its comparison with
itself, 0, and tells nothing of its unit. Only the levels' differences are identified
(Σ ℓ = 0 here).

:func:`fit_levels` fits ℓ and β by robust least squares (scipy's ``least_squares``,
soft-L1 loss at the residuals' own scale, so that damaged sites' records weigh little)
over the later batches of every site but the one to be charted (its own loss never
enters its correction), then the covariance of ℓ from ordinary least squares on the
inliers (|e| ≤ 3 scale).
:meth:`UnitLevels.correct` takes a record's level difference δ_r = ℓ_u − Σ w ℓ_V out
(y' = y − δ_r) and swaps the vehicles' part of its interval (``vehicle_sd_percent``)
and of its baselines' shared error (``baseline_vehicle_sd_percent``) for what the
network leaves of them: the fit's variance of δ_r and of Σ w ℓ_V, and the residual
scatter beyond the records' runs. A record is left as it is unless its unit and its
baselines' units were each seen at :data:`MIN_SITES` other sites in
:data:`MIN_RECORDS` batches. The alarm chart of :mod:`railopt.status` takes the
corrected records (docs/network-fleet.md measures what that changes).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np
from scipy.optimize import least_squares

#: Fewest other sites, and batches there, a unit must be seen at for its level to be
#: taken from them (with fewer the fit's variance of it is left to say so, but one
#: site's offset and a unit's level are then hard to tell apart).
MIN_SITES = 3
MIN_RECORDS = 5
#: Residuals beyond this many robust sds are outliers (damaged sites, failed fits).
INLIER_SDS = 3.0
#: The fit's soft-L1 loss is quadratic out to this many robust sds.
LOSS_SDS = 1.5


def _log_ratio(d: float | None) -> float | None:
    """y = −ln(1 − D/100) of a D (%), None where there is none."""
    if d is None or not math.isfinite(d) or d >= 100.0:
        return None
    return -math.log1p(-d / 100.0)


def baseline_shares(history: Sequence) -> dict[str, float] | None:
    """Each unit's share (by runs) of a site's healthy baselines; None where one of them
    names no unit or there are none."""
    base = [r for r in history if r.batch.healthy is True and r.d1 is not None]
    if not base or any(not r.batch.unit_id for r in base):
        return None
    total = float(sum(max(r.batch.runs, 1) for r in base))
    shares: dict[str, float] = {}
    for r in base:
        shares[r.batch.unit_id] = shares.get(r.batch.unit_id, 0.0) + max(r.batch.runs, 1) / total
    return shares


def _run_var(d, ci, vehicle_sd) -> float | None:
    """Var of y from a record's runs: its interval (on ln(1 − D)) less its vehicles'
    (``vehicle_sd``, %)."""
    q = [_log_ratio(x) for x in (d, *(ci or (None, None)))]
    if any(x is None for x in q):
        return None
    half = (q[2] - q[1]) / (2 * 1.959964)
    vv = 0.0 if vehicle_sd is None else (vehicle_sd / 100.0) ** 2
    return max(half**2 - vv, 0.0)


def _nth(row: dict, key: str, k: int):
    v = row.get(key) or [None, None]
    return v[k] if len(v) > k else None


@dataclass(frozen=True, eq=False)
class UnitLevels:
    """The units' load levels a network's other sites give (module doc).

    Attributes
    ----------
    units : tuple of str
        The units fitted.
    level : ndarray
        ℓ̂ of each (ln, Σ = 0).
    cov : ndarray
        Their covariance (ln²).
    sites, records : dict
        Other sites and batches each unit was seen at.
    scale : float
        Robust sd of the residuals (ln).
    rest_var : float
        Var of the residuals beyond the records' runs (ln²): a unit's error its level
        does not carry.
    left_out : str or None
        The site the fit leaves out.
    """

    units: tuple
    level: np.ndarray
    cov: np.ndarray
    sites: Mapping
    records: Mapping
    scale: float
    rest_var: float
    left_out: str | None = None

    def usable(self, unit: str | None) -> bool:
        return (
            unit in self.sites
            and self.sites[unit] >= MIN_SITES
            and self.records[unit] >= MIN_RECORDS
        )

    def combination(self, weights: Mapping[str, float]) -> tuple[float, float]:
        """Σ w_u ℓ̂_u and its variance (ln, ln²)."""
        idx = {u: i for i, u in enumerate(self.units)}
        g = np.zeros(len(self.units))
        for u, w in weights.items():
            g[idx[u]] += w
        return float(g @ self.level), float(g @ self.cov @ g)

    def correct(self, r, shares: Mapping[str, float] | None):
        """The record ``r`` (an :class:`railopt.store.AssessmentRecord`) with its unit's
        level difference to its baselines' taken out of D1 and D2 (a load factor scales
        the whole line; module doc), or ``r`` itself where it, a baseline or the units do
        not allow it."""
        u = r.batch.unit_id
        if r.batch.healthy is True or _log_ratio(r.d1) is None or not shares:
            return r
        if not self.usable(u) or not all(map(self.usable, shares)):
            return r
        weights = {v: -w for v, w in shares.items()}
        weights[u] = weights.get(u, 0.0) + 1.0
        delta, var_delta = self.combination(weights)
        base_var = self.combination(shares)[1]
        new_var = var_delta + self.rest_var
        row = dict(r.row)
        out = {}
        for k, (name, d, ci) in enumerate((("d1", r.d1, r.d1_ci), ("d2", r.d2, r.d2_ci))):
            y = _log_ratio(d)
            if y is None:
                out[name], out[name + "_ci"] = d, ci
                continue
            out[name] = 100.0 * (1.0 - math.exp(delta - y))
            run_var = _run_var(d, ci, _nth(r.row, "vehicle_sd_percent", k))
            if run_var is None:
                out[name + "_ci"] = ci
            else:
                half = 1.959964 * math.sqrt(run_var + new_var)
                lq = delta - y
                out[name + "_ci"] = (
                    100.0 * (1.0 - math.exp(lq + half)),
                    100.0 * (1.0 - math.exp(lq - half)),
                )
        tau = [_nth(r.row, "baseline_sd_percent", k) for k in (0, 1)]
        tau_v = [_nth(r.row, "baseline_vehicle_sd_percent", k) for k in (0, 1)]
        if all(t is not None for t in tau + tau_v):
            rest = base_var + self.rest_var / len(shares)
            row["baseline_sd_percent"] = [
                100.0 * math.sqrt(max(t**2 - tv**2, 0.0) / 1e4 + rest)
                for t, tv in zip(tau, tau_v, strict=True)
            ]
        row["vehicle_sd_percent"] = [100.0 * math.sqrt(new_var)] * 2
        row["network_level"] = {
            "delta_percent": 100.0 * delta,
            "sd_percent": 100.0 * math.sqrt(var_delta),
            "rest_sd_percent": 100.0 * math.sqrt(self.rest_var),
            "as_assessed": {
                "D1_percent": r.d1,
                "D2_percent": r.d2,
                "D1_ci95": None if r.d1_ci is None else list(r.d1_ci),
                "D2_ci95": None if r.d2_ci is None else list(r.d2_ci),
            },
        }
        return replace(r, d1=out["d1"], d1_ci=out["d1_ci"], d2=out["d2"], d2_ci=out["d2_ci"],
                       row=row)  # fmt: skip


def _rows(histories: Mapping[str, Sequence], left_out: str | None) -> list[tuple]:
    """(site, unit, y, run var) of every later batch, naming its unit, of the sites but
    ``left_out`` whose baselines name theirs."""
    out = []
    for s, history in histories.items():
        if s == left_out or baseline_shares(history) is None:
            continue
        for r in history:
            y = _log_ratio(r.d1)
            if y is not None and r.batch.unit_id and r.batch.healthy is not True:
                vsd = _nth(r.row, "vehicle_sd_percent", 0)
                out.append((s, r.batch.unit_id, y, _run_var(r.d1, r.d1_ci, vsd)))
    return out


def fit_levels(histories: Mapping[str, Sequence], left_out: str | None = None):
    """:class:`UnitLevels` from the stored histories of a network's sites (module doc),
    leaving ``left_out`` out; None where the records name too few units or sites."""
    rows = _rows(histories, left_out)
    units = sorted({r[1] for r in rows})
    used_sites = sorted({r[0] for r in rows})
    if len(units) < 2 or len(rows) < 2 * (len(units) + len(used_sites)):
        return None
    iu = {u: i for i, u in enumerate(units)}
    isite = {s: len(units) - 1 + i for i, s in enumerate(used_sites)}
    # Unknowns: ℓ of every unit but the first (ℓ_0 = 0, centred after), β of each site.
    A = np.zeros((len(rows), len(units) - 1 + len(used_sites)))
    y = np.array([r[2] for r in rows])
    for i, (k, u, *_) in enumerate(rows):
        if iu[u]:
            A[i, iu[u] - 1] = 1.0
        A[i, isite[k]] = 1.0
    x_ls, *_ = np.linalg.lstsq(A, y, rcond=None)
    scale = max(1.4826 * float(np.median(np.abs(A @ x_ls - y))), 1e-6)
    fit = least_squares(lambda x: A @ x - y, x_ls, jac=lambda x: A, loss="soft_l1",
                        f_scale=LOSS_SDS * scale)  # fmt: skip
    resid = A @ fit.x - y
    scale = max(1.4826 * float(np.median(np.abs(resid))), 1e-6)
    inl = np.abs(resid) <= INLIER_SDS * scale
    Ai = A[inl]
    dof = max(int(inl.sum()) - A.shape[1], 1)
    s2 = float(np.sum(resid[inl] ** 2) / dof)
    cov_x = s2 * np.linalg.pinv(Ai.T @ Ai)
    # ℓ with ℓ_0 = 0, then centred: C ℓ, covariance C Σ Cᵀ.
    lev = np.concatenate([[0.0], fit.x[: len(units) - 1]])
    cov_l = np.zeros((len(units), len(units)))
    cov_l[1:, 1:] = cov_x[: len(units) - 1, : len(units) - 1]
    C = np.eye(len(units)) - 1.0 / len(units)
    run_vars = [r[3] for r, ok in zip(rows, inl, strict=True) if ok and r[3] is not None]
    rest = max(s2 - float(np.median(run_vars)), 0.0) if run_vars else s2
    seen_sites = {u: len({r[0] for r in rows if r[1] == u}) for u in units}
    seen = {u: sum(r[1] == u for r in rows) for u in units}
    return UnitLevels(
        tuple(units), C @ lev, C @ cov_l @ C.T, seen_sites, seen, math.sqrt(s2), rest, left_out
    )


def unit_table(levels: UnitLevels | None) -> list[dict]:
    """Each unit's fitted level, % (its load against the fleet's mean: what a fleet's
    manager may weigh), with its sd and the sites and batches it was seen at."""
    if levels is None:
        return []
    return [
        {
            "unit_id": u,
            "level_percent": 100.0 * float(np.expm1(lev)),
            "sd_percent": 100.0 * math.sqrt(max(var, 0.0)),
            "sites": int(levels.sites[u]),
            "batches": int(levels.records[u]),
        }
        for u, lev, var in zip(levels.units, levels.level, np.diag(levels.cov), strict=True)
    ]


def corrected_history(history: Sequence, levels: UnitLevels | None) -> tuple:
    """A site's history with every record :meth:`UnitLevels.correct`-ed (as it is
    without ``levels``)."""
    history = tuple(history)
    if levels is None:
        return history
    shares = baseline_shares(history)
    return tuple(levels.correct(r, shares) for r in history)


__all__ = [
    "MIN_RECORDS",
    "MIN_SITES",
    "UnitLevels",
    "baseline_shares",
    "corrected_history",
    "fit_levels",
    "unit_table",
]
