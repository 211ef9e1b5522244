"""Scenario files → batches: layout, truth, consistency with the vehicle model, determinism."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from railopt.batch import read_batch, read_truth, read_truth_ap
from railopt.cli import main
from railopt.errors import InputError
from railopt.newmark import forward_signals
from railopt.simulate.scenarios import batch_truth, load_scenario, plan_scenario, simulate_scenario
from railopt.vehicles import make_vehicle

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = ROOT / "problems"
SAMPLES = Path(__file__).resolve().parent / "data" / "sample-bridge"


def small_blind(tmp_path: Path, extra: str = "", name="small.toml") -> Path:
    p = tmp_path / name
    p.write_text(
        f'extends = "{(PROBLEMS / "blind-test.toml").as_posix()}"\n'
        "[scenario]\nruns = 2\n[site]\napproach_m = 25.0\n"
        "[bridge]\ndamage_percent = [0.0, 10.0]\n[profile]\ncount = 1\n" + extra
    )
    return p


@pytest.fixture(scope="module")
def blind_batches(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("blind")
    out = tmp / "out"
    return simulate_scenario(small_blind(tmp), out, workers=1, progress=False)


def keys_tree(d):
    if isinstance(d, dict):
        return {k: keys_tree(v) for k, v in d.items() if k != "runs"}
    return None


def test_layout_matches_the_samples(blind_batches):
    assert [p.name for p in blind_batches] == ["profile-1_state-1", "profile-1_state-2"]
    sample_meta = json.loads((SAMPLES / "healthy" / "batch.json").read_text())
    sample_truth = json.loads((SAMPLES / "healthy" / "truth.json").read_text())
    for path in blind_batches:
        meta = json.loads((path / "batch.json").read_text())
        truth = read_truth(path)
        # the optional vehicle.unit_id (FORMAT.md), which the samples do not carry
        assert meta["vehicle"].pop("unit_id").startswith("unit-")
        assert keys_tree(meta) == keys_tree(sample_meta)
        assert list(meta) == list(sample_meta)
        # the samples' keys in their order, then what this simulator writes beside them
        # ("a simulator may write more", FORMAT.md): Eq 24 on the deck with its bearings
        assert list(truth) == [*sample_truth, "d1_bridge_true", "d2_bridge_true"]
        assert set(truth["runs"][0]) == set(sample_truth["runs"][0])
        assert set(meta["runs"][0]) == set(sample_meta["runs"][0])
        batch = read_batch(path)
        for run, t in zip(batch.runs, truth["runs"], strict=True):
            ap = read_truth_ap(path, run.stem)
            assert list(ap) == ["time_s", "axle1_m", "axle2_m", "axle3_m", "axle4_m"]
            np.testing.assert_allclose(ap["time_s"], run.time_s, atol=1e-9)
            # Axle 1 reaches the bridge after the approach, at the true speed.
            assert run.bridge_entry_time_s * t["speed_mps"] == pytest.approx(25.0, abs=0.01)
            # Wheels start on the track under their static load (about 0.7 mm down).
            assert 3e-4 < np.mean([ap[f"axle{j}_m"][0] for j in range(1, 5)]) < 3e-3
    healthy = [read_batch(p).site.healthy for p in blind_batches]
    assert healthy == [True, None]
    t0, t1 = read_truth(blind_batches[0]), read_truth(blind_batches[1])
    assert t0["d1_true"] == 0.0 and t0["d2_true"] == 0.0
    assert t1["d1_bridge_true"] == t1["d1_true"] and t1["d2_bridge_true"] == t1["d2_true"]
    assert 7.0 < t1["d1_true"] < 12.0 and 7.0 < t1["d2_true"] < 12.0
    assert t1["j0_mid"] > t0["j0_mid"] > 0 and t1["j0_area"] > t0["j0_area"] > 0


def forward_check(path: Path, tol=0.01):
    batch, truth = read_batch(path), read_truth(path)
    for run, t in zip(batch.runs, truth["runs"], strict=True):
        props = dict(truth["global_actual"]) | t
        if batch.vehicle.model == "halfcar-2axle":
            props["m_w"] = 0.0
        system = make_vehicle(batch.vehicle.model, props).system()
        ap = read_truth_ap(path, run.stem)
        r = np.column_stack([ap[f"axle{j + 1}_m"] for j in range(system.n_axles)])
        r = r - r[0]
        sig = forward_signals(system, r, np.gradient(r, batch.dt, axis=0), batch.dt)
        for c in system.channels:
            x = run.signals[c]
            err = np.sqrt(np.mean((sig[c] - x) ** 2)) / np.sqrt(np.mean(x**2))
            assert err < tol, (path.name, run.file, c, err)


def test_forward_model_over_truth_ap_gives_the_signals(blind_batches):
    for path in blind_batches:
        forward_check(path)


def test_halfcar_batch(tmp_path):
    p = tmp_path / "beam.toml"
    p.write_text(
        f'extends = "{(PROBLEMS / "mril-beam.toml").as_posix()}"\n'
        "[scenario]\nruns = 2\n[bridge]\ndamage_percent = [5.0]\nstate_names = ['damage-5']\n"
        "[vehicle]\nspeeds_mps = [15.0]\n[profile]\nrms_m = 1e-3\n"
    )
    (path,) = simulate_scenario(p, tmp_path / "out", workers=1, progress=False)
    assert path.name == "speed-15_damage-5"
    batch = read_batch(path)
    assert batch.vehicle.model == "halfcar-2axle"
    assert set(batch.runs[0].signals) == {"bogie1_acc", "bogie1_pitch_rate"}
    assert set(batch.vehicle.global_) == {"K", "C", "D"}
    assert set(batch.vehicle.local_mean) == {"m_s", "I_s"}
    truth = read_truth(path)
    for t in truth["runs"]:
        assert t["I_s"] == pytest.approx(61.6 * t["m_s"])
        assert t["speed_mps"] == 15.0
    assert [r.speed_gps_mps for r in batch.runs] == [15.0, 15.0]
    forward_check(path)


def test_deterministic_and_parallel_equals_serial(tmp_path):
    prob = small_blind(tmp_path)
    a = simulate_scenario(prob, tmp_path / "a", runs=1, workers=1, progress=False)
    b = simulate_scenario(prob, tmp_path / "b", runs=2, workers=2, progress=False)
    for pa, pb in zip(a, b, strict=True):
        # run_000 is the same whether one or two runs are asked for, serial or parallel.
        assert (pa / "run_000.csv.gz").read_bytes() != b""
        ra, rb = read_batch(pa).runs[0], read_batch(pb).runs[0]
        for c in ra.signals:
            np.testing.assert_array_equal(ra.signals[c], rb.signals[c])
        assert read_truth(pa)["runs"][0] == read_truth(pb)["runs"][0]
    c = simulate_scenario(prob, tmp_path / "c", runs=1, seed=7, workers=1, progress=False)
    assert read_truth(c[0])["runs"][0] != read_truth(a[0])["runs"][0]


def test_noisy_variant(tmp_path, blind_batches):
    clean = small_blind(tmp_path)
    noisy = tmp_path / "noisy.toml"
    noisy.write_text('extends = "small.toml"\n[noise]\nrelative_rms = 0.03\nacc_bias_mps2 = 0.01\n')
    paths = simulate_scenario(noisy, tmp_path / "n", workers=1, progress=False)
    assert clean.exists()
    for pc, pn in zip(blind_batches, paths, strict=True):
        bc, bn = read_batch(pc), read_batch(pn)
        for rc, rn in zip(bc.runs, bn.runs, strict=True):
            for c, x in rc.signals.items():
                d = rn.signals[c] - x
                bias = 0.01 if c.endswith("_acc") else 0.0
                assert np.mean(d) == pytest.approx(bias, abs=0.004 * np.sqrt(np.mean(x**2)))
                rel = np.std(d) / np.sqrt(np.mean(x**2))
                assert rel == pytest.approx(0.03, rel=0.1)
            ap_c, ap_n = read_truth_ap(pc, rc.stem), read_truth_ap(pn, rn.stem)
            np.testing.assert_array_equal(ap_c["axle1_m"], ap_n["axle1_m"])


def test_blind_test_plan():
    plan = plan_scenario(PROBLEMS / "blind-test.toml")
    names = [b.name for b in plan.batches]
    assert names == [f"profile-{p}_state-{s}" for p in (1, 2) for s in range(1, 8)]
    assert [b.damage_percent for b in plan.batches[:7]] == [3, 13, 11, 7, 5, 8, 0]
    assert [b.healthy for b in plan.batches] == ([None] * 6 + [True]) * 2
    assert all(len(b.runs) == 10 for b in plan.batches)
    assert len(plan_scenario(PROBLEMS / "blind-test.toml", runs=50).batches[0].runs) == 50
    ref, act = plan.reference, plan.actual
    assert act["L_b"] == ref["L_b"] and act["L_v"] == ref["L_v"]
    dev = [act[k] / ref[k] - 1 for k in ("m_b", "I_b", "m_w", "k_p", "c_p", "k_s", "c_s")]
    assert 0 < max(abs(d) for d in dev) < 0.25 and any(abs(d) > 0.005 for d in dev)
    runs = [r for b in plan.batches for r in b.runs]
    speeds = np.array([r.speed_mps for r in runs])
    gps_err = np.array([r.speed_gps_mps for r in runs]) / speeds - 1
    assert speeds.min() >= 25 and speeds.max() <= 35
    assert 0.02 < np.mean(np.abs(gps_err) > 0.04) < 0.25  # now and then a large error
    m = np.array([r.local["m_v"] for r in runs])
    i = np.array([r.local["I_v"] for r in runs])
    assert np.corrcoef(m, i)[0, 1] > 0.8
    assert np.std(m) / np.mean(m) == pytest.approx(0.08, rel=0.3)
    assert plan.substeps * 1000 >= 1000  # integration step of 1 ms or less


def test_mril_beam_plan_and_truth():
    plan = plan_scenario(PROBLEMS / "mril-beam.toml")
    names = [b.name for b in plan.batches]
    assert names == [f"speed-{v}_damage-{d}" for v in (2, 10, 20) for d in (0, 5, 10)]
    first = plan.batches[0].runs
    for b in plan.batches:
        assert len(b.runs) == 20
        assert [r.local for r in b.runs] == [r.local for r in first]  # the same fleet
    ms = np.array([r.local["m_s"] for r in first])
    assert 25e3 < ms.mean() < 39e3
    for b in plan.batches[:3]:
        t = batch_truth(plan, b)
        # Bare simply supported beam, global damage only: Eq 24 gives the damage itself.
        assert t["d1_true"] == pytest.approx(b.damage_percent, abs=1e-6)
        assert t["d2_true"] == pytest.approx(b.damage_percent, abs=1e-6)
        EI = 11.55e9 * (1 - b.damage_percent / 100)
        assert t["j0_mid"] == pytest.approx(20.0**3 / (48 * EI), rel=5e-3)


def test_noisy_problem_extends_the_blind_test():
    base = load_scenario(PROBLEMS / "blind-test.toml")
    noisy = load_scenario(PROBLEMS / "blind-test-noisy.toml")
    assert noisy["noise"] == {"relative_rms": 0.03, "acc_bias_mps2": 0.01, "rate_bias_radps": 0.0}
    assert {k: v for k, v in noisy.items() if k != "noise"} == {
        k: v for k, v in base.items() if k != "noise"
    }


def _bridge_scenarios() -> list[str]:
    """Problem files of the train-track-bridge simulator (not the vehicle table, not the
    scenarios of another ``kind`` run by their own scripts)."""
    import tomllib

    out = []
    for p in sorted(PROBLEMS.glob("*.toml")):
        data = tomllib.loads(p.read_text())
        if p.name != "vehicles.toml" and "kind" not in data.get("scenario", {}):
            out.append(p.name)
    return out


@pytest.mark.parametrize("name", _bridge_scenarios())
def test_every_problem_file_plans(name):
    """Scenarios are data: each one resolves, with a healthy baseline per track profile
    where it has bridge states, and speeds inside its stated range."""
    plan = plan_scenario(PROBLEMS / name, runs=2)
    assert plan.batches and all(len(b.runs) == 2 for b in plan.batches)
    veh = plan.cfg["vehicle"]
    speeds = [r.speed_mps for b in plan.batches for r in b.runs]
    if "speed_range_mps" in veh and "speeds_mps" not in veh:
        lo, hi = veh["speed_range_mps"]
        assert lo <= min(speeds) and max(speeds) <= hi
    if len(plan.batches) > 1 and name.startswith("blind-test"):
        for pid in {b.profile_id for b in plan.batches}:
            assert any(b.healthy for b in plan.batches if b.profile_id == pid)


def test_third_configuration_differs_where_it_says():
    """The third blind-test configuration: a 20 m deck near 5 Hz (closed form of a
    simply supported beam, f1 = pi / (2 L^2) sqrt(EI / m)), slower trains, noise."""
    cfg = load_scenario(PROBLEMS / "blind-test-third.toml")
    br = cfg["bridge"]
    f1 = np.pi / (2 * br["span_m"] ** 2) * np.sqrt(br["EI"] / br["mass_per_m"])
    assert f1 == pytest.approx(5.0, abs=0.1)
    assert cfg["vehicle"]["speed_range_mps"] == [15.0, 25.0]
    assert cfg["noise"]["relative_rms"] == 0.02
    assert cfg["profile"]["spectrum"] == "german-high"


@pytest.mark.parametrize(
    "text, msg",
    [
        (
            '[vehicle]\nparameters = "table4"\n[site]\napproch_m = 3\n',
            "unknown key 'site.approch_m'",
        ),
        ("[vehicle]\nparameters = 'nope'\n", "vehicle.parameters"),
        ('[vehicle]\nparameters = "table4"\n[bridge]\nspan_m = -1\n', "bridge.span_m"),
        ("[vehicle\n", "not valid TOML"),
        ('extends = "missing.toml"\n', "missing.toml: scenario file not found"),
    ],
)
def test_bad_scenarios_give_one_line_errors(tmp_path, text, msg):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(InputError, match=msg.replace(".", r"\.")) as exc:
        load_scenario(p)
    assert "\n" not in str(exc.value)


def test_cli_bad_scenario_exit_status(tmp_path, capsys):
    p = tmp_path / "bad.toml"
    p.write_text("[scenario]\nruns = 0\n")
    assert main(["simulate", str(p), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("railopt: error:") and "bad.toml" in err and "\n" not in err


def test_one_process_simulates_each_scenario_afresh(tmp_path):
    """Two scenarios with the same (profile, state) keys simulated one after the other in
    this process: the second must not reuse the first's structure solver, which was
    keyed by (profile, state) only, so that a stiffer deck ran on the matrices of the
    scenario before it."""
    from railopt.simulate import scenarios

    short = small_blind(tmp_path)
    stiff = small_blind(tmp_path, name="stiff.toml")
    stiff.write_text(stiff.read_text().replace("[bridge]\n", "[bridge]\nEI = 9.0e9\n"))
    scenarios._SOLVERS.clear()  # the reference: the stiff deck in a process of its own
    alone = simulate_scenario(stiff, tmp_path / "a", runs=1, workers=1, progress=False)
    scenarios._SOLVERS.clear()
    simulate_scenario(short, tmp_path / "b", runs=1, workers=1, progress=False)
    after = simulate_scenario(stiff, tmp_path / "c", runs=1, workers=1, progress=False)
    for pa, pc in zip(alone, after, strict=True):
        a, c = read_truth_ap(pa, "run_000"), read_truth_ap(pc, "run_000")
        np.testing.assert_array_equal(a["axle1_m"], c["axle1_m"])


def test_sensor_biases_go_to_their_own_channels():
    """``acc_bias_mps2`` shifts the accelerations only, ``rate_bias_radps`` the pitch
    rates only; without noise the signals are returned untouched."""
    from railopt.simulate.scenarios import add_noise

    t = np.linspace(0, 1, 1001)
    sig = {"bogie1_acc": np.sin(9 * t), "bogie1_pitch_rate": 0.01 * np.cos(7 * t)}
    quiet = {"relative_rms": 0.0, "acc_bias_mps2": 0.0, "rate_bias_radps": 0.0}
    assert add_noise(sig, quiet, np.random.default_rng(0)) is sig
    out = add_noise(
        sig, {**quiet, "acc_bias_mps2": 0.01, "rate_bias_radps": 1e-3}, np.random.default_rng(0)
    )
    assert np.allclose(out["bogie1_acc"] - sig["bogie1_acc"], 0.01, rtol=0, atol=1e-15)
    assert np.allclose(out["bogie1_pitch_rate"] - sig["bogie1_pitch_rate"], 1e-3, atol=1e-15)
