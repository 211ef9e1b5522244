"""Batch I/O: round trip and every malformed input gives a one-line error, exit 2."""

from __future__ import annotations

import gzip
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import SAMPLES, edit_json, make_batch, rewrite_csv, scale_columns

from railopt.batch import read_batch, read_truth, read_truth_ap
from railopt.cli import main
from railopt.errors import BatchError


def run_cli(capsys, *argv):
    status = main(list(argv))
    err = capsys.readouterr().err.strip().splitlines()
    return status, err


def expect_error(capsys, tmp_path, batch, *needles):
    """The CLI exits 2 with one line naming the problem; nothing is written."""
    out = tmp_path / "out"
    status, err = run_cli(capsys, "profile", str(batch), "--out", str(out))
    assert status == 2
    assert len(err) == 1 and err[0].startswith("railopt: error: ")
    for n in needles:
        assert n in err[0], (n, err[0])
    assert not out.exists()


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["assess", "b", "--out", "o", "--halfcar-masses", "heavy"], "--halfcar-masses"),
        (["profile", "b", "--out", "o", "--model", "trolley"], "--model"),
        (["assess", "--out", "o"], "BATCH"),
        (["nonsense"], "nonsense"),
    ],
)
def test_usage_errors_are_one_line(capsys, tmp_path, argv, needle):
    """A wrong option or a missing argument: one line naming it, exit 2, nothing written."""
    status, err = run_cli(capsys, *[str(tmp_path / a) if a in ("b", "o") else a for a in argv])
    assert status == 2
    assert len(err) == 1 and err[0].startswith("railopt: error: ")
    assert needle in err[0], err
    assert not (tmp_path / "o").exists()


def test_reads_samples_from_independent_simulator():
    b = read_batch(SAMPLES / "healthy")
    assert len(b.runs) == 6 and b.sample_rate_hz == 1000.0
    assert b.site.healthy is True and b.site.bridge_length_m == 15.0
    run = b.runs[0]
    assert set(run.signals) == {
        "bogie1_acc",
        "bogie1_pitch_rate",
        "bogie2_acc",
        "bogie2_pitch_rate",
    }
    assert run.n_samples == 6100 and np.isclose(run.time_s[-1], 6.099)
    truth = read_truth(SAMPLES / "healthy")
    assert len(truth["runs"]) == 6
    ap = read_truth_ap(SAMPLES / "healthy", run.stem)
    assert set(ap) == {"time_s", "axle1_m", "axle2_m", "axle3_m", "axle4_m"}


def test_round_trip_write_read(batch_dir):
    b = read_batch(batch_dir)
    assert [r.file for r in b.runs] == ["run_000.csv.gz", "run_001.csv"]
    assert b.runs[1].speed_gps_mps == 31.0
    assert np.all(np.isfinite(b.runs[0].signals["bogie2_acc"]))


def _shuffle(lines):
    """A run file's columns in another order, with an extra column."""
    rows = [ln.split(",") for ln in lines]
    order = [4, 2, 0, 3, 1]
    return [
        ",".join([r[i] for i in order] + ["note" if k == 0 else "x"]) for k, r in enumerate(rows)
    ]


def test_columns_in_other_order_and_extra_columns(batch_dir):
    shuffle = _shuffle
    before = read_batch(batch_dir).runs[1].signals["bogie1_acc"].copy()
    rewrite_csv(batch_dir / "run_001.csv", shuffle)
    after = read_batch(batch_dir).runs[1].signals["bogie1_acc"]
    np.testing.assert_array_equal(before, after)


def test_content_seed_is_the_records_own(batch_dir, tmp_path):
    """The same records give one seed whatever the order of the file's columns; one
    changed sample, or another batch, another (each batch's run bootstrap draws from
    it, so that a batch's resamples and its baselines' are independent)."""
    seed = read_batch(batch_dir).content_seed()
    rewrite_csv(batch_dir / "run_001.csv", _shuffle)
    assert read_batch(batch_dir).content_seed() == seed
    assert read_batch(make_batch(tmp_path / "other", seed=1)).content_seed() != seed

    def nudge(lines):
        head, first, *rest = lines
        cells = first.split(",")
        cells[1] = repr(float(cells[1]) + 1e-6)
        return [head, ",".join(cells), *rest]

    rewrite_csv(batch_dir / "run_001.csv", nudge)
    assert read_batch(batch_dir).content_seed() != seed


