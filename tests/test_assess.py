"""`railopt assess` and `railopt blind-test` end to end (issue 6)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import SAMPLES, edit_json, rewrite_csv, scale_columns
from hypothesis import given, settings
from hypothesis import strategies as st

from railopt.cli import main

ROOT = Path(__file__).resolve().parents[1]
KEYS = {
    "path",
    "site_id",
    "healthy",
    "runs",
    "D1_percent",
    "D2_percent",
    "D1_ci95",
    "D2_ci95",
    "D1_paper_percent",
    "D2_paper_percent",
    "mid_span_il",
    "il_area",
}


def hand_made(tmp_path: Path, name: str) -> Path:
    """A copy of a sample batch with its run files rewritten by hand: plain CSV with the
    columns in another order and an extra column, one file left gzipped."""
    dst = tmp_path / name
    shutil.copytree(SAMPLES / name, dst, ignore=shutil.ignore_patterns("truth*"))
    for i in (0, 2):
        src = dst / f"run_{i:03d}.csv.gz"

        def shuffle(lines):
            rows = [ln.split(",") for ln in lines]
            order = [3, 0, 4, 1, 2]
            return [
                ",".join([r[k] for k in order] + ["temperature_C" if j == 0 else "4.5"])
                for j, r in enumerate(rows)
            ]

        rewrite_csv(src, shuffle)
        import gzip

        with gzip.open(src, "rt") as f:
            (dst / f"run_{i:03d}.csv").write_text(f.read())
        src.unlink()
        edit_json(dst / "batch.json", lambda d, i=i: d["runs"][i].update(file=f"run_{i:03d}.csv"))
    return dst


@pytest.fixture(scope="module")
def sample_assessment(tmp_path_factory):
    """`railopt assess` once on hand-made copies of the two sample batches."""
    tmp = tmp_path_factory.mktemp("assess")
    healthy, later = hand_made(tmp, "healthy"), hand_made(tmp, "later")
    out = tmp / "out"
    status = main(["assess", str(healthy), str(later), "--method", "lsq", "--out", str(out)])
    return status, out


def test_assess_hand_made_batches(sample_assessment):
    status, out = sample_assessment
    assert status == 0
    data = json.loads((out / "assessment.json").read_text())
    assert data["model"] == "carriage" and data["method"] == "lsq"
    rows = {Path(r["path"]).name: r for r in data["batches"]}
    assert set(rows) == {"healthy", "later"} and KEYS <= set(rows["later"])
    assert rows["healthy"]["healthy"] is True and rows["later"]["healthy"] is None
    for k in ("D1", "D2"):
        est, (lo, hi) = rows["later"][f"{k}_percent"], rows["later"][f"{k}_ci95"]
        assert np.isfinite(est) and lo <= est <= hi
    # A healthy baseline compared with itself shows no loss of stiffness.
    assert abs(rows["healthy"]["D1_percent"]) < 1e-6 and abs(rows["healthy"]["D2_percent"]) < 1e-6
    report = (out / "report.md").read_text()
    assert "later" in report and "figures/box_mid_span.png" in report
    for png in ("mean_mr_il.png", "box_mid_span.png", "ap_bridge.png", "best_mr_il.png"):
        assert (out / "figures" / png).stat().st_size > 1000


@pytest.mark.slow
def test_assess_without_baseline_is_an_error_for_that_batch(tmp_path, capsys):
    later = tmp_path / "later"
    shutil.copytree(SAMPLES / "later", later)
    other = tmp_path / "other-site"
    shutil.copytree(SAMPLES / "healthy", other)
    edit_json(other / "batch.json", lambda d: d["site"].update(id="elsewhere"))
    out = tmp_path / "out"
    status = main(["assess", str(later), str(other), "--method", "lsq", "--out", str(out)])
    err = capsys.readouterr().err
    assert status == 2
    assert "no healthy baseline" in err and "sample-bridge" in err
    rows = json.loads((out / "assessment.json").read_text())["batches"]
    bad = [r for r in rows if r.get("error")]
    assert len(bad) == 1 and bad[0]["D1_percent"] is None
    good = [r for r in rows if not r.get("error")]
    assert len(good) == 1 and abs(good[0]["D1_percent"]) < 1e-6  # the other site: itself


def test_assess_bad_input_one_line_exit_2(tmp_path, capsys):
    good = tmp_path / "healthy"
    shutil.copytree(SAMPLES / "healthy", good)
    bad = tmp_path / "bad"
    shutil.copytree(SAMPLES / "later", bad)
    edit_json(bad / "batch.json", lambda d: d["runs"][3].update(bridge_entry_time_s=0.2))
    out = tmp_path / "out"
    status = main(["assess", str(good), str(bad), "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2 and len(err) == 1
    assert "run_003.csv.gz" in err[0] and "off-bridge" in err[0]
    assert not out.exists()


def test_assess_samples_within_half_a_point(sample_assessment):
    """The damaged independent sample batch, calibrated (each batch its own globals: the
    batches name no unit), refined on the within-bogie agreement and assessed with the
    dynamic loads: D1, D2 within half a point of the truth (the issue's target; measured
    9.22 / 9.31 against 9.27 / 9.05), with intervals that hold it. One unit recorded
    both batches: their fitted globals differ by one factor (the rest 0.22 % RMS), which
    :mod:`railopt.unit_match` sees and cancels (without it 10.05 / 10.18: the fits' load
    levels, fixed only by the priors). The refinement must have raised the share of the
    off-bridge axle difference that the track compliance explains."""
    status, out = sample_assessment
    assert status == 0
    rows = {
        Path(r["path"]).name: r
        for r in json.loads((out / "assessment.json").read_text())["batches"]
    }
    truth = json.loads((SAMPLES / "later" / "truth.json").read_text())
    later = rows["later"]
    assert abs(later["D1_percent"] - truth["d1_true"]) < 0.5
    assert abs(later["D2_percent"] - truth["d2_true"]) < 0.5
    assert later["D1_ci95"][0] <= truth["d1_true"] <= later["D1_ci95"][1]
    assert later["D2_ci95"][0] <= truth["d2_true"] <= later["D2_ci95"][1]
    assert "one_unit" in later and "vehicle_note" not in later
    for r in rows.values():
        ref = r["refinement"]
        assert ref["applied"] and ref["r2_after"] > max(ref["r2_before"], 0.5)
        assert all(abs(np.log(f)) <= 0.25 + 1e-9 for f in ref["scales"].values())
        assert r["dynamic_loads"] and 1e-10 < r["track_compliance_m_per_N"] < 1e-7


def test_blind_test_end_to_end_few_runs(tmp_path, capsys):
    """The default configuration end to end (IPOPT, each batch its own unit and globals,
    the refinement, the vehicle's uncertainty in the intervals) on a reduced blind test
    (one profile, healthy + two damage states, 8 runs): the damaged states' intervals
    hold the truth and D is within 3 points of it (each batch another unit: the load
    levels come from the priors, docs/fleet.md)."""
    problem = tmp_path / "small.toml"
    problem.write_text(
        f'extends = "{ROOT / "problems" / "blind-test.toml"}"\n'
        "[scenario]\nruns = 8\n[bridge]\ndamage_percent = [11.0, 5.0, 0.0]\n"
        "[profile]\ncount = 1\n"
    )
    out = tmp_path / "bt"
    argv = [
        "blind-test",
        "--problem",
        str(problem),
        "--out",
        str(out),
        "--models",
        "carriage",
    ]
    status = main(argv)
    text = capsys.readouterr().out
    assert status == 0 and "d1_true" in text
    assert not (out / "halfcar").exists()  # only the model asked for
    data = json.loads((out / "carriage" / "assessment.json").read_text())
    errs = []
    for r in data["batches"]:
        truth = json.loads((Path(r["path"]) / "truth.json").read_text())
        errs += [r["D1_percent"] - truth["d1_true"], r["D2_percent"] - truth["d2_true"]]
    assert len(errs) == 6
    assert np.all(np.isfinite(errs)) and np.max(np.abs(errs)) < 3.0
    for r in data["batches"]:
        truth = json.loads((Path(r["path"]) / "truth.json").read_text())
        if not r["healthy"]:
            assert r["D1_ci95"][0] <= truth["d1_true"] <= r["D1_ci95"][1]
            assert r["D2_ci95"][0] <= truth["d2_true"] <= r["D2_ci95"][1]
    healthy = [r for r in data["batches"] if r["healthy"]]
    assert len(healthy) == 1
    # The damage is detected and ranked: 11 % reads above 5 %, both above zero.
    by_damage = {
        json.loads((Path(r["path"]) / "truth.json").read_text())["damage_percent"]: r
        for r in data["batches"]
    }
    assert by_damage[11.0]["D1_percent"] > by_damage[5.0]["D1_percent"] > 0.0
    # A second call reuses the simulation.
    assert main(argv) == 0
    assert "cached" in capsys.readouterr().err


@pytest.mark.slow
def test_blind_test_reports_failed_batches(tmp_path, capsys):
    """A scenario whose records start too close to the bridge for the calibration: every
    batch's error reaches stderr as one line naming it, and the status is 2."""
    problem = tmp_path / "short.toml"
    problem.write_text(
        f'extends = "{ROOT / "problems" / "blind-test.toml"}"\n'
        "[scenario]\nruns = 2\n[site]\napproach_m = 45.0\n"
        "[bridge]\ndamage_percent = [5.0, 0.0]\n[profile]\ncount = 1\n"
    )
    status = main(
        [
            "blind-test",
            "--problem",
            str(problem),
            "--out",
            str(tmp_path / "bt"),
            "--models",
            "carriage",
        ]
    )
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("railopt:")]
    assert status == 2
    assert len(err) == 2
    for ln in err:
        assert ln.startswith("railopt: error: carriage: ")
        assert "off-bridge track" in ln and "profile-1_state-" in ln


