"""Fleet self-calibration: recovery of known local properties, consistency, errors.

Synthetic batches: a random profile on rigid track (so the AP is the profile exactly),
bogie signals from the forward Newmark model with known per-run m_v, I_v and speed;
the reference globals are exact, so the solvers must recover the truth closely.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from railopt.batch import read_batch, write_batch
from railopt.calibration import (
    CalibrationError,
    ProblemOptions,
    build_problem,
    calibrate,
    write_calibration,
)
from railopt.calibration.speed import AGREEMENT, best_speed, delay_speed
from railopt.calibration.transcription import MIN_CALIBRATION_M
from railopt.newmark import forward_signals, sdof_filters
from railopt.vehicles import parameter_sets

SAMPLES = str(Path(__file__).resolve().parent / "data" / "sample-bridge")


def random_profile(rng, length_m, lam=(1.0, 40.0), rms=1e-3, n=120):
    """Smooth random profile r(x) (sum of sinusoids, amplitude ∝ wavelength^1.5),
    tapered to zero slope and value at its start."""
    lam_k = np.exp(rng.uniform(np.log(lam[0]), np.log(lam[1]), n))
    amp = lam_k**1.5
    ph = rng.uniform(0, 2 * np.pi, n)

    def r(x):
        x = np.asarray(x, float)
        y = np.sum(amp * np.sin(2 * np.pi * x[..., None] / lam_k + ph), axis=-1)
        return y

    xs = np.linspace(0, length_m, 4000)
    scale = rms / np.std(r(xs))

    def prof(x):
        x = np.asarray(x, float)
        taper = np.clip(x / 15.0, 0, 1) ** 3 * (
            6 * np.clip(x / 15.0, 0, 1) ** 2 - 15 * np.clip(x / 15.0, 0, 1) + 10
        )
        return scale * taper * r(x)

    return prof


def make_batch(tmp_path, n_runs=5, seed=1, approach_m=80.0, fs=1000.0, site_mean_factor=1.0):
    """A batch over a rigid track with known local properties; returns (path, truth)."""
    rng = np.random.default_rng(seed)
    car = parameter_sets()["table4"]
    prof = random_profile(rng, approach_m + 200)
    dt = 1 / fs
    runs, meta_runs, truth = {}, [], []
    for i in range(n_runs):
        m_v = car.m_v * (1 + 0.08 * rng.standard_normal())
        I_v = car.I_v * (m_v / car.m_v) * (1 + 0.03 * rng.standard_normal())
        v = rng.uniform(22, 32)
        x0 = 30.0  # profile coordinate of axle 4 at t = 0 (the taper lies behind it)
        offs = np.array([0.0, 2 * car.L_b, 2 * car.L_v, 2 * car.L_v + 2 * car.L_b])
        x1_0 = x0 + offs[-1]  # axle 1 at t = 0
        te = approach_m / v  # axle 1 reaches the "bridge" at x1_0 + approach_m
        t = np.arange(int((te + (offs[-1] + 10) / v) * fs)) * dt
        xa = x1_0 + v * t[:, None] - offs[None, :]
        r = prof(xa)
        h = 1e-4
        r_dot = (prof(xa + h) - prof(xa - h)) / (2 * h) * v
        r = r - r[0]
        veh = car.__class__(**{**car.__dict__, "m_v": m_v, "I_v": I_v})
        sig = forward_signals(veh.system(), r, r_dot, dt)
        fname = f"run_{i:03d}.csv"
        runs[fname] = {"time_s": t} | {
            k: sig[k]
            for k in ("bogie1_acc", "bogie1_pitch_rate", "bogie2_acc", "bogie2_pitch_rate")
        }
        gps = v * (1 + (0.08 if i == 1 else 0.01 * rng.standard_normal()))
        meta_runs.append({"file": fname, "speed_gps_mps": round(gps, 3), "bridge_entry_time_s": te})
        truth.append({"m_v": m_v, "I_v": I_v, "speed_mps": v})
    glob = {
        k: getattr(car, k) for k in ("m_b", "I_b", "m_w", "k_p", "c_p", "k_s", "c_s", "L_b", "L_v")
    }
    meta = {
        "sample_rate_hz": fs,
        "vehicle": {
            "model": "carriage-4axle",
            "global": glob,
            "local_mean": {"m_v": car.m_v * site_mean_factor, "I_v": car.I_v * site_mean_factor},
        },
        "site": {"id": "synthetic", "bridge_length_m": 10.0, "healthy": True},
        "runs": meta_runs,
    }
    path = write_batch(tmp_path / f"batch{seed}", meta, runs)
    (path / "truth.json").write_text(json.dumps({"runs": truth}))
    return path, truth


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    path, truth = make_batch(tmp_path_factory.mktemp("cal"))
    return read_batch(path), np.array([[t["m_v"], t["I_v"], t["speed_mps"]] for t in truth])


@pytest.fixture(scope="module")
def synth_problem(synth):
    return build_problem(synth[0])


def rel_err(theta, truth):
    return np.abs(np.asarray(theta) / truth - 1)


def test_delay_speed_recovers_known_delay():
    """A signal and its copy delayed by baseline / v give back v (sub-sample delay)."""
    rng = np.random.default_rng(3)
    dt, v, base = 1e-3, 27.3, 19.0
    prof = random_profile(rng, 300)
    t = np.arange(6000) * dt
    lead = prof(50 + v * t)
    trail = prof(50 + v * t - base)
    est = delay_speed(lead, trail, dt, base, t_end=5.5, v_guess=v * 1.07)
    assert abs(est.speed_mps / v - 1) < 2e-4
    assert est.correlation > 0.99


def _correlations_loop(spl, t, b, taus, t_start, t_end, n_min, shifted):
    """The coarse correlations tau by tau: the spline evaluated at every tau, or
    (``shifted``) taken from its grids at ``taus[0]`` and ``taus[1]`` shifted by whole
    samples, window by window."""
    i1 = int(np.searchsorted(t, t_end, "right"))
    grids = [spl(t[:i1] - taus[p]) for p in (0, 1)]
    out = np.zeros(len(taus))
    for j, tau in enumerate(taus):
        lo = int(np.searchsorted(t, t_start + tau, "left"))
        if i1 - lo >= n_min:
            m, p = divmod(j, 2)
            pred = grids[p][lo - m : i1 - m] if shifted else spl(t[lo:i1] - tau)
            obs = b[lo:i1]
            out[j] = pred @ obs / np.sqrt((pred @ pred) * (obs @ obs) + 1e-300)
    return out


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**32 - 1), st.floats(0.0, 1.0), st.floats(0.05, 0.6), st.booleans())
def test_coarse_correlations_equal_the_loop_over_taus(seed, frac, t_start, drift):
    """Cumulative sums and one FFT correlation per half-sample grid against the windows
    written out: the spline at every tau for taus half a sample apart; with a spacing
    that drifts off it (``drift``), so that windows start samples early, the same grids
    shifted window by window."""
    from scipy.interpolate import make_interp_spline

    from railopt.calibration.speed import _coarse_correlations

    rng = np.random.default_rng(seed)
    dt = 1e-3
    t = np.arange(1500) * dt
    a = np.cumsum(rng.normal(size=len(t)))
    b = np.roll(a, 200) + 0.2 * rng.normal(size=len(t))
    spl = make_interp_spline(t, a, k=3)
    step = dt / 2 * (1 + (rng.uniform(0.002, 0.01) if drift else 0.0))
    taus = 0.05 + frac * dt + np.arange(600) * step
    t_end = t[-1] - 0.1
    got = _coarse_correlations(spl, t, b, taus, t_start, t_end, 10)
    want = _correlations_loop(spl, t, b, taus, t_start, t_end, 10, shifted=drift)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    v=st.floats(12.0, 34.0),
    extra_m=st.floats(0.0, 30.0),
    gps_error=st.floats(-0.08, 0.08),
)
@example(seed=4, v=33.0, extra_m=0.0, gps_error=0.0)  # before: 19.2 m/s at correlation 1.000
@example(seed=23, v=27.0, extra_m=10.0, gps_error=0.0)  # before: 40.7 m/s at 0.84
def test_speed_from_a_record_too_short_for_the_bogie_baseline(seed, v, extra_m, gps_error):
    """Records from the shortest the calibration accepts (40 m after the first 0.5 s, 3 m
    before the bridge) to 30 m more: axle 3, 19 m behind axle 1, shares little or none
    of axle 1's track within them. The speed trusted for the run (:func:`best_speed`)
    is never grossly wrong (within the 5 % by which it must agree with the other
    baseline), or there is none (GPS then). Before, the bogie-to-bogie delay over the
    few metres left was trusted on its correlation (15 of 720 such records: e.g.
    19.2 m/s at 1.000 for a run at 33 m/s; on simulated batches with 55 m of approach,
    15.5 m/s at 1.000 for one at 27 m/s). Errors of a few per cent remain possible on
    windows of 8-20 m (3.4 % over 8 m, 1.4 % over 18 m, seen in this test's search)."""
    rng = np.random.default_rng(seed)
    dt, offsets = 1e-3, (0.0, 2.56, 19.0)
    prof = random_profile(rng, 300)
    t_end = (MIN_CALIBRATION_M + 3.0 + extra_m) / v + 0.5
    t = np.arange(int(t_end / dt) + 1) * dt
    ap = [prof(50 + v * t - o) for o in offsets]
    gps = v * (1 + gps_error)
    est = {
        name: delay_speed(ap[0], ap[h], dt, offsets[h], t_end, gps)
        for name, h in (("axles", 1), ("bogies", 2))
    }
    best = best_speed(est, gps)
    assert best is None or abs(best.speed_mps / v - 1) < AGREEMENT["axles"]


def test_problem_jacobian_matches_finite_differences(synth):
    batch, truth = synth
    pb = build_problem(batch)
    th = truth * np.array([1.03, 0.97, 1.0005])
    r, J = pb.residuals(th, jacobian=True)
    for col in (0, 1, 2, 7):
        i, j = divmod(col, 3)
        t2 = th.copy()
        step = 1e-6 * t2[i, j]
        t2[i, j] += step
        fd = (pb.residuals(t2) - r) / step
        assert np.linalg.norm(fd - J[:, col]) < 1e-3 * np.linalg.norm(fd)


def _newmark_loop(m, c, k, dt, f):
    """u, v of ``m ü + c u̇ + k u = f`` by the average-acceleration recursion, one sample
    at a time (the independent check of the vectorised body states)."""
    den, nu, nv, _ = sdof_filters(m, c, k, dt)
    u, v = np.zeros(len(f)), np.zeros(len(f))
    for n in range(len(f)):
        for out, num in ((u, nu), (v, nv)):
            acc = sum(num[i] * f[n - i] for i in range(3) if n >= i)
            acc -= sum(den[i] * out[n - i] for i in (1, 2) if n >= i)
            out[n] = acc / den[0]
    return u, v


@settings(max_examples=5, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 3))
def test_body_states_equal_a_plain_newmark_loop(synth_problem, seed, P):
    """Every trial, run and body DOF with its own masses (the banded solve of
    :func:`railopt.newmark.lfilter_rows`) against the recursion written out."""
    pb = synth_problem
    rng = np.random.default_rng(seed)
    n, J = pb.body_force.shape[:2]
    masses = pb.theta_ref[None, :, :J] * rng.uniform(0.7, 1.3, (P, n, J))
    u, v = pb.body_states(masses)
    for p, i, j in [(rng.integers(P), rng.integers(n), rng.integers(J)) for _ in range(3)]:
        f = pb.body_force[i, j]
        ue, ve = _newmark_loop(masses[p, i, j], pb.body_c[j], pb.body_k[j], pb.dt_body, f)
        np.testing.assert_allclose(u[p, i, j], ue, rtol=1e-9, atol=1e-12 * np.abs(ue).max())
        np.testing.assert_allclose(v[p, i, j], ve, rtol=1e-9, atol=1e-12 * np.abs(ve).max())


