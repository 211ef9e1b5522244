"""Scenario files (``problems/*.toml``) → synthetic batches in ``railopt-batch/1``.

A scenario describes a site (plain track, a bridge in several states), a vehicle and its
fleet, and the runs. Tables and keys (SI units; every key but ``vehicle.parameters`` is
optional and defaults as shown in :data:`DEFAULTS`):

- ``extends = "other.toml"``: start from another scenario (path relative to this file)
  and override it table by table.
- ``[scenario]`` ``seed``, ``runs`` (per batch), ``sample_rate_hz``, ``substeps``
  (integration steps per sample).
- ``[site]`` ``id``, ``approach_m`` (plain track, or rigid ground for a bare beam, before
  the bridge at t = 0), ``tail_m`` (the record ends when the last axle is that far past
  the bridge), ``margin_m`` (modelled track beyond the vehicle at both ends).
- ``[bridge]`` ``span_m``, ``EI``, ``mass_per_m``, ``damping_ratio``, ``element_m``,
  ``scatter_sd`` (between deck elements, damaged states only), ``damage_percent`` (one
  bridge state per entry), ``state_names``; ``[bridge.soil]`` ``length_m``, ``k``, ``c``,
  ``mass`` (per sleeper), or ``length_m = 0`` for none, and ``k_far`` (N/m; none: ``k``
  throughout): a graded transition, the soil spring varying linearly from ``k`` at the
  abutment to ``k_far`` at ``length_m`` behind it and its damper in proportion
  (``c k(s) / k``); ``[bridge.bearing]`` ``k`` (N/m per support; none: rigid supports)
  and ``c`` (N s/m): elastic bearings, each end of the deck on a spring-damper to the
  ground.
- ``[track]`` the fields of :class:`railopt.simulate.track.TrackParams`; without this
  table the wheels run on the bare deck (Section 5 of the paper). ``[track.deck]``:
  other values of any of those fields for the track on the deck (``0 <= x <= span``)
  only, e.g. a thinner ballast bed on a culvert (``ballast_k``, ``subballast_k``,
  ``ballast_mass``) or stiffer pads; ``sleeper_spacing``, ``elements_per_bay``,
  ``gp_sd`` and ``gp_length`` run through and cannot differ there. On the deck the
  ballast and sub-ballast stiffness keep the Gaussian-process factor of the track.
- ``[profile]`` ``count`` (track realisations: irregularity and stiffness field),
  ``spectrum``, ``rms_m``, ``wavelength_min_m``, ``wavelength_max_m``.
- ``[vehicle]`` ``parameters`` (a table of ``problems/vehicles.toml``),
  ``global_noise_sd`` (relative noise on the global properties the simulator uses;
  geometry exact), ``mass_sd`` (relative sd of the body mass per run), ``inertia_sd``
  (relative sd of I/m about the mean ratio: I correlated with m) or ``inertia_ratio``
  (I = ratio × m), ``speed_range_mps`` (uniform per run) or ``speeds_mps`` (one batch
  per speed), ``same_fleet`` (the same vehicles in every batch), ``units`` (``"one"``:
  one unit of the class, its globals drawn once, records every batch; ``"per-batch"``:
  each batch recorded by another unit, its globals drawn anew with
  ``global_noise_sd``, as batches of a fleet come; written as ``vehicle.unit_id``).
- ``[gps]`` ``sd`` (relative speed error), ``large_probability``, ``large_range``
  (relative size of an occasional large error).
- ``[noise]`` ``relative_rms`` (white noise, fraction of each channel's RMS),
  ``acc_bias_mps2`` (constant accelerometer bias), ``rate_bias_radps`` (constant
  pitch-rate gyro bias, rad/s).

Each batch folder (``profile-1_state-3``, or ``speed-10_damage-5`` with a speed axis)
holds ``batch.json`` (reference globals), the run files, ``truth.json`` and
``truth_ap/`` (``truth.json``'s ``d1_true``/``d2_true`` are on the deck's own flexural
deflection: see :func:`batch_truth`). Results are deterministic for a seed: every random
draw comes from its own stream (``numpy.random.SeedSequence`` with a spawn key per
purpose, batch and run), so the first runs of a batch do not depend on how many runs are
asked for. A key left at its default leaves the structure as it was without the key.
"""

