"""Scenario → plan: the structures, units, runs and batches to simulate, every random draw
from its own seeded stream (see :mod:`railopt.simulate.config` for the file format)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..batch import CARRIAGE, GLOBAL_KEYS, LOCAL_KEYS
from ..errors import InputError
from ..vehicles import parameter_sets
from .bridge import (
    BearingParams,
    BridgeParams,
    SoilParams,
    build_structure,
    deck_rigidity,
)
from .config import EXACT, load_scenario
from .irregularity import Profile, synthesize
from .track import TrackFields, TrackParams, track_fields

# Purposes of the random streams (the first entry of every spawn key).
_GLOBAL, _PROFILE, _STATE, _RUN, _NOISE, _FLEET = range(6)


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
    #: The unit that records the batch (None: not written) and its actual globals (every
    #: key of the model).
    unit_id: str | None = "unit-1"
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


def _unit_globals(seed: int, unit: int, vehicle, sd: float) -> dict:
    """The actual globals of unit ``unit`` of the class: each drawn within ``sd`` of the
    reference (the geometry exact). Unit 0 is the stream of the one-unit scenarios."""
    model = vehicle.model
    gkeys = GLOBAL_KEYS[model]
    g = _rng(seed, _GLOBAL) if unit == 0 else _rng(seed, _GLOBAL, unit)
    eps = g.standard_normal(len(gkeys))
    actual = {
        k: float(getattr(vehicle, k))
        if k in EXACT
        else float(getattr(vehicle, k) * max(0.2, 1 + sd * e))
        for k, e in zip(gkeys, eps, strict=True)
    }
    # The simulator's wheelsets are part of the global properties too.
    return actual if model == CARRIAGE else actual | {"m_w": float(vehicle.m_w)}


def _unit_of(units, b: int, seed: int, roster=None) -> int:
    """The unit that records batch ``b``: 0 (the one unit), ``b + 1`` (a unit per batch)
    or, for a fleet of N units, the roster's (cycled) or one of 1..N drawn from the
    fleet's own stream."""
    if units == "one":
        return 0
    if units == "per-batch":
        return b + 1
    if roster:
        return int(roster[b % len(roster)])
    return 1 + int(_rng(seed, _FLEET, b).integers(int(units)))


def _track_realisations(cfg: dict, track, x_min: float, x_max: float, seed: int):
    """Every profile realisation: the unloaded irregularity and the track's stiffness
    field (None without a track), from their own streams."""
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
    return profiles, fields_


def _structures(n_profiles: int, bridge, deck_EI: list, track, fields_) -> dict:
    """A structure per (profile, state), and each profile's healthy reference (for
    d1_true / d2_true) under ``(p, "healthy")``."""
    structures = {}
    for p in range(n_profiles):
        for s, ei in enumerate(deck_EI):
            structures[(p, s)] = StructureSpec((p, s), bridge, ei, track, fields_[p])
        structures[(p, "healthy")] = StructureSpec(
            (p, "healthy"), bridge, np.full(bridge.n_elements, bridge.EI), track, fields_[p]
        )
    return structures


def _run_plan(i: int, rng, cfg: dict, local_mean: dict, model: str, v_fixed, length: float):
    """Run ``i`` of a batch: its body mass and inertia, speed, GPS speed and length."""
    veh_cfg, gps, site = cfg["vehicle"], cfg["gps"], cfg["site"]
    local = _draw_local(model, local_mean, veh_cfg, rng)
    lo, hi = veh_cfg["speed_range_mps"]
    u_speed = rng.uniform(lo, hi)
    speed = v_fixed if v_fixed is not None else float(u_speed)
    err = gps["sd"] * rng.standard_normal()
    if rng.uniform() < gps["large_probability"]:
        lo_e, hi_e = gps["large_range"]
        err = rng.choice([-1.0, 1.0]) * rng.uniform(lo_e, hi_e)
    approach = site["approach_m"]
    duration = (approach + float(cfg["bridge"]["span_m"]) + length + site["tail_m"]) / speed
    return RunPlan(
        file=f"run_{i:03d}.csv.gz",
        speed_mps=speed,
        speed_gps_mps=round(speed * (1 + err), 2),
        local=local,
        n_out=int(math.floor(duration * float(cfg["scenario"]["sample_rate_hz"]))) + 1,
        bridge_entry_time_s=approach / speed,
    )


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
    sd = veh_cfg["global_noise_sd"]
    actual_full = _unit_globals(seed, 0, vehicle, sd)
    # A fleet shared by several scenarios (sites) draws its units from its own seed.
    fleet_seed = seed if veh_cfg["fleet_seed"] is None else int(veh_cfg["fleet_seed"])
    local_mean = {k: float(getattr(vehicle, k)) for k in LOCAL_KEYS[model]}
    length = float(vehicle.system().axle_offsets_m[-1])
    span = float(br["span_m"])
    x_min = -site["approach_m"] - length - site["margin_m"]
    x_max = span + site["tail_m"] + length + site["margin_m"]
    bridge, track = _structure_params(cfg)
    profiles, fields_ = _track_realisations(cfg, track, x_min, x_max, seed)
    damage = [float(d) for d in br["damage_percent"]]
    names = br["state_names"] or [f"state-{i + 1}" for i in range(len(damage))]
    deck_EI = [
        deck_rigidity(bridge, d, br["scatter_sd"], _rng(seed, _STATE, s))
        for s, d in enumerate(damage)
    ]
    speeds = veh_cfg["speeds_mps"]
    speed_axis = [None] if speeds is None else [float(v) for v in speeds]
    with_profile = len(profiles) > 1 or speeds is None
    batches = []
    for p in range(len(profiles)):
        for v_fixed in speed_axis:
            for s, d in enumerate(damage):
                b = len(batches)
                unit = _unit_of(veh_cfg["units"], b, seed, veh_cfg["roster"])
                parts = ([f"profile-{p + 1}"] if with_profile else []) + (
                    [f"speed-{v_fixed:g}"] if v_fixed is not None else []
                )
                run_key = 0 if veh_cfg["same_fleet"] else b
                plans = tuple(
                    _run_plan(
                        i, _rng(seed, _RUN, run_key, i), cfg, local_mean, model, v_fixed, length
                    )  # fmt: skip
                    for i in range(n_runs)
                )
                batches.append(
                    BatchPlan(
                        name="_".join(parts + [names[s]]),
                        profile_id=f"profile-{p + 1}",
                        profile_index=p,
                        state_index=s,
                        damage_percent=d,
                        healthy=True if d == 0 else None,
                        runs=plans,
                        unit_id=f"unit-{max(unit, 1)}" if veh_cfg["name_units"] else None,
                        actual=_unit_globals(fleet_seed, unit, vehicle, sd)
                        if unit
                        else actual_full,
                    )
                )
    return Plan(
        cfg=cfg,
        seed=seed,
        model=model,
        reference={k: float(getattr(vehicle, k)) for k in GLOBAL_KEYS[model]},
        actual=actual_full,
        local_mean=local_mean,
        x1_start=-site["approach_m"],
        dt_out=1.0 / float(sc["sample_rate_hz"]),
        substeps=sc["substeps"],
        profiles=tuple(profiles),
        structures=_structures(len(profiles), bridge, deck_EI, track, fields_),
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