def test_objective_is_minimal_near_truth(synth):
    """The data term at the truth is far below its value at the site means."""
    batch, truth = synth
    pb = build_problem(batch)
    at_truth = pb.data_misfit(pb.grid_aps(truth))
    at_start = pb.data_misfit(pb.grid_aps(pb.start()))
    assert at_truth < 0.05 * at_start


@pytest.mark.parametrize("method", ["lsq", "ipopt", "ipopt-constrained"])
def test_gradient_solvers_recover_known_properties(synth, method):
    batch, truth = synth
    res = calibrate(batch, method=method, mass_level="data")
    e = rel_err(res.theta, truth)
    assert res.converged
    assert np.max(e[:, 2]) < 1e-3  # speeds (0.1 %; the target is 0.3 % median)
    assert np.median(e[:, 0]) < 0.01 and np.median(e[:, 1]) < 0.02
    # the GPS speed of run 1 was 8 % off: the calibrated speed is not
    assert e[1, 2] < 1e-3


@pytest.mark.slow
def test_cross_entropy_recovers_known_properties(synth):
    batch, truth = synth
    res = calibrate(batch, method="ce", mass_level="data", population=200, seed=2)
    e = rel_err(res.theta, truth)
    assert np.max(e[:, 2]) < 1e-3
    assert np.median(e[:, 0]) < 0.015 and np.median(e[:, 1]) < 0.03
    lsq = calibrate(batch, method="lsq", mass_level="data")
    assert res.objective <= lsq.objective * 1.02 + 1e-9


