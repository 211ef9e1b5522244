"""Scenario files (``problems/*.toml``) → synthetic batches in ``railopt-batch/1``.

The file format is described in :mod:`railopt.simulate.config`, the plan (what is drawn
and simulated) in :mod:`railopt.simulate.plan`; here the runs are simulated and the
batch folders written (:func:`simulate_scenario`). Each batch folder holds
``batch.json``, the run files, ``truth.json`` and ``truth_ap/``."""

from __future__ import annotations

import sys
from collections import OrderedDict
from concurrent.futures import as_completed
from pathlib import Path

import numpy as np

from ..batch import CARRIAGE, GLOBAL_KEYS, write_batch, write_json, write_table
from ..parallel import default_workers, process_pool
from ..vehicles import make_vehicle
from .bridge import static_mril
from .config import load_scenario  # noqa: F401  (re-exported: the entry points)
from .coupled import StructureSolver, simulate_run
from .plan import _NOISE, BatchPlan, Plan, StructureSpec, _rng, plan_scenario  # noqa: F401

# --- worker side -------------------------------------------------------------------------

#: Structure solvers of the scenario being simulated, by (StructureSpec.key, dt): a
#: worker reuses one for all the runs of a structure. The key names a structure only
#: within one scenario, so the in-process path clears it per scenario (pool workers are
#: fresh processes per call): otherwise a scenario simulated after another in the same
#: process ran on the other's matrices (a stiffer deck on a softer one's).
_SOLVERS: OrderedDict = OrderedDict()


def _solver(spec: StructureSpec, dt: float) -> StructureSolver:
    key = (spec.key, dt)
    if key not in _SOLVERS:
        if len(_SOLVERS) >= 2:
            _SOLVERS.popitem(last=False)
        _SOLVERS[key] = StructureSolver(spec.build(), dt)
    _SOLVERS.move_to_end(key)
    return _SOLVERS[key]


def _run_task(task):
    """Simulate one run and write its files (in a worker process)."""
    b, i, spec, model, props, profile, speed, x1, n_out, dt_out, substeps, out = task
    folder, file, channels, noise, seed = out
    solver = _solver(spec, dt_out / substeps)
    system = make_vehicle(model, props).system()
    rec = simulate_run(solver, system, profile, speed, x1, n_out, substeps)
    t = dt_out * np.arange(n_out)
    sig = add_noise(rec.signals, noise, _rng(seed, _NOISE, b, i))
    write_table(folder / file, {"time_s": t} | {c: sig[c] for c in channels})
    wheel = rec.wheel_m
    cols = {"time_s": t} | {f"axle{j + 1}_m": wheel[:, j] for j in range(wheel.shape[1])}
    write_table(folder / "truth_ap" / f"{file[: -len('.csv.gz')]}.csv", cols)
    return b, i


def add_noise(signals: dict, noise: dict, rng) -> dict:
    """The scenario's sensor errors on a run's channels: white noise of
    ``noise["relative_rms"]`` times each channel's RMS, and the constant biases
    ``acc_bias_mps2`` (m/s², ``*_acc``) and ``rate_bias_radps`` (rad/s, ``*_pitch_rate``).
    The signals themselves when there are none."""
    rel, bias, rate_bias = noise["relative_rms"], noise["acc_bias_mps2"], noise["rate_bias_radps"]
    if rel == 0 and bias == 0 and rate_bias == 0:
        return signals
    out = {}
    for name, x in signals.items():
        rms = float(np.sqrt(np.mean(x**2)))
        y = x + rel * rms * rng.standard_normal(len(x))
        if name.endswith("_acc"):
            y = y + bias
        elif name.endswith("_pitch_rate"):
            y = y + rate_bias
        out[name] = y
    return out


def _batch_meta(plan: Plan, bp: BatchPlan) -> dict:
    site = plan.cfg["site"]
    return {
        "format": "railopt-batch/1",
        "sample_rate_hz": 1.0 / plan.dt_out,
        "vehicle": {
            "model": plan.model,
            **({"unit_id": bp.unit_id} if bp.unit_id is not None else {}),
            "global": dict(plan.reference),
            "local_mean": dict(plan.local_mean),
        },
        "site": {
            "id": site["id"],
            "bridge_length_m": float(plan.cfg["bridge"]["span_m"]),
            "healthy": bp.healthy,
        },
        "runs": [
            {
                "file": r.file,
                "speed_gps_mps": r.speed_gps_mps,
                "bridge_entry_time_s": round(r.bridge_entry_time_s, 4),
            }
            for r in bp.runs
        ],
    }