def test_missing_batch_json(capsys, tmp_path, batch_dir):
    (batch_dir / "batch.json").unlink()
    expect_error(capsys, tmp_path, batch_dir, "batch.json", "not found")


def test_unreadable_batch_json(capsys, tmp_path, batch_dir):
    (batch_dir / "batch.json").write_text("{not json")
    expect_error(capsys, tmp_path, batch_dir, "batch.json", "not valid JSON")


def test_wrong_format(capsys, tmp_path, batch_dir):
    edit_json(batch_dir / "batch.json", lambda d: d.update(format="railopt-batch/9"))
    expect_error(capsys, tmp_path, batch_dir, "batch.json", "format")


def test_missing_run_file(capsys, tmp_path, batch_dir):
    (batch_dir / "run_001.csv").unlink()
    expect_error(capsys, tmp_path, batch_dir, "run_001.csv", "not found")


def test_truncated_gz(capsys, tmp_path, batch_dir):
    p = batch_dir / "run_000.csv.gz"
    p.write_bytes(p.read_bytes()[:200])
    expect_error(capsys, tmp_path, batch_dir, "run_000.csv.gz", "cannot be read")


def test_header_without_rows(capsys, tmp_path, batch_dir):
    rewrite_csv(batch_dir / "run_001.csv", lambda lines: lines[:1])
    expect_error(capsys, tmp_path, batch_dir, "run_001.csv", "no data rows")


def test_missing_column(capsys, tmp_path, batch_dir):
    def drop(lines):
        return [",".join(ln.split(",")[:4]) for ln in lines]

    rewrite_csv(batch_dir / "run_001.csv", drop)
    expect_error(capsys, tmp_path, batch_dir, "run_001.csv", "missing column", "bogie2_pitch_rate")


@pytest.mark.parametrize("bad", ["abc", "nan", "NaN", "inf", "-inf", ""])
def test_value_not_finite_number(capsys, tmp_path, batch_dir, bad):
    def spoil(lines):
        cells = lines[10].split(",")
        cells[2] = bad
        lines[10] = ",".join(cells)
        return lines

    rewrite_csv(batch_dir / "run_000.csv.gz", spoil)
    needle = "not finite" if bad.lower().strip("-") in ("nan", "inf") else "not a number"
    expect_error(capsys, tmp_path, batch_dir, "run_000.csv.gz", needle)


def test_non_uniform_time(capsys, tmp_path, batch_dir):
    def jitter(lines):
        cells = lines[50].split(",")
        cells[0] = repr(float(cells[0]) + 0.0007)
        lines[50] = ",".join(cells)
        return lines

    rewrite_csv(batch_dir / "run_001.csv", jitter)
    expect_error(capsys, tmp_path, batch_dir, "run_001.csv", "not uniformly sampled")


def test_non_increasing_time(capsys, tmp_path, batch_dir):
    def swap(lines):
        lines[20], lines[21] = lines[21], lines[20]
        return lines

    rewrite_csv(batch_dir / "run_001.csv", swap)
    expect_error(capsys, tmp_path, batch_dir, "run_001.csv", "not increasing")


def test_sample_rate_disagrees(capsys, tmp_path, batch_dir):
    edit_json(batch_dir / "batch.json", lambda d: d.update(sample_rate_hz=1000.0))
    expect_error(capsys, tmp_path, batch_dir, "run_000.csv.gz", "sample_rate_hz", "disagrees")


@pytest.mark.parametrize("key", ["k_p", "m_b", "L_v"])
@pytest.mark.parametrize("value", [0.0, -1.0, "x", None])
def test_non_positive_properties(capsys, tmp_path, batch_dir, key, value):
    edit_json(batch_dir / "batch.json", lambda d: d["vehicle"]["global"].update({key: value}))
    expect_error(capsys, tmp_path, batch_dir, "batch.json", f"vehicle.global.{key}")


def test_non_positive_local_mean(capsys, tmp_path, batch_dir):
    edit_json(batch_dir / "batch.json", lambda d: d["vehicle"]["local_mean"].update(m_v=-3))
    expect_error(capsys, tmp_path, batch_dir, "batch.json", "local_mean.m_v", "positive")