def test_constrained_and_condensed_reach_the_same_optimum(synth):
    """The Newmark-constrained CasADi NLP (node states as variables, the Newmark steps as
    constraints, the mean profile projected out) and the condensed problem (states
    eliminated) are one objective: same optimum, to far inside the posterior sd, each
    reporting its formulation; ``ipopt``, the default, is the constrained one."""
    batch, truth = synth
    con = calibrate(batch, method="ipopt-constrained", mass_level="data")
    den = calibrate(batch, method="ipopt-condensed", mass_level="data")
    assert con.converged and den.converged
    assert con.formulation == "newmark-constrained" and den.formulation == "condensed"
    assert calibrate(batch).formulation == "newmark-constrained"  # the default, ipopt
    assert con.to_json()["formulation"] == "newmark-constrained"
    assert con.objective == pytest.approx(den.objective, rel=1e-6)
    assert np.max(np.abs(con.theta - den.theta) / den.posterior_sd) < 1e-3
    # the NLP's own objective (its residuals, projected) is the numpy problem's
    pb = build_problem(batch)
    assert con.extra["objective"] == pytest.approx(pb.objective(con.theta), rel=1e-6)
    # and it is an optimum: a step along any run's speed raises it
    for i in range(len(truth)):
        th = con.theta.copy()
        th[i, 2] *= 1 + 3e-4
        assert pb.objective(th) > pb.objective(con.theta)


