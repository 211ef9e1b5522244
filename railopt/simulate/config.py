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
  ``global_noise_sd``, as batches of a fleet come; an integer N: a fleet of N units,
  each batch recorded by one of them drawn at random, so units recur), ``name_units``
  (write the unit as ``vehicle.unit_id``; false: the records do not say which unit ran),
  ``fleet_seed`` (with a fleet of N units: their globals drawn from this seed instead of
  the scenario's, so scenarios of several sites share one fleet, as a network's routes
  do) and ``roster`` (with a fleet: the unit, 1..N, that records each batch, in the
  simulator's batch order, instead of a random one).
- ``[gps]`` ``sd`` (relative speed error), ``large_probability``, ``large_range``
  (relative size of an occasional large error).
- ``[noise]`` ``relative_rms`` (white noise, fraction of each channel's RMS),
  ``acc_bias_mps2`` (constant accelerometer bias), ``rate_bias_radps`` (constant
  pitch-rate gyro bias, rad/s).

Each batch folder (``profile-1_state-3``, or ``speed-10_damage-5`` with a speed axis)
holds ``batch.json`` (reference globals), the run files, ``truth.json`` and
``truth_ap/`` (``truth.json``'s ``d1_true``/``d2_true`` are on the deck's own flexural
deflection, ``d1_bridge_true``/``d2_bridge_true`` on the deck with its bearings: see
:func:`batch_truth`). Results are deterministic for a seed: every random
draw comes from its own stream (``numpy.random.SeedSequence`` with a spawn key per
purpose, batch and run), so the first runs of a batch do not depend on how many runs are
asked for. A key left at its default leaves the structure as it was without the key.
"""

from __future__ import annotations

import copy
import math
import tomllib
from dataclasses import fields
from pathlib import Path

from ..errors import InputError
from ..vehicles import parameter_sets
from .irregularity import SPECTRA
from .track import UNIFORM_FIELDS, TrackParams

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
        "name_units": True,
        "fleet_seed": None,
        "roster": None,
    },
    "gps": {"sd": 0.0, "large_probability": 0.0, "large_range": [0.05, 0.10]},
    "noise": {"relative_rms": 0.0, "acc_bias_mps2": 0.0, "rate_bias_radps": 0.0},
}
#: Geometry is known exactly (FORMAT.md); every other global property gets the noise.
EXACT = {"L_b", "L_v", "D"}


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


def _positive_checker(path: Path):
    """``positive(where, value, allow_zero=False)``: an InputError naming ``path`` unless
    ``value`` is a finite positive (or, allowed, zero) number."""

    def positive(where, value, allow_zero=False):
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        ok = ok and math.isfinite(value) and (value >= 0 if allow_zero else value > 0)
        if not ok:
            kind = "non-negative" if allow_zero else "positive"
            raise InputError(f"{path}: {where} must be a {kind} number, got {value!r}")

    return positive


def _validate(cfg: dict, path: Path) -> None:
    """Raise InputError (naming ``path`` and the key) unless every value is usable."""
    _validate_scenario(cfg["scenario"], cfg["site"], path)
    _validate_bridge(cfg["bridge"], path)
    _validate_track(cfg["track"], cfg["profile"], path)
    _validate_vehicle(cfg["vehicle"], path)
    _validate_gps_noise(cfg["gps"], cfg["noise"], path)


def _validate_scenario(sc: dict, site: dict, path: Path) -> None:
    """``[scenario]`` and ``[site]``."""
    positive = _positive_checker(path)
    for key in ("runs", "substeps"):
        if not isinstance(sc[key], int) or sc[key] < 1:
            raise InputError(f"{path}: scenario.{key} must be a positive integer")
    if not isinstance(sc["seed"], int) or sc["seed"] < 0:
        raise InputError(f"{path}: scenario.seed must be a non-negative integer")
    positive("scenario.sample_rate_hz", sc["sample_rate_hz"])
    for key in ("approach_m", "margin_m"):
        positive(f"site.{key}", site[key])
    positive("site.tail_m", site["tail_m"], allow_zero=True)


def _validate_bridge(br: dict, path: Path) -> None:
    """``[bridge]`` with its soil and bearings."""
    positive = _positive_checker(path)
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


def _validate_track(track_cfg: dict | None, prof: dict, path: Path) -> None:
    """``[track]`` (with ``[track.deck]``) and ``[profile]``."""
    positive = _positive_checker(path)
    if track_cfg is not None:
        track = dict(track_cfg)
        for where, table in (("track.deck", track.pop("deck")), ("track", track)):
            for key, val in table.items():
                if key == "elements_per_bay":
                    if not isinstance(val, int) or val < 1:
                        raise InputError(f"{path}: {where}.{key} must be a positive integer")
                else:
                    positive(f"{where}.{key}", val, allow_zero=key.startswith("gp_"))
    if not isinstance(prof["count"], int) or prof["count"] < 1:
        raise InputError(f"{path}: profile.count must be a positive integer")
    if prof["spectrum"] not in SPECTRA:
        raise InputError(f"{path}: profile.spectrum must be one of {', '.join(SPECTRA)}")
    positive("profile.rms_m", prof["rms_m"], allow_zero=True)
    positive("profile.wavelength_min_m", prof["wavelength_min_m"])
    positive("profile.wavelength_max_m", prof["wavelength_max_m"])
    if prof["wavelength_min_m"] >= prof["wavelength_max_m"]:
        raise InputError(f"{path}: profile.wavelength_min_m must be below wavelength_max_m")


def _validate_vehicle(veh: dict, path: Path) -> None:
    """``[vehicle]``."""
    positive = _positive_checker(path)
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
    units = veh["units"]
    fleet = isinstance(units, int) and not isinstance(units, bool) and units >= 1
    if units not in ("one", "per-batch") and not fleet:
        raise InputError(
            f"{path}: vehicle.units must be 'one', 'per-batch' or a fleet size (an integer "
            f">= 1), got {units!r}"
        )
    if not isinstance(veh["name_units"], bool):
        raise InputError(f"{path}: vehicle.name_units must be true or false")
    seed = veh["fleet_seed"]
    if seed is not None and (not fleet or not isinstance(seed, int) or isinstance(seed, bool)):
        raise InputError(f"{path}: vehicle.fleet_seed must be an integer, with units = N")
    roster = veh["roster"]
    if roster is not None and not (
        fleet
        and isinstance(roster, list)
        and roster
        and all(isinstance(u, int) and not isinstance(u, bool) and 1 <= u <= units for u in roster)
    ):
        raise InputError(
            f"{path}: vehicle.roster must be a non-empty list of units 1..N, with units = N"
        )
    rng = veh["speed_range_mps"]
    if not isinstance(rng, list) or len(rng) != 2 or rng[0] > rng[1]:
        raise InputError(f"{path}: vehicle.speed_range_mps must be [low, high]")
    for s in rng:
        positive("vehicle.speed_range_mps entries", s)


def _validate_gps_noise(gps: dict, noise: dict, path: Path) -> None:
    """``[gps]`` and ``[noise]``."""
    positive = _positive_checker(path)
    positive("gps.sd", gps["sd"], allow_zero=True)
    positive("gps.large_probability", gps["large_probability"], allow_zero=True)
    if gps["large_probability"] > 1:
        raise InputError(f"{path}: gps.large_probability must be at most 1")
    lr = gps["large_range"]
    if not isinstance(lr, list) or len(lr) != 2 or not (0 <= lr[0] <= lr[1] < 1):
        raise InputError(f"{path}: gps.large_range must be [low, high] with 0 <= low <= high < 1")
    positive("noise.relative_rms", noise["relative_rms"], allow_zero=True)
    positive("noise.acc_bias_mps2", noise["acc_bias_mps2"], allow_zero=True)
    positive("noise.rate_bias_radps", noise["rate_bias_radps"], allow_zero=True)
