"""Shared fixtures: a small valid batch written with the project's own writer."""

from __future__ import annotations

import gzip
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from railopt.batch import write_batch
from railopt.newmark import forward_signals
from railopt.vehicles import parameter_sets

#: Copy of ../shared/samples/sample-bridge (an independent simulator), kept in the repo so
#: that a clean clone can test on it.
SAMPLES = Path(__file__).resolve().parent / "data" / "sample-bridge"


def random_profile(x, rms=1e-3, lam_min=1.0, lam_max=50.0, seed=0):
    """Random profile (m) at positions ``x`` (m): random-phase sines, amplitude ∝ λ."""
    rng = np.random.default_rng(seed)
    lams = np.geomspace(lam_min, lam_max, 80)
    amp = lams / lams.max()
    phase = rng.uniform(0, 2 * np.pi, len(lams))
    a = rng.normal(size=len(lams)) * amp
    p = np.sum(a[:, None] * np.sin(2 * np.pi * x[None, :] / lams[:, None] + phase[:, None]), 0)
    dp = np.sum(
        a[:, None]
        * (2 * np.pi / lams[:, None])
        * np.cos(2 * np.pi * x[None, :] / lams[:, None] + phase[:, None]),
        0,
    )
    s = rms / p.std()
    return p * s, dp * s


def wheel_inputs(system, profile_fn, t, speed, x0):
    """Wheel displacement and rate (N, n_axles) from a profile function of position."""
    n = system.n_axles
    r, rd = np.zeros((len(t), n)), np.zeros((len(t), n))
    for h, off in enumerate(system.axle_offsets_m):
        p, dp = profile_fn(x0 + speed * t - off)
        r[:, h], rd[:, h] = p, speed * dp
    return r - r[0], rd


def carriage_meta(veh, fs, meta_runs, site_id="test-site", healthy=True) -> dict:
    """``batch.json`` of a carriage batch with ``veh``'s properties as the reference."""
    keys = ("m_b", "I_b", "m_w", "k_p", "c_p", "k_s", "c_s", "L_b", "L_v")
    return {
        "format": "railopt-batch/1",
        "sample_rate_hz": fs,
        "vehicle": {
            "model": "carriage-4axle",
            "global": {k: getattr(veh, k) for k in keys},
            "local_mean": {"m_v": veh.m_v, "I_v": veh.I_v},
        },
        "site": {"id": site_id, "bridge_length_m": 10.0, "healthy": healthy},
        "runs": meta_runs,
    }


def make_batch(folder: Path, n_runs=2, seconds=2.0, fs=500.0, seed=0):
    """A carriage batch on rigid track with a random profile (reference properties)."""
    veh = parameter_sets()["table4"]
    sysm = veh.system()
    t = np.arange(int(seconds * fs)) / fs
    runs, meta_runs = {}, []
    for i in range(n_runs):
        v = 30.0 + i
        r, rd = wheel_inputs(sysm, lambda x: random_profile(x, seed=seed), t, v, 0.0)
        sig = forward_signals(sysm, r, rd, 1 / fs)
        cols = {"time_s": t} | {c: sig[c] for c in sysm.channels}
        fname = f"run_{i:03d}.csv.gz" if i % 2 == 0 else f"run_{i:03d}.csv"
        runs[fname] = cols
        meta_runs.append({"file": fname, "speed_gps_mps": v, "bridge_entry_time_s": 1.5})
    meta = carriage_meta(veh, fs, meta_runs)
    write_batch(folder, meta, runs)
    return folder


@pytest.fixture
def batch_dir(tmp_path):
    return make_batch(tmp_path / "batch")


@pytest.fixture
def sample_copy(tmp_path):
    dst = tmp_path / "healthy"
    shutil.copytree(SAMPLES / "healthy", dst)
    return dst


def edit_json(path: Path, fn):
    data = json.loads(path.read_text())
    fn(data)
    path.write_text(json.dumps(data))


def rewrite_csv(path: Path, fn):
    """Apply ``fn`` to the list of text lines of a run file (.csv or .csv.gz)."""
    if path.name.endswith(".gz"):
        with gzip.open(path, "rt") as f:
            lines = f.read().splitlines()
        with gzip.open(path, "wt") as f:
            f.write("\n".join(fn(lines)) + "\n")
    else:
        lines = path.read_text().splitlines()
        path.write_text("\n".join(fn(lines)) + "\n")


def scale_columns(folder: Path, factors: dict) -> Path:
    """Multiply the named columns of every run file of a batch folder by their factor
    (other units, other sign conventions)."""

    def scale(lines):
        head = lines[0].split(",")
        out = [lines[0]]
        for ln in lines[1:]:
            vals = ln.split(",")
            out.append(
                ",".join(
                    repr(float(v) * factors[h]) if h in factors else v
                    for h, v in zip(head, vals, strict=True)
                )
            )
        return out

    for f in sorted(folder.glob("run_*.csv*")):
        rewrite_csv(f, scale)
    return folder