@pytest.fixture(scope="module")
def synth_optimum(synth):
    """The synthetic batch's problem, its condensed optimum and the posterior sd there."""
    from railopt.calibration.condensed import ipopt_condensed

    pb = build_problem(synth[0])
    theta, _ = ipopt_condensed(pb)
    return pb, theta, pb.fisher(theta)["posterior_sd"]


@settings(max_examples=2, deadline=None)
@given(segment=st.integers(20, 300))
@example(segment=10_000)  # one segment: no node at all (single shooting)
def test_shooting_reaches_the_condensed_optimum_whatever_the_segment(synth_optimum, segment):
    """The multiple-shooting NLP, node states every ``segment`` body samples and the
    Newmark steps between them composed, is the condensed problem's objective: the same
    optimum for any segment length. (``segment=1``, every sample a node, is the same NLP
    too, but its Hessian is dense over every run's node states.)"""
    from railopt.calibration.constrained import ipopt_constrained

    pb, theta, sd = synth_optimum
    th, rep = ipopt_constrained(pb, segment=segment)
    assert rep["converged"] and rep["segment_samples"] == segment
    assert rep["objective"] == pytest.approx(pb.objective(theta), rel=1e-9)
    assert np.max(np.abs(th - theta) / sd) < 1e-6


@pytest.mark.parametrize("segment", [None, 20])
def test_the_templates_newmark_steps_are_the_problems_filters(synth_optimum, segment):
    """The SX template's Newmark steps, restarted from the node states at every node, give
    the body samples of the problem's own Newmark filters (``body_states``), and with the
    node states taken from those filters every continuity constraint holds."""
    from railopt.calibration.constrained import ConstrainedNLP

    pb = synth_optimum[0]
    nlp = ConstrainedNLP(pb, segment=segment)
    body, _, g_run, _ = nlp.body_functions()
    J = len(pb.body_c)
    u, v = (s[0] for s in pb.body_states(nlp.theta0[None, :, :J]))
    for i in range(pb.n_runs):
        b, g = (np.asarray(o).ravel() for o in (body(nlp.X0[:, i], nlp.D[:, i]),
                                                g_run(nlp.X0[:, i], nlp.D[:, i])[0]))  # fmt: skip
        ref = pb.Pc @ v[i] + pb.Pk @ u[i]  # (A, Nb)
        np.testing.assert_allclose(b, ref.ravel(), rtol=1e-9, atol=1e-12 * np.abs(ref).max())
        assert np.max(np.abs(g), initial=0.0) < 1e-9


