"""The alarm rule: a one-sided EWMA chart of each site's D1, and what it costs and catches.

The rule (statistical process control; Lucas & Saccucci 1990, Crowder & Hamilton 1989)
-------------------------------------------------------------------------------------
Per site, the batches that are not baselines and end after the site's latest healthy
baseline (by period end) are charted in order of period end. Batch *i* with D1 = dᵢ
(%) and 95 % interval [lᵢ, uᵢ] is standardised::

    zᵢ = (dᵢ − μ₀) / σᵢ,    σᵢ² = max(Sᵢ² − τ², SD_FLOOR_PERCENT²),
    Sᵢ = max(s·√(1 + 1/n), (uᵢ − lᵢ) / (2·1.96), SD_FLOOR_PERCENT)

where μ₀ and s are the mean and sample standard deviation of the D1 of the site's *n*
healthy baselines (each against them all, itself included: their own scatter; s is
missing with one baseline), √(1 + 1/n) adds the baselines' own error to a later batch's,
and the interval's half-width (which carries the runs and, since the fleet work, the
vehicle units: ``vehicle_sd_percent``) replaces s where it is wider. Sᵢ is a batch's
whole sd; τ (:func:`shared_parts`) is the part of it that every later batch of the site
shares: the error of the pooled baselines' statistic (their runs, their units' load
levels, the method's floor: ``baseline_sd_percent``), at least s/√n. That part is a
persistent offset of the whole chart, not noise: σᵢ is the rest. The statistic::

    Z₀ = 0,    Zᵢ = max(0, (1 − λ) Zᵢ₋₁ + λ zᵢ)

(an EWMA of the standardised D1, reflected at 0 so that it is ready to rise: damage
increases D1) raises the site's alarm at the first batch with Zᵢ > h, and the alarm
stays on (``alarm_since``: that batch's period end) until a new healthy baseline
(an inspection) restarts the chart after its period. λ = :data:`LAMBDA`; h is set so
that the in-control average run length (no damage) is :data:`ARL0` = 370 batches (one
false alarm per 370 weekly batches of a healthy site, about 7 years) for a site whose
baselines are off by the 90 % quantile of their error (:data:`GUARANTEE`): zᵢ ~ N(δ, 1)
with δ = 1.28 · τ / median σᵢ. So nine in ten healthy sites wait at least ARL0 batches
for a false alarm: the chart with estimated in-control parameters set for
its conditional ARL (Jones, Champ & Rigdon 2001; the exceedance-probability criterion of
Gandy & Kvaløy 2013 and Saleh et al. 2015), where setting it for δ = 0 alarmed four of
six healthy sites within 26 weeks (docs/network.md, "Shared baselines"). h comes from
the Markov chain of Brook & Evans (1972) (:func:`limit_for_arl`; h = 0.921 for λ = 0.2
at δ = 0, 1.86 at δ = 1) and is checked by Monte Carlo (:func:`run_lengths`). The price
is detection: a loss is seen against τ as well as σᵢ, so more baselines (τ falls as
1/√n with a unit per baseline) detect sooner.

Average run lengths at a shift of the mean of z (σ units; :func:`arl`, δ = 0)::

    shift   0     0.5    1     1.5    2     3
    ARL     370   30.1   9.0   5.0    3.45  2.24

The Monte Carlo functions measure the rule on simulated D histories (pure numpy,
vectorised over histories): :func:`run_lengths`, :func:`average_run_length`,
:func:`detection_delays` and :func:`false_alarm_probability`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.optimize import brentq
from scipy.special import ndtr, ndtri

#: EWMA weight of the newest batch.
LAMBDA = 0.2
#: In-control average run length the limit is set for, batches.
ARL0 = 370.0
#: Least sd (points of D) a batch is given: below it 2-3 baselines do not tell the
#: scatter, and the blind test's carriage errors reach 0.5 points.
SD_FLOOR_PERCENT = 0.3
#: The chance that a healthy site's in-control ARL is at least ARL0, its baselines'
#: shared error drawn as their error is (module doc): the limit is set for the offset at
#: this quantile. A store's own choice: ``ingest --guarantee``.
GUARANTEE = 0.9
#: Interval states of the Markov chain (the limit to about 1e-3).
MARKOV_STATES = 400
Z95 = 1.959964


def arl(lam: float, h: float, shift: float = 0.0, states: int = MARKOV_STATES) -> float:
    """Average run length of the one-sided reflected EWMA (Markov chain, Brook & Evans).

    Parameters
    ----------
    lam : float
        EWMA weight λ (0 < λ <= 1).
    h : float
        Limit on Z (standardised units).
    shift : float
        Mean of the standardised observations (0: in control).
    states : int
        Interval states on (0, h]; one more holds the atom Z = 0.

    Returns
    -------
    float
        Expected batches until the first Z > h, starting from Z = 0.
    """
    q = _transitions(lam, h, shift, states)
    lengths = np.linalg.solve(np.eye(states + 1) - q, np.ones(states + 1))
    return float(lengths[0])


def _transitions(lam: float, h: float, shift: float, states: int) -> np.ndarray:
    """The chain's transition probabilities among the in-control states (the atom Z = 0
    first, then ``states`` intervals of (0, h]); each row's deficit is the alarm's."""
    w = h / states
    centre = np.concatenate([[0.0], (np.arange(states) + 0.5) * w])
    edges = np.arange(states + 1) * w  # upper edges of the atom and each interval
    y = (edges[None, :] - (1 - lam) * centre[:, None]) / lam - shift
    cdf = ndtr(y)
    q = np.empty((states + 1, states + 1))
    q[:, 0] = cdf[:, 0]
    q[:, 1:] = np.diff(cdf, axis=1)
    return q


#: Gauss-Hermite nodes over the baselines' offset in :func:`false_alarm_chance`.
OFFSET_NODES = 24


@lru_cache(maxsize=4096)
def false_alarm_chance(
    h: float, offset_sd: float = 0.0, batches: int = 52, lam: float = LAMBDA, states: int = 200
) -> float:
    """The chance that a healthy site alarms within ``batches`` batches of a fresh chart
    with limit ``h``, its baselines off by a draw of N(0, ``offset_sd``²) (σ units): the
    chain's run-length distribution, P(RL ≤ n) = 1 − e₀ᵀ Qⁿ 1, averaged over the offset
    by Gauss-Hermite quadrature (deterministic; :func:`false_alarm_probability` is its
    Monte Carlo)."""
    from numpy.polynomial.hermite_e import hermegauss

    nodes, weights = hermegauss(OFFSET_NODES if offset_sd > 0 else 1)
    weights = weights / weights.sum()
    chance = 0.0
    for x, wgt in zip(nodes, weights, strict=True):
        q = _transitions(lam, h, offset_sd * x, states)
        alive = np.zeros(states + 1)
        alive[0] = 1.0
        for _ in range(batches):
            alive = alive @ q
        chance += wgt * (1.0 - float(alive.sum()))
    return float(min(max(chance, 0.0), 1.0))


def _log_arl_gap(lam: float, h: float, shift: float, target: float) -> float:
    """ln ARL − ln ``target``, at most 40: far beyond the root the chain's ARL is
    astronomically large and its solve ill-posed (a negative or infinite ARL)."""
    if h <= 0:
        return -math.log(target)  # ARL 1: the first batch alarms
    a = arl(lam, h, shift)
    return min(math.log(a) - math.log(target), 40.0) if 0 < a < math.inf else 40.0


@lru_cache(maxsize=4096)  # a network's replay charts hundreds of sites' offsets
def limit_for_arl(lam: float = LAMBDA, arl0: float = ARL0, shift: float = 0.0) -> float:
    """The limit h at which :func:`arl` at ``shift`` (0: in control) is ``arl0``.

    Bracketed from below in steps of 0.25 from the shift (far above the root the chain is
    ill-posed), then Brent's method on ln ARL, nearly linear in h: 10-20 solves of the chain.
    """
    lo, hi = 0.0, max(0.25, shift)
    while _log_arl_gap(lam, hi, shift, arl0) < 0:
        lo, hi = hi, hi + 0.25
    return float(brentq(lambda h: _log_arl_gap(lam, h, shift, arl0), lo, hi, xtol=1e-10))


def limit_for_guarantee(
    tau_over_sigma: float, guarantee: float = GUARANTEE, lam: float = LAMBDA, arl0: float = ARL0
) -> float:
    """The limit h of a site whose baselines' shared error has sd ``tau_over_sigma`` of its
    batches' own: the in-control ARL is ``arl0`` where the baselines are off by the
    ``guarantee`` quantile of that error (module doc). Interpolated linearly between the
    cached limits at offsets :data:`OFFSET_STEP` apart (h is smooth in the offset: the
    interpolation is within 1e-5 of the chain's own h, which a network's weekly charts,
    each at its own offset, would otherwise solve for afresh)."""
    offset = max(float(ndtri(guarantee)) * tau_over_sigma, 0.0)
    k = math.floor(offset / OFFSET_STEP)
    f = offset / OFFSET_STEP - k
    h0 = limit_for_arl(lam, arl0, round(k * OFFSET_STEP, 9))
    if f < 1e-12:
        return h0
    return h0 + f * (limit_for_arl(lam, arl0, round((k + 1) * OFFSET_STEP, 9)) - h0)


#: Offsets (σ units) between the cached limits :func:`limit_for_guarantee` interpolates.
OFFSET_STEP = 0.01


#: Batches within which :func:`detectable_shift` asks a step of D1 to be seen on average.
DETECT_BATCHES = 4.0


@lru_cache(maxsize=256)
def detectable_shift(h: float, lam: float = LAMBDA, batches: float = DETECT_BATCHES) -> float:
    """The step of the mean of z (σ units) whose ARL from Z = 0 is ``batches``: what a
    chart with limit ``h`` sees within that many batches on average (Brent's method on
    the Markov chain's ln ARL, which falls with the shift)."""
    lo, hi = 0.0, 1.0
    while _log_arl_gap(lam, h, hi, batches) > 0:
        lo, hi = hi, 2 * hi
    return float(brentq(lambda d: _log_arl_gap(lam, h, d, batches), lo, hi, xtol=1e-10))


def ewma(z: np.ndarray, lam: float = LAMBDA) -> np.ndarray:
    """The reflected EWMA Zᵢ of standardised values along the last axis (Z₀ = 0)."""
    z = np.asarray(z, dtype=float)
    out = np.empty_like(z)
    prev = np.zeros(z.shape[:-1])
    for i in range(z.shape[-1]):
        prev = np.maximum(0.0, (1 - lam) * prev + lam * z[..., i])
        out[..., i] = prev
    return out


@dataclass(frozen=True)
class InControl:
    """A site's in-control D1 from its healthy baselines (each against them all).

    Attributes
    ----------
    mean_percent : float
        μ₀, the mean of their D1, % (0 without baselines).
    sd_percent : float or None
        s, their sample standard deviation, points (None with fewer than 2).
    n : int
        Baselines.
    """

    mean_percent: float
    sd_percent: float | None
    n: int

    def batch_sd(self, ci: Sequence[float] | None) -> float:
        """σᵢ of a later batch with 95 % interval ``ci`` (points; module doc)."""
        parts = [SD_FLOOR_PERCENT]
        if self.sd_percent is not None:
            parts.append(self.sd_percent * math.sqrt(1 + 1 / self.n))
        if ci is not None:
            parts.append((ci[1] - ci[0]) / (2 * Z95))
        return max(parts)


def in_control(healthy_d1: Sequence[float]) -> InControl:
    """:class:`InControl` of the D1 (%) of a site's healthy baselines."""
    d = np.asarray([x for x in healthy_d1 if x is not None and math.isfinite(x)], dtype=float)
    if len(d) == 0:
        return InControl(0.0, None, 0)
    sd = float(np.std(d, ddof=1)) if len(d) >= 2 else None
    return InControl(float(d.mean()), sd, len(d))


@dataclass(frozen=True)
class Chart:
    """A site's EWMA chart (module doc) over its charted batches, in order.

    Attributes
    ----------
    sd_percent : ndarray
        σᵢ of each batch, points: its independent part (module doc).
    z : ndarray
        Standardised D1.
    statistic : ndarray
        Zᵢ.
    limit : float
        h.
    alarm_index : int or None
        The first batch with Zᵢ > h (the alarm stays on from it), or None.
    """

    sd_percent: np.ndarray
    z: np.ndarray
    statistic: np.ndarray
    limit: float
    alarm_index: int | None
    lam: float = LAMBDA
    arl0: float = ARL0
    #: τ, the shared sd (points), and the offset (σ units) the limit is set at.
    shared_sd_percent: float = 0.0
    offset: float = 0.0

    def false_alarm_chance(self, batches: int = 52) -> float | None:
        """The rule's model's chance that this site, if healthy, alarms within ``batches``
        batches of a fresh chart: its limit, its baselines' error drawn as τ (at the
        median σᵢ; :func:`false_alarm_chance`). None: no batches."""
        if not len(self.sd_percent):
            return None
        r = self.shared_sd_percent / float(np.median(self.sd_percent))
        return false_alarm_chance(round(self.limit, 3), round(r, 3), batches, self.lam)

    @property
    def detectable_percent(self) -> float | None:
        """The step of D1 (points) this chart sees within :data:`DETECT_BATCHES` batches
        on average, at the median σᵢ and baselines without error (None: no batches)."""
        if not len(self.sd_percent):
            return None
        return detectable_shift(round(self.limit, 4), self.lam) * float(np.median(self.sd_percent))


def shared_parts(base: InControl, baseline_sd: Sequence, whole: np.ndarray) -> np.ndarray:
    """τᵢ, the part of each charted batch's whole sd ``whole`` (points) that every later
    batch of the site shares (module doc): its pooled baselines' sd
    (``baseline_sd_percent``: their runs, vehicles and the method's floor; the median of
    the others' where it has none), at least s/√n, the error of the baselines' mean by
    their own scatter, and at most ``whole``."""
    known = [float(x) for x in baseline_sd if x is not None and math.isfinite(x)]
    missing = float(np.median(known)) if known else 0.0
    low = 0.0 if base.sd_percent is None else base.sd_percent / math.sqrt(base.n)
    own = [missing if x is None or not math.isfinite(x) else float(x) for x in baseline_sd]
    return np.minimum(np.maximum(np.asarray(own, dtype=float).reshape(len(whole)), low), whole)


def chart(
    d1: Sequence[float],
    ci: Sequence,
    base: InControl,
    baseline_sd: Sequence | None = None,
    lam: float = LAMBDA,
    arl0: float = ARL0,
    guarantee: float = GUARANTEE,
) -> Chart:
    """The EWMA chart of a site's batches: their D1 (%), 95 % intervals (or None) and the
    sd of their pooled baselines' statistic (``baseline_sd_percent``, or None), its limit
    set for the offset at the ``guarantee`` quantile of their shared error."""
    total = np.array([base.batch_sd(c) for c in ci], dtype=float)
    taus = shared_parts(base, [None] * len(total) if baseline_sd is None else baseline_sd, total)
    sd = np.sqrt(np.maximum(total**2 - taus**2, SD_FLOOR_PERCENT**2))
    z = (np.asarray(d1, dtype=float) - base.mean_percent) / sd if len(sd) else np.zeros(0)
    stat = ewma(z, lam) if len(z) else np.zeros(0)
    tau = (
        float(np.median(taus))
        if len(taus)
        else float(shared_parts(base, [None], np.array([np.inf]))[0])
    )
    ratio = tau / float(np.median(sd)) if len(sd) else 0.0
    offset = float(ndtri(guarantee)) * ratio
    h = limit_for_guarantee(ratio, guarantee, lam, arl0)
    above = np.flatnonzero(stat > h)
    return Chart(sd, z, stat, h, int(above[0]) if len(above) else None, lam, arl0, tau, offset)


# --- Monte Carlo on simulated histories --------------------------------------------------


def run_lengths(
    shifts,
    n_sims: int = 2000,
    lam: float = LAMBDA,
    h: float | None = None,
    max_len: int = 10000,
    seed: int = 0,
    offset_sd: float = 0.0,
) -> np.ndarray:
    """Batches until the first alarm of simulated standardised D histories.

    Parameters
    ----------
    shifts : float or array (n,)
        Mean of zᵢ per batch (σ units); beyond its end the last value holds.
    n_sims : int
        Histories (z = shift + N(0, 1) noise).
    lam, h : float
        The rule (h default: :func:`limit_for_arl` of ``lam`` and :data:`ARL0`).
    max_len : int
        Histories are cut here; one without an alarm gets ``max_len + 1``.
    seed : int
    offset_sd : float
        Sd of an offset drawn once per history and added to every zᵢ (σ units): a site's
        baselines' shared error, τ / σ.

    Returns
    -------
    ndarray of int (n_sims,)
        1 for an alarm on the first batch.
    """
    h = limit_for_arl(lam, ARL0) if h is None else h
    mean = np.atleast_1d(np.asarray(shifts, dtype=float))
    rng = np.random.default_rng(seed)
    offset = offset_sd * rng.standard_normal(n_sims) if offset_sd else np.zeros(n_sims)
    out = np.full(n_sims, max_len + 1)
    live = np.arange(n_sims)
    z = np.zeros(n_sims)
    for i in range(max_len):
        if len(live) == 0:
            break
        m = mean[min(i, len(mean) - 1)] + offset
        z = np.maximum(0.0, (1 - lam) * z + lam * (m + rng.standard_normal(len(live))))
        hit = z > h
        out[live[hit]] = i + 1
        live, z, offset = live[~hit], z[~hit], offset[~hit]
    return out


def average_run_length(
    shift: float = 0.0, n_sims: int = 4000, lam: float = LAMBDA, h=None, seed: int = 0
) -> tuple[float, float]:
    """Monte Carlo ARL at a constant standardised shift: (mean, its standard error)."""
    rl = run_lengths(shift, n_sims, lam, h, seed=seed)
    return float(rl.mean()), float(rl.std(ddof=1) / math.sqrt(n_sims))


def loss_history(n: int, onset: int, kind: str, size: float) -> np.ndarray:
    """A site's true loss of EI per batch, %: 0 before ``onset`` (0-based), then a step
    of ``size`` (``kind="sudden"``) or a rise of ``size`` per batch (``"gradual"``)."""
    t = np.arange(n)
    if kind == "sudden":
        return np.where(t >= onset, size, 0.0)
    if kind == "gradual":
        return np.clip(t - onset + 1, 0, None) * size
    raise ValueError(f"kind must be sudden or gradual, not {kind!r}")


def detection_delays(
    loss_percent,
    sd_percent: float,
    threshold_percent: float = 3.0,
    n_sims: int = 2000,
    lam: float = LAMBDA,
    seed: int = 0,
    horizon: int = 500,
    h: float | None = None,
    offset_sd: float = 0.0,
) -> np.ndarray:
    """Batches from the loss first reaching ``threshold_percent`` to the alarm.

    Parameters
    ----------
    loss_percent : array (n,)
        True D1 per batch, % (e.g. :func:`loss_history`); it must reach the threshold.
        After its end the last loss holds, for ``horizon`` more batches.
    sd_percent : float
        σ of each batch's D1, points (the rule's σᵢ, taken as right).
    h : float, optional
        The site's limit (:attr:`Chart.limit`; default the one of no shared error).
    offset_sd : float
        The baselines' shared error τ, points (drawn once per history).

    Returns
    -------
    ndarray of float (n_sims,)
        0 for an alarm on the batch where the loss reaches the threshold, negative for
        one before it (a false or an early alarm), NaN for none within the horizon.
    """
    loss = np.asarray(loss_percent, dtype=float)
    reach = np.flatnonzero(loss >= threshold_percent)
    if len(reach) == 0:
        raise ValueError("the loss never reaches the threshold")
    n = len(loss) + horizon
    rl = run_lengths(loss / sd_percent, n_sims, lam, h, n, seed, offset_sd / sd_percent)
    rl = rl.astype(float)
    rl[rl > n] = np.nan
    return rl - 1 - int(reach[0])


def false_alarm_probability(
    n_batches: int,
    n_sims: int = 4000,
    lam: float = LAMBDA,
    seed: int = 0,
    h: float | None = None,
    offset_sd: float = 0.0,
) -> float:
    """Chance that a healthy site alarms within ``n_batches`` (Monte Carlo), with its
    limit ``h`` and its baselines' shared error ``offset_sd`` (τ / σ; :func:`run_lengths`)."""
    rl = run_lengths(0.0, n_sims, lam, h, max_len=n_batches, seed=seed, offset_sd=offset_sd)
    return float(np.mean(rl <= n_batches))


__all__ = [
    "ARL0",
    "DETECT_BATCHES",
    "GUARANTEE",
    "LAMBDA",
    "SD_FLOOR_PERCENT",
    "Chart",
    "InControl",
    "arl",
    "average_run_length",
    "chart",
    "detectable_shift",
    "detection_delays",
    "ewma",
    "false_alarm_chance",
    "false_alarm_probability",
    "in_control",
    "limit_for_arl",
    "limit_for_guarantee",
    "loss_history",
    "run_lengths",
    "shared_parts",
]