def _without_seconds(result):
    from railopt.assess import assessment_json

    rows = assessment_json(result)["batches"]
    for r in rows:
        r.get("calibration", {}).pop("seconds", None)
    return rows


def _close(a, b, rel=1e-9, atol=0.0, pct_atol=1e-12):
    """Equal structures, floats to ``rel`` (the workers use one BLAS thread; this process
    may use several, whose sums round differently); damage indicators (percent) also to
    ``pct_atol`` points (a healthy baseline's own D: 0 or 2e-14)."""
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(
            _close(a[k], b[k], rel, pct_atol if ("percent" in k or "ci95" in k) else atol, pct_atol)
            for k in a
        )
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(
            _close(x, y, rel, atol, pct_atol) for x, y in zip(a, b, strict=True)
        )
    if isinstance(a, float) and isinstance(b, float):
        return a == b or abs(a - b) <= rel * max(abs(a), abs(b)) + atol
    return a == b


@pytest.mark.slow
def test_assess_in_worker_processes_equals_sequential():
    """Batches analysed in two worker processes give the sequential results (to the
    round-off of the BLAS thread count), in batch order, with one progress item per
    batch; the fleet globals passed in are those that ``assess`` would calibrate itself."""
    from railopt.assess import assess, fleet_globals_or_empty
    from railopt.batch import read_batch

    batches = [(str(SAMPLES / n), read_batch(SAMPLES / n)) for n in ("healthy", "later")]
    fleet = fleet_globals_or_empty(batches, "lsq")
    seen = []

    def bar(it):
        items = list(it)
        seen.append(len(items))
        return items

    seq = assess(batches, method="lsq", workers=1, progress=bar)
    par = assess(batches, method="lsq", fleet=fleet, workers=2, progress=bar)
    assert seen == [2, 2]
    assert [b.path for b in par.batches] == [p for p, _ in batches]
    # The within-bogie refinement's finite-difference Jacobian turns that round-off into
    # differences of ~1e-6 relative (1e-5 points of D).
    assert _close(_without_seconds(par), _without_seconds(seq), rel=1e-5, pct_atol=1e-4)