def test_a_long_record_gets_longer_segments_not_more_nodes(synth_optimum):
    """By default a run gets at most MAX_NODES shooting nodes (the Hessian is dense in
    them); a segment asked for is kept."""
    from railopt.calibration.constrained import MAX_NODES, SEGMENT_SAMPLES, ConstrainedNLP

    pb = synth_optimum[0]
    Nb = pb.body_force.shape[-1]
    auto = ConstrainedNLP(pb)
    assert len(auto.nodes) <= MAX_NODES and auto.segment >= SEGMENT_SAMPLES
    assert len(auto.nodes) == len(range(auto.segment, Nb - 1, auto.segment))
    asked = ConstrainedNLP(pb, segment=20)
    assert asked.segment == 20 and len(asked.nodes) == len(range(20, Nb - 1, 20)) > MAX_NODES


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"approach_m": 35.0, "seed": 4}, "off-bridge track"),
        ({"site_mean_factor": 1.6, "seed": 5}, "disagrees with the data"),
    ],
)
def test_constrained_cli_refuses_a_short_batch_or_a_wrong_prior(tmp_path, capsys, kwargs, message):
    """A batch too short or a site mean the data contradict: one line, exit status 2, no
    calibration written, whatever the formulation."""
    from railopt.cli import main

    path, _ = make_batch(tmp_path, n_runs=4, **kwargs)
    for method in ("ipopt-constrained", "ipopt-condensed"):
        out = tmp_path / f"cal-{method}"
        status = main(["calibrate", str(path), "--method", method, "--out", str(out)])
        err = capsys.readouterr().err.strip()
        assert status == 2
        assert message in err and len(err.splitlines()) == 1
        assert not (out / "calibration.json").exists()


def test_mass_level_is_the_site_mean(synth):
    batch, truth = synth
    res = calibrate(batch, method="lsq", mass_level="site-mean")
    m = res.theta[:, 0].mean()
    assert abs(m / batch.vehicle.local_mean["m_v"] - 1) < 1e-9
    fit = res.extra["theta_fit"]
    # ratios between runs are the fit's
    np.testing.assert_allclose(res.theta[:, 0] / res.theta[0, 0], fit[:, 0] / fit[0, 0])


def test_too_short_off_bridge_segment_is_an_error(tmp_path):
    path, _ = make_batch(tmp_path, n_runs=3, approach_m=35.0, seed=4)
    batch = read_batch(path)
    with pytest.raises(CalibrationError, match="off-bridge track"):
        build_problem(batch)


def test_wrong_site_mean_is_an_error(tmp_path):
    path, _ = make_batch(tmp_path, n_runs=4, seed=5, site_mean_factor=1.6)
    batch = read_batch(path)
    with pytest.raises(CalibrationError, match="disagrees with the data"):
        calibrate(batch, method="lsq")


def test_unknown_method_is_an_error(synth):
    with pytest.raises(CalibrationError, match="unknown calibration method"):
        calibrate(synth[0], method="newton")


def test_write_calibration_is_readable_by_profile(tmp_path, synth):
    from railopt.properties import read_properties

    batch, truth = synth
    res = calibrate(batch, method="lsq")
    write_calibration(tmp_path, batch, res)
    data = json.loads((tmp_path / "calibration.json").read_text())
    assert {"global", "runs", "method", "seconds", "objective", "converged"} <= set(data)
    props = read_properties(tmp_path / "calibration.json", batch)
    np.testing.assert_allclose([r.speed_mps for r in props.runs], res.theta[:, 2])
    assert len(list((tmp_path / "profiles").glob("*.csv"))) == len(batch.runs)
    assert (tmp_path / "profile_mean.csv").exists()


def test_halfcar_calibrates_speed_only(synth):
    batch, truth = synth
    res = calibrate(batch, method="lsq", analysis="halfcar")
    e = rel_err(res.theta[:, 2], truth[:, 2])
    assert np.max(e) < 1e-3
    assert all(r.local["m_v"] == batch.vehicle.local_mean["m_v"] for r in res.properties.runs)


def test_halfcar_can_take_the_carriage_masses(synth):
    """``halfcar_masses="calibrated"``: the half-car's runs carry the masses the carriage
    problem found (near the truth), not the site means; a bad choice is an error."""
    batch, truth = synth
    car = calibrate(batch, method="lsq")
    half = calibrate(batch, method="lsq", analysis="halfcar", halfcar_masses="calibrated")
    m_half = np.array([r.local["m_v"] for r in half.properties.runs])
    np.testing.assert_allclose(m_half, [r.local["m_v"] for r in car.properties.runs])
    assert np.max(rel_err(m_half, truth[:, 0])) < 0.02
    assert np.ptp(m_half) > 0.02 * m_half.mean()  # the runs differ, as their truth does
    with pytest.raises(CalibrationError, match="halfcar_masses"):
        calibrate(batch, method="lsq", analysis="halfcar", halfcar_masses="nominal")