def batch_truth(plan: Plan, bp: BatchPlan, mril_cache: dict | None = None) -> dict:
    """``truth.json`` of a batch: FORMAT.md keys plus the static MR-IL figures.

    ``j0_mid``/``j0_area``: mid-span value (m/N) and area (m²/N) of the total static
    fundamental MR-IL (rail deflection at x under a unit load at x, x over the bridge:
    what the rail feels, track and bearings included).
    ``d1_true``/``d2_true``: Eq 24, ``100 (1 − healthy / damaged)``, on the deck's own
    flexural deflection at x under that load (percent), against the healthy deck of the
    same site and profile: the deck's deflection less the straight line between its two
    support displacements (zero on rigid supports), so that the rigid-body part of
    elastic bearings, which does not change with the deck's EI, is left out
    (:func:`railopt.simulate.bridge.deck_flexure`).
    ``d1_bridge_true``/``d2_bridge_true``: the same on the deck's deflection with its
    support displacements (the bridge's static deflection, bearings included; equal to
    ``d1_true``/``d2_true`` on rigid supports).
    """
    cache = {} if mril_cache is None else mril_cache

    def mril(key):
        if key not in cache:
            cache[key] = static_mril(plan.structures[key].build())
        return cache[key]

    cur = mril((bp.profile_index, bp.state_index))
    ref = mril((bp.profile_index, "healthy"))
    gkeys = GLOBAL_KEYS[plan.model]
    return {
        "damage_percent": bp.damage_percent,
        "profile_id": bp.profile_id,
        "runs": [r.local | {"speed_mps": r.speed_mps} for r in bp.runs],
        "global_actual": {k: bp.actual[k] for k in gkeys},
        "j0_mid": cur.mid("total"),
        "j0_area": cur.area("total"),
        "d1_true": 100 * (1 - ref.mid("deck") / cur.mid("deck")),
        "d2_true": 100 * (1 - ref.area("deck") / cur.area("deck")),
        "d1_bridge_true": 100 * (1 - ref.mid("bridge") / cur.mid("bridge")),
        "d2_bridge_true": 100 * (1 - ref.area("bridge") / cur.area("bridge")),
    }


def simulate_scenario(
    problem: Path,
    out: Path,
    runs: int | None = None,
    seed: int | None = None,
    *,
    workers: int | None = None,
    progress: bool = True,
) -> list[Path]:
    """Simulate every batch of a scenario and write them under ``out``.

    Parameters
    ----------
    problem : Path
        Scenario TOML file.
    out : Path
        Output folder (one sub-folder per batch).
    runs : int, optional
        Runs per batch (default: the scenario's).
    seed : int, optional
        Random seed (default: the scenario's).
    workers : int, optional
        Worker processes (default: every core; 1 runs in this process).
    progress : bool
        Show a progress bar on stderr.

    Returns
    -------
    list of Path
        The batch folders, in scenario order.
    """
    plan = plan_scenario(problem, runs, seed)
    out = Path(out)
    channels = ("bogie1_acc", "bogie1_pitch_rate") + (
        ("bogie2_acc", "bogie2_pitch_rate") if plan.model == CARRIAGE else ()
    )
    paths = [out / bp.name for bp in plan.batches]
    tasks = []
    for b, bp in enumerate(plan.batches):
        spec = plan.structures[(bp.profile_index, bp.state_index)]
        for i, r in enumerate(bp.runs):
            props = dict(bp.actual) | r.local
            where = (paths[b], r.file, channels, plan.cfg["noise"], plan.seed)
            tasks.append(
                (
                    b,
                    i,
                    spec,
                    plan.model,
                    props,
                    plan.profiles[bp.profile_index],
                    r.speed_mps,
                    plan.x1_start,
                    r.n_out,
                    plan.dt_out,
                    plan.substeps,
                    where,
                )
            )
    n_workers = default_workers(len(tasks), workers)
    pending = {b: set() for b in range(len(plan.batches))}
    mril_cache: dict = {}
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(tasks), desc="simulate", unit="run", file=sys.stderr, leave=False)

    def collect(result):
        b, i = result
        pending[b].add(i)
        if bar is not None:
            bar.update(1)
        bp = plan.batches[b]
        if len(pending[b]) == len(bp.runs):
            # The run files are written; the batch's metadata and truth close it.
            write_batch(paths[b], _batch_meta(plan, bp), {})
            write_json(paths[b] / "truth.json", batch_truth(plan, bp, mril_cache))

    if n_workers <= 1:
        _SOLVERS.clear()  # its keys name structures of this scenario only (see _SOLVERS)
        try:
            for task in tasks:
                collect(_run_task(task))
        finally:
            _SOLVERS.clear()
    else:
        with process_pool(n_workers) as pool:  # one BLAS thread per worker
            for fut in as_completed([pool.submit(_run_task, t) for t in tasks]):
                collect(fut.result())
    if bar is not None:
        bar.close()
    return paths


__all__ = ["load_scenario", "plan_scenario", "simulate_scenario", "batch_truth"]