@pytest.mark.slow
def test_assess_error_in_one_batch_marks_that_batch(monkeypatch):
    """A RailoptError while analysing one batch marks that batch; the others go on."""
    import railopt.assess as assess_mod
    from railopt.batch import read_batch
    from railopt.errors import SolverError

    batches = [(str(SAMPLES / n), read_batch(SAMPLES / n)) for n in ("healthy", "later")]
    real = assess_mod.analyse_batch

    def failing(path, *args, **kwargs):
        if path.endswith("later"):
            raise SolverError("later: the solver gave up")
        return real(path, *args, **kwargs)

    monkeypatch.setattr(assess_mod, "analyse_batch", failing)
    res = assess_mod.assess(batches, method="lsq", globals_mode="off", workers=1)
    by_name = {Path(b.path).name: b for b in res.batches}
    # named by the batch as given (the message did not name it)
    assert by_name["later"].error == f"{SAMPLES / 'later'}: later: the solver gave up"
    assert by_name["later"].analysis is None
    assert by_name["healthy"].error is None and by_name["healthy"].damage is not None


def test_every_batch_error_names_its_batch(monkeypatch):
    """An error raised deep in the analysis without a path (e.g. a half-car batch given
    to the carriage model) reaches the user prefixed with the batch as given."""
    from railopt import assess as assess_mod
    from railopt.batch import read_batch
    from railopt.errors import InputError

    def fail(*args, **kwargs):
        raise InputError("a halfcar-2axle batch cannot be analysed with the carriage model")

    monkeypatch.setattr(assess_mod, "analyse_batch", fail)
    batch = read_batch(SAMPLES / "healthy")
    res = assess_mod._analyse_or_error("given/path", batch, "carriage", "ipopt", None, {})
    assert res.error.startswith("given/path: a halfcar-2axle batch")