def test_sample_batch_speeds_and_masses():
    """On the independent simulator's sample batch (globals 5 % off)."""
    from railopt.batch import read_truth

    batch = read_batch(f"{SAMPLES}/healthy")
    tr = read_truth(f"{SAMPLES}/healthy")
    truth = np.array([[r["m_v"], r["I_v"], r["speed_mps"]] for r in tr["runs"]])
    res = calibrate(batch, method="lsq", problem_options=ProblemOptions())
    e = rel_err(res.theta, truth)
    assert np.median(e[:, 2]) < 0.003
    site = np.array([batch.vehicle.local_mean["m_v"], batch.vehicle.local_mean["I_v"]])
    e_site = np.abs(site / truth[:, :2] - 1)
    assert e[:, 0].mean() <= e_site[:, 0].mean()
    assert e[:, 1].mean() <= e_site[:, 1].mean()


def test_not_converged_is_marked_and_cli_exits_3(tmp_path, synth, monkeypatch):
    """A solver stopped early: converged False, the estimate written and marked, exit 3."""
    import railopt.calibration as cal
    from railopt.cli import main

    batch, _ = synth
    real = cal.calibrate

    def stopped_early(b, method="ipopt", analysis="carriage", progress=False, **kw):
        return real(b, method="lsq", analysis=analysis, max_nfev=1)

    monkeypatch.setattr(cal, "calibrate", stopped_early)
    out = tmp_path / "cal"
    status = main(["calibrate", str(batch.path), "--out", str(out)])
    assert status == 3
    data = json.loads((out / "calibration.json").read_text())
    assert data["converged"] is False and "warning" in data
    assert len(data["runs"]) == len(batch.runs)


def test_ipopt_converges_on_a_large_residual_batch(tmp_path):
    """A second vehicle (coach-b) over a real track model: the runs' APs never agree
    exactly, and with a Gauss-Newton Hessian IPOPT used to stop at its iteration limit
    short of ``tol`` with the properties already still (reported as not converged, exit
    status 3 on good data). It must now report convergence, at the optimum that
    scipy's least_squares finds independently."""
    from railopt.simulate.scenarios import simulate_scenario

    root = Path(__file__).resolve().parents[1]
    problem = tmp_path / "coach.toml"
    problem.write_text(
        f'extends = "{(root / "problems" / "blind-test-coach.toml").as_posix()}"\n'
        "[scenario]\nruns = 6\n[bridge]\ndamage_percent = [0.0]\n[profile]\ncount = 1\n"
    )
    (path,) = simulate_scenario(problem, tmp_path / "out")
    batch = read_batch(path)
    ip = calibrate(batch, method="ipopt")
    ls = calibrate(batch, method="lsq")
    assert ip.converged and ls.converged
    assert np.max(np.abs(ip.theta / ls.theta - 1)) < 1e-4
    assert ip.objective == pytest.approx(ls.objective, rel=1e-6)


@pytest.mark.slow
def test_constrained_on_a_two_axle_batch(tmp_path):
    """A ``halfcar-2axle`` batch (the wagon of problems/vehicles.toml): no body DOF and
    the speeds the only unknowns; the constrained NLP is then the B-spline alone, at
    the condensed problem's optimum."""
    from railopt.simulate.scenarios import simulate_scenario

    root = Path(__file__).resolve().parents[1]
    problem = tmp_path / "wagon.toml"
    problem.write_text(
        f'extends = "{(root / "problems" / "blind-test.toml").as_posix()}"\n'
        "[scenario]\nruns = 4\n[bridge]\ndamage_percent = [0.0]\n[profile]\ncount = 1\n"
        "[vehicle]\nparameters = 'wagon-2axle'\nmass_sd = 0.05\ninertia_sd = 0.03\n"
    )
    (path,) = simulate_scenario(problem, tmp_path / "out")
    batch = read_batch(path)
    con = calibrate(batch, method="ipopt-constrained", analysis="halfcar")
    den = calibrate(batch, method="ipopt-condensed", analysis="halfcar")
    assert con.converged and den.converged
    np.testing.assert_allclose(con.theta[:, 2], den.theta[:, 2], rtol=1e-7)
    assert con.objective == pytest.approx(den.objective, rel=1e-6)