def test_non_positive_gps_speed(capsys, tmp_path, batch_dir):
    edit_json(batch_dir / "batch.json", lambda d: d["runs"][1].update(speed_gps_mps=0))
    expect_error(capsys, tmp_path, batch_dir, "batch.json", "speed_gps_mps")


@pytest.mark.parametrize("t_e", [-0.1, 0.0, 2.5, 99.0])
def test_bridge_entry_outside_record(capsys, tmp_path, batch_dir, t_e):
    edit_json(batch_dir / "batch.json", lambda d: d["runs"][0].update(bridge_entry_time_s=t_e))
    expect_error(capsys, tmp_path, batch_dir, "run_000.csv.gz", "outside the record")


def test_too_little_off_bridge_track(capsys, tmp_path, batch_dir):
    edit_json(batch_dir / "batch.json", lambda d: d["runs"][1].update(bridge_entry_time_s=0.5))
    expect_error(capsys, tmp_path, batch_dir, "run_001.csv", "off-bridge", "20 m")


def test_missing_folder(capsys, tmp_path):
    expect_error(capsys, tmp_path, tmp_path / "nowhere", "nowhere", "not found")


def test_read_batch_raises_batch_error(batch_dir):
    (batch_dir / "run_001.csv").write_text("")
    with pytest.raises(BatchError, match="run_001.csv: empty file"):
        read_batch(batch_dir)


def test_profile_refuses_non_empty_out_and_keeps_content(capsys, tmp_path, batch_dir):
    out = tmp_path / "out"
    out.mkdir()
    (out / "mine.txt").write_text("precious")
    status, err = run_cli(capsys, "profile", str(batch_dir), "--out", str(out))
    assert status == 2 and "not empty" in err[0]
    assert (out / "mine.txt").read_text() == "precious"
    assert main(["profile", str(batch_dir), "--out", str(out), "--force"]) == 0
    assert (out / "mine.txt").read_text() == "precious"
    assert (out / "profiles" / "run_000.csv").exists()


def test_gz_and_plain_read_the_same(tmp_path):
    src = make_batch(tmp_path / "a", n_runs=1)
    dst = tmp_path / "b"
    shutil.copytree(src, dst)
    with gzip.open(dst / "run_000.csv.gz", "rt") as f:
        (dst / "run_000.csv").write_text(f.read())
    (dst / "run_000.csv.gz").unlink()
    edit_json(dst / "batch.json", lambda d: d["runs"][0].update(file="run_000.csv"))
    a, b = read_batch(src).runs[0], read_batch(dst).runs[0]
    np.testing.assert_array_equal(a.signals["bogie1_acc"], b.signals["bogie1_acc"])


def test_pitch_rates_in_degrees_are_an_error(capsys, tmp_path, sample_copy):
    """Pitch rates in deg/s instead of rad/s: `profile` refuses the batch with one line
    (the axles' APs disagree), exit 2, nothing written."""
    deg = 180 / np.pi
    scale_columns(sample_copy, {"bogie1_pitch_rate": deg, "bogie2_pitch_rate": deg})
    expect_error(capsys, tmp_path, sample_copy, str(sample_copy), "units", "rad/s")


def test_byte_order_marks_and_quoted_header_are_read(batch_dir):
    """What Excel and other Windows tools write (a UTF-8 byte-order mark, quoted column
    names, CRLF line ends) reads as the plain file does."""
    before = read_batch(batch_dir).runs[1].signals["bogie2_pitch_rate"].copy()
    meta = batch_dir / "batch.json"
    meta.write_bytes(b"\xef\xbb\xbf" + meta.read_bytes())
    run = batch_dir / "run_001.csv"
    lines = run.read_text().splitlines()
    lines[0] = ",".join(f'"{h}"' for h in lines[0].split(","))
    run.write_bytes(b"\xef\xbb\xbf" + "\r\n".join(lines).encode() + b"\r\n")
    after = read_batch(batch_dir).runs[1].signals["bogie2_pitch_rate"]
    np.testing.assert_array_equal(before, after)