def _scaled_copy(tmp_path, name, factors):
    """A copy of a sample batch with some columns multiplied by a factor."""
    dst = tmp_path / name
    shutil.copytree(SAMPLES / name, dst)
    return scale_columns(dst, factors)


@pytest.mark.parametrize(
    "factors, ratio",
    [
        ({"bogie1_pitch_rate": 180 / np.pi, "bogie2_pitch_rate": 180 / np.pi}, "0.7"),  # deg/s
        ({"bogie1_acc": 1 / 9.81, "bogie2_acc": 1 / 9.81}, "0.8"),  # in g
        ({"bogie1_pitch_rate": -1.0, "bogie2_pitch_rate": -1.0}, "0.3"),  # other pitch sign
    ],
)
def test_wrong_units_or_pitch_sign_is_an_error(tmp_path, capsys, factors, ratio):
    """Bogie signals in other units or with the other pitch sign: the two axles of a
    bogie no longer see the same rail, and assess says so per batch, status 2."""
    paths = [str(_scaled_copy(tmp_path, n, factors)) for n in ("healthy", "later")]
    status = main(["assess", *paths, "--out", str(tmp_path / "out"), "--method", "lsq"])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("railopt:")]
    assert status == 2 and len(err) == 2
    for ln, p in zip(err, paths, strict=True):
        assert ln.startswith(f"railopt: error: {p}: the two axles of bogie 1")
        assert "units" in ln and f"correlation of their APs {ratio}" in ln