from __future__ import annotations

import copy
import math
import sys
import tomllib
from collections import OrderedDict
from concurrent.futures import as_completed
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from ..batch import CARRIAGE, GLOBAL_KEYS, LOCAL_KEYS, write_batch, write_json, write_table
from ..errors import InputError
from ..parallel import default_workers, process_pool
from ..vehicles import make_vehicle, parameter_sets
from .bridge import (
    BearingParams,
    BridgeParams,
    SoilParams,
    build_structure,
    deck_rigidity,
    static_mril,
)
from .coupled import StructureSolver, simulate_run
from .irregularity import SPECTRA, Profile, synthesize
from .track import UNIFORM_FIELDS, TrackFields, TrackParams, track_fields

DEFAULTS = {
    "scenario": {"seed": 1, "runs": 10, "sample_rate_hz": 1000.0, "substeps": 2},
    "site": {"id": "site", "approach_m": 120.0, "tail_m": 5.0, "margin_m": 10.0},
    "bridge": {
        "span_m": 10.2,
        "EI": 6.0e9,
        "mass_per_m": 1.2e4,
        "damping_ratio": 0.02,
        "element_m": 0.3,
        "scatter_sd": 0.05,
        "damage_percent": [0.0],
        "state_names": None,
        "soil": {"length_m": 3.0, "k": 3.0e8, "c": 8.0e4, "mass": 800.0, "k_far": None},
        "bearing": {"k": None, "c": 0.0},
    },
    "track": None,
    "profile": {
        "count": 1,
        "spectrum": "german-low",
        "rms_m": 1.0e-3,
        "wavelength_min_m": 1.0,
        "wavelength_max_m": 50.0,
    },
    "vehicle": {
        "parameters": None,
        "global_noise_sd": 0.0,
        "mass_sd": 0.0,
        "inertia_sd": 0.0,
        "inertia_ratio": None,
        "speed_range_mps": [30.0, 30.0],
        "speeds_mps": None,
        "same_fleet": False,
        "units": "one",
    },
    "gps": {"sd": 0.0, "large_probability": 0.0, "large_range": [0.05, 0.10]},
    "noise": {"relative_rms": 0.0, "acc_bias_mps2": 0.0, "rate_bias_radps": 0.0},
}
#: Geometry is known exactly (FORMAT.md); every other global property gets the noise.
EXACT = {"L_b", "L_v", "D"}
# Purposes of the random streams (the first entry of every spawn key).
_GLOBAL, _PROFILE, _STATE, _RUN, _NOISE = range(5)


def _merge(base: dict, over: dict, path: Path, where: str = "") -> dict:
    out = copy.deepcopy(base)
    for key, val in over.items():
        name = f"{where}{key}"
        if key not in base:
            raise InputError(f"{path}: unknown key {name!r}")
        if isinstance(base[key], dict) and not isinstance(val, dict):
            raise InputError(f"{path}: {name} must be a table")
        if isinstance(base[key], dict):
            out[key] = _merge(base[key], val, path, name + ".")
        else:
            out[key] = val
    return out


def _read_toml(path: Path) -> dict:
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise InputError(f"{path}: scenario file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{path}: not valid TOML ({exc})") from None


def load_scenario(path) -> dict:
    """Read a scenario file (following ``extends``) merged over :data:`DEFAULTS`.

    Raises
    ------
    InputError
        One line naming the file and the problem.
    """
    path = Path(path)
    chain, seen = [], set()
    p = path
    while True:
        if p.resolve() in seen:
            raise InputError(f"{path}: 'extends' loops back to {p}")
        seen.add(p.resolve())
        data = _read_toml(p)
        chain.append((p, data))
        parent = data.pop("extends", None)
        if parent is None:
            break
        p = p.parent / str(parent)
    cfg = copy.deepcopy(DEFAULTS)
    for p, data in reversed(chain):
        data = dict(data)
        track = data.pop("track", None)
        cfg = _merge(cfg, data, p)
        if track is not None:
            cfg["track"] = _merge_track(cfg["track"], track, p)
    _validate(cfg, path)
    return cfg