@pytest.mark.parametrize(
    "edit, needle",
    [
        (lambda lines: [ln.replace(",", ";") for ln in lines], "this header uses ';'"),
        (
            lambda lines: [lines[0].replace("bogie1_acc", "Bogie1_Acc"), *lines[1:]],
            "the header has Bogie1_Acc: column names are case-sensitive",
        ),
    ],
)
def test_missing_column_says_what_the_header_looks_like(capsys, tmp_path, batch_dir, edit, needle):
    rewrite_csv(batch_dir / "run_001.csv", edit)
    expect_error(capsys, tmp_path, batch_dir, "run_001.csv", "missing column", needle)


@pytest.mark.parametrize("name", ["../run_001.csv", "sub/run_001.csv"])
def test_run_file_outside_the_batch_folder(capsys, tmp_path, batch_dir, name):
    """A run is a file of its batch's folder: a path elsewhere (another batch's run read
    as this one's) is refused."""

    def move(d):
        d["runs"][1]["file"] = name

    edit_json(batch_dir / "batch.json", move)
    expect_error(capsys, tmp_path, batch_dir, "batch.json", "must be a file name in the batch")


@pytest.mark.parametrize(
    "value, needle",
    [("1e30", "1e+30 m/s² is beyond any bogie's motion"), ("-750", "-750 m/s² is beyond")],
)
def test_a_glitch_beyond_any_bogie_motion(capsys, tmp_path, batch_dir, value, needle):
    """One absurd sample (a logger glitch) was assessed with status 0 and D = 100 %."""

    def spoil(lines):
        header = lines[0].split(",")
        cells = lines[40].split(",")
        cells[header.index("bogie1_acc")] = value
        return [*lines[:40], ",".join(cells), *lines[41:]]

    rewrite_csv(batch_dir / "run_001.csv", spoil)
    expect_error(capsys, tmp_path, batch_dir, "run_001.csv", "column bogie1_acc row 41", needle)


def test_a_dead_channel(capsys, tmp_path, batch_dir):
    """A gyro that reads 0 throughout was taken as a run without pitch."""

    def kill(lines):
        k = lines[0].split(",").index("bogie2_pitch_rate")
        rows = [ln.split(",") for ln in lines[1:]]
        for r in rows:
            r[k] = "0.0"
        return [lines[0], *(",".join(r) for r in rows)]

    rewrite_csv(batch_dir / "run_001.csv", kill)
    expect_error(capsys, tmp_path, batch_dir, "run_001.csv", "bogie2_pitch_rate is constant (0)")


@pytest.mark.parametrize("gz_named_csv", [True, False])
def test_compression_that_the_name_does_not_say(capsys, tmp_path, batch_dir, gz_named_csv):
    if gz_named_csv:  # a .csv that is gzip-compressed
        p = batch_dir / "run_001.csv"
        p.write_bytes(gzip.compress(p.read_bytes()))
        expect_error(capsys, tmp_path, batch_dir, "run_001.csv", "is gzip-compressed", ".csv.gz")
    else:  # a .csv.gz that is plain text
        p = batch_dir / "run_000.csv.gz"
        p.write_bytes(gzip.decompress(p.read_bytes()))
        expect_error(capsys, tmp_path, batch_dir, "run_000.csv.gz", "is not gzip-compressed")


@pytest.mark.parametrize("command", ["profile", "simulate"])
def test_output_folder_that_cannot_be_made(capsys, tmp_path, batch_dir, command):
    """An output folder under a file (or on a read-only or full disk): one line, exit 2,
    not a traceback."""
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    problem = Path(__file__).resolve().parents[1] / "problems" / "mril-beam.toml"
    src = str(batch_dir) if command == "profile" else str(problem)
    status, err = run_cli(capsys, command, src, "--out", str(blocker / "out"))
    assert status == 2 and len(err) == 1 and err[0].startswith("railopt: error: ")
    assert str(blocker / "out") in err[0] or str(blocker) in err[0]


def test_the_same_batch_twice(capsys, tmp_path, batch_dir):
    """Given twice, a batch would count its runs twice in its site's baseline."""
    out = tmp_path / "out"
    status, err = run_cli(capsys, "assess", str(batch_dir), f"{batch_dir}/", "--out", str(out))
    assert status == 2 and len(err) == 1 and "given twice" in err[0]
    assert not out.exists()