@pytest.mark.parametrize(
    "factor, said",
    [(3.6, "look like km/h"), (1 / 0.44704, "look like mph"), (5.0, "times too high")],
)
def test_gps_speeds_in_other_units_are_said_so(tmp_path, capsys, factor, said):
    """GPS speeds in km/h or mph put the true speed outside the 0.5-2x window the
    alignment searches: the axles then disagree, and the message names the GPS speeds
    and their likely unit, not the bogie signals (which it blamed before), status 2;
    ``profile`` says the same."""
    paths = []
    for name in ("healthy", "later"):
        dst = tmp_path / name
        shutil.copytree(SAMPLES / name, dst)
        edit_json(
            dst / "batch.json",
            lambda b: [r.update(speed_gps_mps=r["speed_gps_mps"] * factor) for r in b["runs"]],
        )
        paths.append(str(dst))
    status = main(["assess", *paths, "--out", str(tmp_path / "out"), "--method", "lsq"])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("railopt:")]
    assert status == 2 and len(err) == 2
    for ln, p in zip(err, paths, strict=True):
        assert ln.startswith(f"railopt: error: {p}: the GPS speeds do not fit the records")
        assert "speed_gps_mps must be in m/s and they " in ln and said in ln
        assert "units of the bogie" not in ln
    assert main(["profile", paths[0], "--out", str(tmp_path / "p")]) == 2
    (ln,) = [x for x in capsys.readouterr().err.splitlines() if x.startswith("railopt:")]
    assert said in ln


@pytest.mark.slow
def test_every_channel_inverted_is_an_error(tmp_path, capsys):
    """Every channel inverted (up positive): the axles still agree, but the deck comes
    out deflecting upward, which assess refuses, status 2."""
    cols = ("bogie1_acc", "bogie1_pitch_rate", "bogie2_acc", "bogie2_pitch_rate")
    paths = [
        str(_scaled_copy(tmp_path, n, dict.fromkeys(cols, -1.0))) for n in ("healthy", "later")
    ]
    status = main(["assess", *paths, "--out", str(tmp_path / "out"), "--method", "lsq"])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("railopt:")]
    assert status == 2 and len(err) == 2
    for ln, p in zip(err, paths, strict=True):
        assert ln.startswith(f"railopt: error: {p}: the MR-IL comes out upward")


def _simulated(tmp_path: Path, name: str, text: str) -> list[str]:
    from railopt.simulate.scenarios import simulate_scenario

    problem = tmp_path / f"{name}.toml"
    problem.write_text(text)
    paths = simulate_scenario(problem, tmp_path / name, workers=1, progress=False)
    return [str(p) for p in paths]


def test_too_smooth_track_is_said_so(tmp_path, capsys):
    """The bare beam of Section 5 (no track irregularity): the axles cannot agree on a
    track that has no features, and the message says that, not "check the units"."""
    paths = _simulated(
        tmp_path,
        "beam",
        f'extends = "{ROOT / "problems" / "mril-beam.toml"}"\n'
        "[scenario]\nruns = 2\n[site]\napproach_m = 80.0\n[vehicle]\nspeeds_mps = [20.0]\n",
    )
    status = main(["assess", *paths, "--model", "halfcar", "--out", str(tmp_path / "a")])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("railopt:")]
    assert status == 2
    assert len(err) == len(paths) == 3
    for p in paths:
        (ln,) = [ln for ln in err if f"{p}:" in ln]
        assert "too smooth to calibrate on" in ln and "units" not in ln


@pytest.mark.slow
def test_axles_further_apart_than_the_span_is_an_error(tmp_path, capsys):
    """The Table 2 half-car (axles 17 m apart) on the 10.2 m culvert over rough track:
    no cross MR-IL exists and the site-mean loads do not vary, so Eq 16 would compare
    the profile at points 17 m apart; each batch gets one line saying why, status 2."""
    paths = _simulated(
        tmp_path,
        "long",
        f'extends = "{ROOT / "problems" / "blind-test.toml"}"\n'
        "[scenario]\nruns = 3\n[bridge]\ndamage_percent = [0.0, 10.0]\n[profile]\ncount = 1\n"
        "[vehicle]\nparameters = 'table2'\ninertia_ratio = 61.6\nspeed_range_mps = [20.0, 30.0]\n",
    )
    status = main(["assess", *paths, "--model", "halfcar", "--out", str(tmp_path / "a")])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("railopt:")]
    assert status == 2
    assert len(err) == 2
    for ln in err:
        assert "17.00 m apart, longer than the 10.2 m span" in ln