def _merge_track(base: dict | None, track, path: Path) -> dict:
    """``[track]`` (and its ``[track.deck]`` overrides) merged over ``base``: the track
    so far, or the :class:`TrackParams` defaults with no deck overrides."""
    if not isinstance(track, dict):
        raise InputError(f"{path}: track must be a table")
    if base is None:
        base = {f.name: f.default for f in fields(TrackParams)} | {"deck": {}}
    track = dict(track)
    deck = track.pop("deck", None)
    out = _merge(base, track, path, "track.")
    if deck is not None:
        if not isinstance(deck, dict):
            raise InputError(f"{path}: track.deck must be a table")
        for key in deck:
            if key in UNIFORM_FIELDS:
                raise InputError(
                    f"{path}: track.deck.{key} cannot differ on the deck "
                    "(the sleeper grid, rail mesh and stiffness field run through)"
                )
            if key == "deck" or key not in out:
                raise InputError(f"{path}: unknown key 'track.deck.{key}'")
        out["deck"] = out["deck"] | deck
    return out


def _validate(cfg: dict, path: Path) -> None:
    def positive(where, value, allow_zero=False):
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        ok = ok and math.isfinite(value) and (value >= 0 if allow_zero else value > 0)
        if not ok:
            kind = "non-negative" if allow_zero else "positive"
            raise InputError(f"{path}: {where} must be a {kind} number, got {value!r}")

    sc, site, br, veh = cfg["scenario"], cfg["site"], cfg["bridge"], cfg["vehicle"]
    for key in ("runs", "substeps"):
        if not isinstance(sc[key], int) or sc[key] < 1:
            raise InputError(f"{path}: scenario.{key} must be a positive integer")
    if not isinstance(sc["seed"], int) or sc["seed"] < 0:
        raise InputError(f"{path}: scenario.seed must be a non-negative integer")
    positive("scenario.sample_rate_hz", sc["sample_rate_hz"])
    for key in ("approach_m", "margin_m"):
        positive(f"site.{key}", site[key])
    positive("site.tail_m", site["tail_m"], allow_zero=True)
    for key in ("span_m", "EI", "mass_per_m", "element_m"):
        positive(f"bridge.{key}", br[key])
    for key in ("damping_ratio", "scatter_sd"):
        positive(f"bridge.{key}", br[key], allow_zero=True)
    for key in ("length_m", "k", "c", "mass"):
        positive(f"bridge.soil.{key}", br["soil"][key], allow_zero=True)
    if br["soil"]["k_far"] is not None:
        positive("bridge.soil.k_far", br["soil"]["k_far"])
        positive("bridge.soil.k (graded to k_far)", br["soil"]["k"])
    bearing = br["bearing"]
    positive("bridge.bearing.c", bearing["c"], allow_zero=True)
    if bearing["k"] is not None:
        positive("bridge.bearing.k", bearing["k"])
    elif bearing["c"] > 0:
        raise InputError(f"{path}: bridge.bearing.c needs bridge.bearing.k (elastic bearings)")
    damage = br["damage_percent"]
    if not isinstance(damage, list) or not damage:
        raise InputError(f"{path}: bridge.damage_percent must be a non-empty list")
    for d in damage:
        positive("bridge.damage_percent entries", d, allow_zero=True)
        if d >= 100:
            raise InputError(f"{path}: bridge.damage_percent entries must be below 100")
    names = br["state_names"]
    if names is not None and (not isinstance(names, list) or len(names) != len(damage)):
        raise InputError(f"{path}: bridge.state_names must list one name per damage state")
    if cfg["track"] is not None:
        track = dict(cfg["track"])
        for where, table in (("track.deck", track.pop("deck")), ("track", track)):
            for key, val in table.items():
                if key == "elements_per_bay":
                    if not isinstance(val, int) or val < 1:
                        raise InputError(f"{path}: {where}.{key} must be a positive integer")
                else:
                    positive(f"{where}.{key}", val, allow_zero=key.startswith("gp_"))
    prof = cfg["profile"]
    if not isinstance(prof["count"], int) or prof["count"] < 1:
        raise InputError(f"{path}: profile.count must be a positive integer")
    if prof["spectrum"] not in SPECTRA:
        raise InputError(f"{path}: profile.spectrum must be one of {', '.join(SPECTRA)}")
    positive("profile.rms_m", prof["rms_m"], allow_zero=True)
    positive("profile.wavelength_min_m", prof["wavelength_min_m"])
    positive("profile.wavelength_max_m", prof["wavelength_max_m"])
    if prof["wavelength_min_m"] >= prof["wavelength_max_m"]:
        raise InputError(f"{path}: profile.wavelength_min_m must be below wavelength_max_m")
    sets = parameter_sets()
    if veh["parameters"] not in sets:
        raise InputError(
            f"{path}: vehicle.parameters must name a table of problems/vehicles.toml "
            f"({', '.join(sets)}), got {veh['parameters']!r}"
        )
    for key in ("global_noise_sd", "mass_sd", "inertia_sd"):
        positive(f"vehicle.{key}", veh[key], allow_zero=True)
    if veh["inertia_ratio"] is not None:
        positive("vehicle.inertia_ratio", veh["inertia_ratio"])
    speeds = veh["speeds_mps"]
    if speeds is not None:
        if not isinstance(speeds, list) or not speeds:
            raise InputError(f"{path}: vehicle.speeds_mps must be a non-empty list")
        for s in speeds:
            positive("vehicle.speeds_mps entries", s)
    rng = veh["speed_range_mps"]
    if not isinstance(rng, list) or len(rng) != 2 or rng[0] > rng[1]:
        raise InputError(f"{path}: vehicle.speed_range_mps must be [low, high]")
    for s in rng:
        positive("vehicle.speed_range_mps entries", s)
    gps = cfg["gps"]
    positive("gps.sd", gps["sd"], allow_zero=True)
    positive("gps.large_probability", gps["large_probability"], allow_zero=True)
    if gps["large_probability"] > 1:
        raise InputError(f"{path}: gps.large_probability must be at most 1")
    lr = gps["large_range"]
    if not isinstance(lr, list) or len(lr) != 2 or not (0 <= lr[0] <= lr[1] < 1):
        raise InputError(f"{path}: gps.large_range must be [low, high] with 0 <= low <= high < 1")
    positive("noise.relative_rms", cfg["noise"]["relative_rms"], allow_zero=True)
    positive("noise.acc_bias_mps2", cfg["noise"]["acc_bias_mps2"], allow_zero=True)
    positive("noise.rate_bias_radps", cfg["noise"]["rate_bias_radps"], allow_zero=True)


