"""Run properties: the global vehicle properties and each run's local ones.

This is the schema of ``railopt profile --properties FILE`` and of
``calibration.json``: ``{"global": {...}, "runs": [{"file", "m_v", "I_v",
"speed_mps"}]}``. Runs are matched by ``file``; keys in ``global`` override the batch's
reference values; runs or keys not given fall back to the site means and GPS speeds.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

from .batch import CARRIAGE, HALFCAR, LOCAL_KEYS, Batch
from .errors import BatchError, InputError
from .vehicles import Carriage, HalfCar, halfcar_for_bogie, make_vehicle

ANALYSIS_MODELS = {"carriage": CARRIAGE, "halfcar": HALFCAR}

#: What a half-car analysis of a carriage batch takes for the runs' body masses: the site
#: means (Section 6.2) or those of the carriage calibration.
HALFCAR_MASSES = ("site-mean", "calibrated")


@dataclass(frozen=True)
class RunProperties:
    """Local properties of one run: body mass/inertia (kg, kg m²) and speed (m/s)."""

    file: str
    local: dict
    speed_mps: float


@dataclass(frozen=True)
class Properties:
    """Global properties of the batch's vehicle and the local ones of every run."""

    model: str
    global_: dict
    runs: tuple[RunProperties, ...]
    extra: dict = field(default_factory=dict)

    def vehicle(self, i: int, analysis: str = "carriage") -> Carriage | HalfCar:
        """The vehicle of run ``i`` as the analysis model sees it.

        ``analysis="halfcar"`` on a carriage batch gives the half-car of Table 6
        standing for bogie 1 (its axle load includes the run's body share).
        """
        props = dict(self.global_) | dict(self.runs[i].local)
        veh = make_vehicle(self.model, props)
        if ANALYSIS_MODELS[analysis] == self.model:
            return veh
        if self.model == CARRIAGE and analysis == "halfcar":
            return halfcar_for_bogie(veh)
        raise InputError(
            f"a {self.model} batch cannot be analysed with the {analysis} model"
            + (" (use --model halfcar)" if analysis == "carriage" else "")
        )

    def to_json(self) -> dict:
        runs = [{"file": r.file, **r.local, "speed_mps": r.speed_mps} for r in self.runs]
        return {"global": dict(self.global_), "runs": runs, **self.extra}


def default_properties(batch: Batch) -> Properties:
    """Reference global properties, site means and GPS speeds of a batch."""
    local = {k: batch.vehicle.local_mean[k] for k in LOCAL_KEYS[batch.vehicle.model]}
    runs = tuple(RunProperties(r.file, dict(local), r.speed_gps_mps) for r in batch.runs)
    return Properties(batch.vehicle.model, dict(batch.vehicle.global_), runs)


def _number(value, where, path) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise BatchError(path, f"{where} must be a finite number, got {value!r}")
    if value <= 0:
        raise BatchError(path, f"{where} must be positive, got {value!r}")
    return float(value)


def read_properties(path, batch: Batch) -> Properties:
    """Properties from a JSON file, on top of the batch's defaults (see module doc)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise BatchError(path, "file not found") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise BatchError(path, f"cannot be read as JSON ({exc})") from None
    if not isinstance(data, dict):
        raise BatchError(path, "must hold a JSON object")
    base = default_properties(batch)
    glob = dict(base.global_)
    for k, v in (data.get("global") or {}).items():
        glob[k] = _number(v, f"global.{k}", path)
    by_file = {}
    for i, rp in enumerate(data.get("runs") or []):
        if not isinstance(rp, dict) or "file" not in rp:
            raise BatchError(path, f"runs[{i}] must be an object with a file")
        by_file[str(rp["file"])] = rp
    known = {r.file for r in batch.runs}
    unknown = sorted(set(by_file) - known)
    if unknown:
        raise BatchError(path, f"run file {unknown[0]} is not in the batch")
    runs = []
    for r in base.runs:
        rp = by_file.get(r.file, {})
        local = {
            k: _number(rp[k], f"{r.file}.{k}", path) if k in rp else v for k, v in r.local.items()
        }
        speed = (
            _number(rp["speed_mps"], f"{r.file}.speed_mps", path)
            if "speed_mps" in rp
            else (r.speed_mps)
        )
        runs.append(RunProperties(r.file, local, speed))
    return Properties(base.model, glob, tuple(runs))