def test_single_run_batches_have_no_interval(tmp_path, capsys):
    """One crossing per batch: D is given, but no bootstrap interval (resampling one run
    gives a zero-width interval, a certainty one crossing does not have): null in
    assessment.json and said so on stdout."""
    paths = []
    for name in ("healthy", "later"):
        dst = tmp_path / name
        shutil.copytree(SAMPLES / name, dst, ignore=shutil.ignore_patterns("truth*"))
        edit_json(dst / "batch.json", lambda b: b.update(runs=b["runs"][:1]))
        paths.append(str(dst))
    out = tmp_path / "a"
    status = main(["assess", *paths, "--out", str(out), "--globals", "off", "--refine", "off"])
    assert status == 0
    rows = json.loads((out / "assessment.json").read_text())["batches"]
    assert [r["runs"] for r in rows] == [1, 1]
    for r in rows:
        assert np.isfinite(r["D1_percent"]) and r["D1_ci95"] is None and r["D2_ci95"] is None
    later = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith(paths[1])]
    assert len(later) == 1 and "no interval" in later[0] and "[" not in later[0]


@settings(max_examples=200, deadline=None)
@given(st.floats(-1e3, 1e3, allow_nan=False), st.integers(0, 3))
def test_reported_numbers_have_no_negative_zero(v, digits):
    """Tables and stdout show a healthy baseline's ±1e-14 as 0.00, never -0.00; any
    other value is Python's own rounding."""
    from railopt.report import fixed

    text = fixed(v, digits)
    assert float(text) == pytest.approx(float(f"{v:.{digits}f}"), abs=0)
    assert not (text.startswith("-") and float(text) == 0)
    assert text.lstrip("-") == f"{v:.{digits}f}".lstrip("-")


@pytest.mark.slow
def test_short_approach_loses_only_the_track_condition(tmp_path, capsys):
    """48 m of approach at 6-7 m/s: enough for the calibration (40 m after the first 0.5 s
    and 3 m before the bridge), not for two 25 m waves of the track condition's band. The
    damage is assessed (status 0, within a point of the truth); the track SD is null with
    a note in assessment.json and on stderr. It stopped with a ValueError traceback."""
    paths = _simulated(
        tmp_path,
        "short",
        f'extends = "{ROOT / "problems" / "blind-test.toml"}"\n'
        "[scenario]\nruns = 3\nsample_rate_hz = 500.0\nsubsteps = 4\n"
        "[site]\napproach_m = 48.0\n[bridge]\ndamage_percent = [0.0, 10.0]\n"
        '[profile]\ncount = 1\n[vehicle]\nspeed_range_mps = [6.0, 7.0]\nunits = "one"\n',
    )
    out = tmp_path / "a"
    status = main(["assess", *paths, "--out", str(out), "--globals", "off", "--refine", "off"])
    assert status == 0
    rows = json.loads((out / "assessment.json").read_text())["batches"]
    notes = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("railopt: note")]
    assert len(notes) == 2
    for r in rows:
        assert r["track_sd_d1_mm"] is None
        assert "m of off-bridge track common to every run and axle, 50 m needed" in r["track_note"]
    truth = json.loads((Path(paths[1]) / "truth.json").read_text())
    assert abs(rows[1]["D1_percent"] - truth["d1_true"]) < 1.0
    assert abs(rows[1]["D2_percent"] - truth["d2_true"]) < 1.0