def _rng(seed: int, *key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=key))


@dataclass(frozen=True, eq=False)
class StructureSpec:
    """Everything that defines one structure (picklable, for the worker processes)."""

    key: tuple
    bridge: BridgeParams
    deck_EI: np.ndarray
    track: TrackParams | None
    fields: TrackFields | None

    def build(self):
        return build_structure(self.bridge, self.deck_EI, self.track, self.fields)


@dataclass(frozen=True)
class RunPlan:
    """One run: its file, true and GPS speed, local properties and record length."""

    file: str
    speed_mps: float
    speed_gps_mps: float
    local: dict
    n_out: int
    bridge_entry_time_s: float


@dataclass(frozen=True, eq=False)
class BatchPlan:
    name: str
    profile_id: str
    profile_index: int
    state_index: int
    damage_percent: float
    healthy: bool | None
    runs: tuple[RunPlan, ...]
    #: The unit that records the batch and its actual globals (every key of the model).
    unit_id: str = "unit-1"
    actual: dict | None = None


@dataclass(frozen=True, eq=False)
class Plan:
    """A scenario resolved into batches, structures and per-run inputs."""

    cfg: dict
    seed: int
    model: str
    reference: dict
    actual: dict
    local_mean: dict
    x1_start: float
    dt_out: float
    substeps: int
    profiles: tuple[Profile, ...]
    structures: dict
    batches: tuple[BatchPlan, ...]


def plan_scenario(problem, runs: int | None = None, seed: int | None = None) -> Plan:
    """Resolve a scenario file into a :class:`Plan` (all random draws made here)."""
    cfg = load_scenario(problem)
    sc, site, br, veh_cfg = cfg["scenario"], cfg["site"], cfg["bridge"], cfg["vehicle"]
    seed = sc["seed"] if seed is None else int(seed)
    n_runs = sc["runs"] if runs is None else int(runs)
    if n_runs < 1:
        raise InputError(f"--runs must be at least 1, got {n_runs}")
    vehicle = parameter_sets()[veh_cfg["parameters"]]
    model = vehicle.model
    gkeys, lkeys = GLOBAL_KEYS[model], LOCAL_KEYS[model]
    reference = {k: float(getattr(vehicle, k)) for k in gkeys}
    if veh_cfg["units"] not in ("one", "per-batch"):
        raise InputError(f"{problem}: vehicle.units must be 'one' or 'per-batch'")

    def unit_globals(unit: int) -> dict:
        # unit 0 is the stream of the one-unit scenarios (their tables unchanged)
        g = _rng(seed, _GLOBAL) if unit == 0 else _rng(seed, _GLOBAL, unit)
        eps = g.standard_normal(len(gkeys))
        sd = veh_cfg["global_noise_sd"]
        actual = {
            k: reference[k] if k in EXACT else float(reference[k] * max(0.2, 1 + sd * e))
            for k, e in zip(gkeys, eps, strict=True)
        }
        # The simulator's wheelsets are part of the global properties too.
        return actual if model == CARRIAGE else actual | {"m_w": float(vehicle.m_w)}

    actual_full = unit_globals(0)
    local_mean = {k: float(getattr(vehicle, k)) for k in lkeys}
    offsets = vehicle.system().axle_offsets_m
    length = float(offsets[-1])
    span = float(br["span_m"])
    approach, tail, margin = site["approach_m"], site["tail_m"], site["margin_m"]
    x_min = -approach - length - margin
    x_max = span + tail + length + margin

    bridge, track = _structure_params(cfg)
    prof_cfg = cfg["profile"]
    profiles, fields_ = [], []
    for p in range(prof_cfg["count"]):
        profiles.append(
            synthesize(
                x_min - 5,
                x_max + 5,
                _rng(seed, _PROFILE, p, 0),
                name=prof_cfg["spectrum"],
                rms=prof_cfg["rms_m"],
                wavelength_min=prof_cfg["wavelength_min_m"],
                wavelength_max=prof_cfg["wavelength_max_m"],
            )
        )
        fields_.append(
            track_fields(track, x_min, x_max, _rng(seed, _PROFILE, p, 1)) if track else None
        )
    damage = [float(d) for d in br["damage_percent"]]
    names = br["state_names"] or [f"state-{i + 1}" for i in range(len(damage))]
    deck_EI = [
        deck_rigidity(bridge, d, br["scatter_sd"], _rng(seed, _STATE, s))
        for s, d in enumerate(damage)
    ]
    structures = {}
    for p in range(len(profiles)):
        for s in range(len(damage)):
            key = (p, s)
            structures[key] = StructureSpec(key, bridge, deck_EI[s], track, fields_[p])
        # The healthy reference of this profile (for d1_true / d2_true).
        structures[(p, "healthy")] = StructureSpec(
            (p, "healthy"), bridge, np.full(bridge.n_elements, bridge.EI), track, fields_[p]
        )

    fs = float(sc["sample_rate_hz"])
    speeds = veh_cfg["speeds_mps"]
    speed_axis = [None] if speeds is None else [float(v) for v in speeds]
    with_profile = len(profiles) > 1 or speeds is None
    gps = cfg["gps"]
    per_batch = veh_cfg["units"] == "per-batch"
    batches = []
    b = 0
    for p in range(len(profiles)):
        for v_fixed in speed_axis:
            for s, d in enumerate(damage):
                parts = ([f"profile-{p + 1}"] if with_profile else []) + (
                    [f"speed-{v_fixed:g}"] if v_fixed is not None else []
                )
                name = "_".join(parts + [names[s]])
                run_key = 0 if veh_cfg["same_fleet"] else b
                plans = []
                for i in range(n_runs):
                    rng = _rng(seed, _RUN, run_key, i)
                    local = _draw_local(model, local_mean, veh_cfg, rng)
                    lo, hi = veh_cfg["speed_range_mps"]
                    u_speed = rng.uniform(lo, hi)
                    speed = v_fixed if v_fixed is not None else float(u_speed)
                    err = gps["sd"] * rng.standard_normal()
                    if rng.uniform() < gps["large_probability"]:
                        lo_e, hi_e = gps["large_range"]
                        err = rng.choice([-1.0, 1.0]) * rng.uniform(lo_e, hi_e)
                    duration = (approach + span + length + tail) / speed
                    plans.append(
                        RunPlan(
                            file=f"run_{i:03d}.csv.gz",
                            speed_mps=speed,
                            speed_gps_mps=round(speed * (1 + err), 2),
                            local=local,
                            n_out=int(math.floor(duration * fs)) + 1,
                            bridge_entry_time_s=approach / speed,
                        )
                    )
                batches.append(
                    BatchPlan(
                        name=name,
                        profile_id=f"profile-{p + 1}",
                        profile_index=p,
                        state_index=s,
                        damage_percent=d,
                        healthy=True if d == 0 else None,
                        runs=tuple(plans),
                        unit_id=f"unit-{b + 1}" if per_batch else "unit-1",
                        actual=unit_globals(b + 1) if per_batch else actual_full,
                    )
                )
                b += 1
    return Plan(
        cfg=cfg,
        seed=seed,
        model=model,
        reference=reference,
        actual=actual_full,
        local_mean=local_mean,
        x1_start=-approach,
        dt_out=1.0 / fs,
        substeps=sc["substeps"],
        profiles=tuple(profiles),
        structures=structures,
        batches=tuple(batches),
    )