@pytest.mark.slow
def test_blind_test_of_a_two_axle_vehicle_writes_its_report(tmp_path, capsys):
    """A ``halfcar-2axle`` fleet (the wagon of problems/vehicles.toml): the report's
    properties figure takes that vehicle's local masses (m_s, I_s), where it asked for
    m_v and stopped with a KeyError traceback; status 0, one figure per batch."""
    problem = tmp_path / "wagon.toml"
    problem.write_text(
        f'extends = "{ROOT / "problems" / "blind-test.toml"}"\n'
        "[scenario]\nruns = 3\n[bridge]\ndamage_percent = [0.0, 8.0]\n[profile]\ncount = 1\n"
        "[vehicle]\nparameters = 'wagon-2axle'\nmass_sd = 0.05\ninertia_sd = 0.03\n"
    )
    out = tmp_path / "bt"
    args = ["blind-test", "--problem", str(problem), "--out", str(out), "--models", "halfcar"]
    assert main(args) == 0
    figs = sorted((out / "halfcar" / "figures").glob("properties_*.png"))
    assert len(figs) == 2 and all(f.stat().st_size > 1000 for f in figs)
    rows = json.loads((out / "halfcar" / "assessment.json").read_text())["batches"]
    assert [r["healthy"] for r in rows].count(True) == 1
    assert all(np.isfinite(r["D1_percent"]) for r in rows)


@pytest.mark.parametrize(
    "key, value, said",
    [
        ("L_v", 1.0, "bogie 2 follows bogie 1 at 18.9 m in run_004.csv.gz"),
        ("L_v", 19.0, "bogie 2 follows bogie 1 at 18.9 m in the records"),
        ("L_b", 1.5, "the axles of bogie 1 are 2.54 m apart in the records"),
    ],
)
def test_wrong_carriage_geometry_is_said_so(tmp_path, capsys, key, value, said):
    """L_v or L_b not the records' (half the bogie spacing given as the whole, a typing
    error): the axle-to-axle and bogie-to-bogie delays then give different speeds, and
    the one GPS agrees with tells which spacing is wrong. Before, L_v = 1 m was assessed
    with status 0 and D1 -57.8 % (truth 9.3). ``profile`` refuses it too."""
    dst = tmp_path / "later"
    shutil.copytree(SAMPLES / "later", dst)
    edit_json(dst / "batch.json", lambda b: b["vehicle"]["global"].update({key: value}))
    status = main(["calibrate", str(dst), "--out", str(tmp_path / "c"), "--method", "lsq"])
    (ln,) = [x for x in capsys.readouterr().err.splitlines() if x.startswith("railopt:")]
    assert status == 2 and ln.startswith(f"railopt: error: {dst}: {said}")
    assert f"check vehicle.global.{key} " in ln
    assert not (tmp_path / "c").exists()
    assert main(["profile", str(dst), "--out", str(tmp_path / "p")]) == 2
    (ln,) = [x for x in capsys.readouterr().err.splitlines() if x.startswith("railopt:")]
    assert said in ln


@pytest.mark.slow
def test_healthy_baselines_that_disagree_are_said_so(tmp_path, capsys):
    """The damaged sample batch marked healthy beside the healthy one: each then reads
    about ±5 % against the two pooled, and the site's D would follow whichever is wrong.
    The assessment stands (status 0), with one warning per baseline."""
    paths = []
    for name in ("healthy", "later"):
        shutil.copytree(SAMPLES / name, tmp_path / name)
        edit_json(tmp_path / name / "batch.json", lambda b: b["site"].update(healthy=True))
        paths.append(str(tmp_path / name))
    out = str(tmp_path / "out")
    argv = ["--out", out, "--method", "lsq", "--globals", "off", "--refine", "off"]
    status = main(["assess", *paths, *argv])
    err = [x for x in capsys.readouterr().err.splitlines() if x.startswith("railopt:")]
    assert status == 0 and len(err) == 2
    for ln, p in zip(err, paths, strict=True):
        assert ln.startswith(f"railopt: warning: {p}: a healthy baseline that reads D1 ")
        assert "they disagree; check which are truly healthy" in ln