def _structure_params(cfg: dict) -> tuple[BridgeParams, TrackParams | None]:
    """The bridge (deck, bearings, soil, the deck's track) and the track of a scenario."""
    br, track_cfg = cfg["bridge"], cfg["track"]
    soil_cfg, bearing_cfg = br["soil"], br["bearing"]
    soil = None
    if soil_cfg["length_m"] > 0 and track_cfg is not None:
        soil = SoilParams(
            soil_cfg["length_m"],
            soil_cfg["k"],
            soil_cfg["c"],
            soil_cfg["mass"],
            k_far=soil_cfg["k_far"],
        )
    bearing = None
    if bearing_cfg["k"] is not None:
        bearing = BearingParams(bearing_cfg["k"], bearing_cfg["c"])
    track = deck_track = None
    if track_cfg is not None:
        params = {k: v for k, v in track_cfg.items() if k != "deck"}
        track = TrackParams(**params)
        if track_cfg["deck"]:
            deck_track = TrackParams(**(params | track_cfg["deck"]))
    bridge = BridgeParams(
        float(br["span_m"]),
        br["EI"],
        br["mass_per_m"],
        br["damping_ratio"],
        br["element_m"],
        soil,
        bearing=bearing,
        deck_track=deck_track,
    )
    return bridge, track


def _draw_local(model: str, mean: dict, veh_cfg: dict, rng) -> dict:
    m_key, i_key = LOCAL_KEYS[model]
    m_mean, i_mean = mean[m_key], mean[i_key]
    m = m_mean * max(0.3, 1 + veh_cfg["mass_sd"] * rng.standard_normal())
    e_i = rng.standard_normal()
    if veh_cfg["inertia_ratio"] is not None:
        inertia = veh_cfg["inertia_ratio"] * m
    else:
        # Inertia follows the mass (a heavier load is spread along the body) with a
        # scatter of its own.
        inertia = i_mean * (m / m_mean) * max(0.3, 1 + veh_cfg["inertia_sd"] * e_i)
    return {m_key: float(m), i_key: float(inertia)}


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
    sig = _noisy(rec.signals, noise, _rng(seed, _NOISE, b, i))
    write_table(folder / file, {"time_s": t} | {c: sig[c] for c in channels})
    wheel = rec.wheel_m
    cols = {"time_s": t} | {f"axle{j + 1}_m": wheel[:, j] for j in range(wheel.shape[1])}
    write_table(folder / "truth_ap" / f"{file[: -len('.csv.gz')]}.csv", cols)
    return b, i


def _noisy(signals: dict, noise: dict, rng) -> dict:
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
            "unit_id": bp.unit_id,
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
