"""Simulator variety keys: elastic bearings, the deck's own track, graded transitions.

Physics against closed forms on structures built directly (no time integration), and
the scenario keys' defaults, which must leave every existing scenario as it was.
"""

from __future__ import annotations

import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from railopt.errors import InputError
from railopt.simulate.bridge import (
    BearingParams,
    BridgeParams,
    SoilParams,
    build_structure,
    static_deflection,
    static_mril,
)
from railopt.simulate.scenarios import batch_truth, load_scenario, plan_scenario
from railopt.simulate.track import TrackParams, track_fields

PROBLEMS = Path(__file__).resolve().parents[1] / "problems"
L20, EI20, M20 = 20.0, 11.55e9, 9.6e3


def bare_beam_on_bearings(k, EI=EI20, span=L20, damage=0.0):
    """A bare simply supported beam whose two supports are springs ``k`` (N/m)."""
    br = BridgeParams(span, EI, M20, element=0.25, soil=None, bearing=BearingParams(k, 1e5))
    return br, build_structure(br, np.full(br.n_elements, EI * (1 - damage / 100)))


def track_bridge(bridge: BridgeParams, track: TrackParams, seed=0):
    fields = track_fields(track, -40.0, bridge.span + 40.0, np.random.default_rng(seed))
    return build_structure(bridge, np.full(bridge.n_elements, bridge.EI), track, fields)


# --- elastic bearings -------------------------------------------------------------------


@pytest.mark.parametrize("k", [1e8, 5e8, 2e9])
def test_beam_on_elastic_bearings_mid_span_closed_form(k):
    """A mid-span load P deflects the beam P L³/(48 EI) + P/(2k); its flexural part (the
    deck's deflection less the line between the support displacements) is P L³/(48 EI)."""
    _, s = bare_beam_on_bearings(k)
    P = 1e5
    flexure = P * L20**3 / (48 * EI20)
    d = static_deflection(s, s.deck, L20 / 2, P, L20 / 2)[0]
    assert d == pytest.approx(flexure + P / (2 * k), rel=1e-2)
    m = static_mril(s)
    assert P * m.mid("total") == pytest.approx(flexure + P / (2 * k), rel=1e-2)
    assert P * m.mid("deck") == pytest.approx(flexure, rel=1e-2)


def test_beam_on_elastic_bearings_mril_closed_form():
    """J⁰(x) = x²(L−x)²/(3 EI L) + ((1 − a)² + a²)/k with a = x/L; the deck part is the
    first term alone, its area L⁴/(90 EI); the bridge's (bearings included) both, the
    rail's own on a bare beam."""
    k = 3e8
    _, s = bare_beam_on_bearings(k)
    m = static_mril(s, 101)
    a = m.x / L20
    flexure = m.x**2 * (L20 - m.x) ** 2 / (3 * EI20 * L20)
    rigid = ((1 - a) ** 2 + a**2) / k
    scale = (flexure + rigid).max()
    assert np.max(np.abs(m.total - (flexure + rigid))) < 5e-3 * scale
    assert np.max(np.abs(m.deck - flexure)) < 5e-3 * flexure.max()
    assert m.area("deck") == pytest.approx(L20**4 / (90 * EI20), rel=5e-3)
    np.testing.assert_array_equal(m.bridge, m.total)
    np.testing.assert_allclose(m.bridge - m.deck, rigid, rtol=1e-9, atol=0)


def test_eq24_on_the_flexure_gives_the_damage_on_bearings():
    """A uniform loss of EI on elastic bearings: Eq 24 on the deck's flexure is the loss
    itself, on the total deflection (bearings included) it is less."""
    k, damage = 2e8, 10.0
    ref = static_mril(bare_beam_on_bearings(k)[1], 51)
    cur = static_mril(bare_beam_on_bearings(k, damage=damage)[1], 51)
    for which in ("mid", "area"):
        deck = 100 * (1 - getattr(ref, which)("deck") / getattr(cur, which)("deck"))
        total = 100 * (1 - getattr(ref, which)("total") / getattr(cur, which)("total"))
        assert deck == pytest.approx(damage, abs=1e-6)
        assert total < damage - 1


@pytest.mark.parametrize("name", ["fleet-bearings.toml", "fleet-deck-track.toml"])
def test_truth_on_the_bridge_with_its_bearings(name):
    """truth.json's ``d*_bridge_true`` (Eq 24 on the deck with its support displacements):
    on rigid supports the flexure's own; on bearings, whose rigid-body part EI leaves as
    it is, diluted by that part's share of the healthy line, h_r / h:
    D_bridge = D (1 − h_r / h) / (1 − D h_r / h) for an unchanged h_r. A test that
    could tell a wrong truth: the share is 6-15 % here, D_bridge 0.4-1.2 points below D."""
    plan = plan_scenario(PROBLEMS / name)
    damaged = [b for b in plan.batches if b.damage_percent > 0]
    for b in damaged:
        t = batch_truth(plan, b)
        healthy = static_mril(plan.structures[(b.profile_index, "healthy")].build())
        for i, which in ((1, "mid"), (2, "area")):
            d, got = t[f"d{i}_true"] / 100, t[f"d{i}_bridge_true"] / 100
            if name == "fleet-deck-track.toml":
                assert got == pytest.approx(d, abs=1e-12)
                continue
            h, h_flex = getattr(healthy, which)("bridge"), getattr(healthy, which)("deck")
            share = 1 - h_flex / h
            assert 0.03 < share < 0.3
            # rel: the track on the deck shares a load between the supports a little
            # differently once EI changes (a deck without track: exact).
            assert got == pytest.approx(d * (1 - share) / (1 - d * share), rel=2e-3)


def test_rigid_supports_are_the_default():
    """Without bearings the deck's end displacements are no DOFs: deck part = total."""
    br = BridgeParams(L20, EI20, M20, element=0.25, soil=None)
    s = build_structure(br, np.full(br.n_elements, EI20))
    m = static_mril(s, 51)
    np.testing.assert_array_equal(m.deck, m.total)
    np.testing.assert_array_equal(m.bridge, m.total)
    assert br.bearing is None and br.deck_track is None


# --- the track on the deck --------------------------------------------------------------


def test_deck_track_changes_only_the_deck():
    """Stiffer ballast and sub-ballast on the deck: far from the bridge the static rail
    deflection is unchanged, on the deck it is smaller; softer ones make it larger. The
    deck's flexure hardly changes (the track is no structural member)."""
    tr = TrackParams()
    br = BridgeParams(10.2, 6e9, 1.2e4, element=0.3)
    stiff = replace(tr, ballast_k=1.5 * tr.ballast_k, subballast_k=2 * tr.subballast_k)
    soft = replace(tr, ballast_k=0.5 * tr.ballast_k, pad_k=0.5 * tr.pad_k)
    s0 = track_bridge(br, tr)
    s_stiff = track_bridge(replace(br, deck_track=stiff), tr)
    s_soft = track_bridge(replace(br, deck_track=soft), tr)

    def rail(s, x):
        return static_deflection(s, s.contact, x, 1e5, x)[0]

    for x in (-30.0, -20.3, 35.0, 45.0):
        assert rail(s_stiff, x) == pytest.approx(rail(s0, x), rel=1e-9)
        assert rail(s_soft, x) == pytest.approx(rail(s0, x), rel=1e-9)
    for x in (0.6, 5.1, 5.4, 9.6):
        assert rail(s_stiff, x) < 0.95 * rail(s0, x)
        assert rail(s_soft, x) > 1.05 * rail(s0, x)
    m0, m1 = static_mril(s0, 51), static_mril(s_stiff, 51)
    assert m1.mid("total") < m0.mid("total")
    assert m1.mid("deck") == pytest.approx(m0.mid("deck"), rel=1e-2)


def test_deck_track_masses_sit_on_the_deck_sleepers():
    """A heavier ballast bed on the deck adds the difference once per deck sleeper
    (0 <= x <= span) to the total mass; the same track on the deck changes nothing."""
    tr = TrackParams(gp_sd=0.05)
    br = BridgeParams(10.2, 6e9, 1.2e4, element=0.3)
    fields = track_fields(tr, -30.0, 40.0, np.random.default_rng(3))
    ei = np.full(br.n_elements, br.EI)
    s0 = build_structure(br, ei, tr, fields)
    same = build_structure(replace(br, deck_track=tr), ei, tr, fields)
    for name in ("M", "C", "K"):
        A, B = getattr(s0, name), getattr(same, name)
        assert (A != B).nnz == 0
    heavy = replace(tr, ballast_mass=tr.ballast_mass + 250.0)
    s1 = build_structure(replace(br, deck_track=heavy), ei, tr, fields)
    xs = fields.x_sleepers
    n_deck = int(np.sum((xs >= 0) & (xs <= br.span)))
    assert n_deck == 18
    assert s1.M.sum() - s0.M.sum() == pytest.approx(250.0 * n_deck, rel=1e-9)
    assert (s1.K != s0.K).nnz == 0


def test_deck_track_cannot_change_the_sleeper_grid():
    tr = TrackParams()
    br = BridgeParams(10.2, 6e9, 1.2e4, element=0.3, deck_track=replace(tr, sleeper_spacing=0.5))
    with pytest.raises(ValueError, match="sleeper_spacing"):
        track_bridge(br, tr)


# --- graded transitions -----------------------------------------------------------------


@pytest.mark.parametrize("k, k_far", [(3e8, 3e7), (3e7, 3e9)])
def test_graded_soil_is_monotone_between_k_and_k_far(k, k_far):
    soil = SoilParams(8.0, k, 8e4, 800.0, k_far=k_far)
    s = np.linspace(0.0, 8.0, 41)
    ks, cs = soil.stiffness(s)
    assert ks[0] == pytest.approx(k) and ks[-1] == pytest.approx(k_far)
    steps = np.diff(ks) * np.sign(k_far - k)
    assert np.all(steps > 0)
    assert np.all((ks >= min(k, k_far)) & (ks <= max(k, k_far)))
    np.testing.assert_allclose(cs, 8e4 * ks / k)
    assert SoilParams(8.0, k, 8e4, 800.0).stiffness(s) == (k, 8e4)


def test_graded_soil_springs_in_the_assembled_structure():
    """The graded structure differs from the uniform one by k(s) − k on the soil DOFs'
    diagonal only (s the distance behind the abutment); k_far = k changes nothing."""
    tr = TrackParams(gp_sd=0.0)
    uniform = SoilParams(8.0, 3e8, 8e4, 800.0)
    graded = replace(uniform, k_far=3e7)
    br = BridgeParams(10.2, 6e9, 1.2e4, element=0.3, soil=uniform)
    s0 = track_bridge(br, tr)
    s1 = track_bridge(replace(br, soil=graded), tr)
    flat = track_bridge(replace(br, soil=replace(uniform, k_far=3e8)), tr)
    assert (flat.K != s0.K).nnz == 0 and (flat.C != s0.C).nnz == 0
    dK = (s1.K - s0.K).tocoo()
    dK.eliminate_zeros()
    assert np.all(dK.row == dK.col)
    x = s1.dof_x[dK.row]
    dist = np.where(x < 0, -x, x - br.span)
    assert len(x) == 2 * 13 and np.all((dist > 0) & (dist <= 8.0 + 1e-9))
    expected = graded.stiffness(dist)[0] - uniform.k
    np.testing.assert_allclose(dK.data, expected, rtol=1e-9)
    # A softer backfill far out: the rail deflects more there, as much at the abutment.
    near, far = -0.6, -7.8
    for x_load, more in ((far, True), (near, False)):
        d0 = static_deflection(s0, s0.contact, x_load, 1e5, x_load)[0]
        d1 = static_deflection(s1, s1.contact, x_load, 1e5, x_load)[0]
        assert (d1 > 1.2 * d0) if more else (d1 == pytest.approx(d0, rel=0.05))


# --- scenario keys ----------------------------------------------------------------------


def _bridge_scenarios(prefix: str | None = None) -> list[str]:
    out = []
    for p in sorted(PROBLEMS.glob("*.toml")):
        data = tomllib.loads(p.read_text())
        if p.name == "vehicles.toml" or "kind" in data.get("scenario", {}):
            continue
        if prefix is None or p.name.startswith(prefix):
            out.append(p.stem)
    return out


#: Per scenario, summed over its structures (every track profile and bridge state):
#: count, DOFs, and for K, M, C the sum of |entries| and ‖A v‖ with v = cos(0, 1, 2, …),
#: as planned before the variety keys existed. A deliberate change to a scenario's
#: bridge or track changes its row: refresh it with :func:`_fingerprint`.
# fmt: off
FINGERPRINTS = {
    "blind-test-alt": (10, 21360, 1.576826667753e16, 6.308307940307e14, 7.008481462857e06,
                       2.232087121574e05, 2.864491149346e12, 1.157652658326e11),
    "blind-test-coach": (8, 16208, 5.101738006219e15, 3.124133243967e14, 4.873852050286e06,
                         1.476382064698e05, 7.680947540528e11, 4.851048557833e10),
    "blind-test-noisy": (16, 32896, 6.413830583268e15, 3.112746351853e14, 9.348723584000e06,
                         2.816416353450e05, 7.820091267130e11, 3.983111518655e10),
    "blind-test-third": (8, 17792, 3.092312860400e16, 1.082995648304e15, 6.819480865040e06,
                         2.220655987876e05, 8.220041873167e12, 2.876991211676e11),
    "blind-test": (16, 32896, 6.413830583268e15, 3.112746351853e14, 9.348723584000e06,
                   2.816416353450e05, 7.820091267130e11, 3.983111518655e10),
    "mril-beam": (4, 640, 1.224314784000e16, 5.711504502041e14, 7.810057142857e05,
                  3.923551929733e04, 1.879997414683e12, 8.770305678429e10),
    "span-30m": (4, 9224, 1.379750339857e16, 5.772159084078e14, 4.543859708952e06,
                 1.776588080009e05, 4.228050037565e12, 1.783328131471e11),
    "span-3m": (4, 7760, 1.413532398306e14, 7.287506715267e12, 1.891653267048e06,
                5.678295181528e04, 3.414467545710e09, 2.417475558880e08),
    "span-5m": (4, 7920, 4.486837709635e14, 3.437551157707e13, 1.996294368762e06,
                5.924881641357e04, 2.144485132265e10, 1.860940789672e09),
    "span-60m": (4, 10424, 1.884884227885e16, 6.672589984567e14, 1.046874252800e07,
                 5.124352858175e05, 9.896106140488e12, 3.530051667337e11),
    "stress-fast": (4, 8344, 2.885483614046e15, 1.272225829674e14, 2.491921636571e06,
                    7.645487262986e04, 4.073125909186e11, 1.835841543433e10),
    "stress-gyro": (4, 8224, 1.646060838478e15, 8.043853777054e13, 2.337180896000e06,
                    7.041040883624e04, 1.955022816783e11, 9.957778796638e09),
    "stress-long": (3, 14574, 1.323575587799e15, 6.516440844159e13, 3.679106962286e06,
                    6.973564466891e04, 1.477094040587e11, 7.959567903347e09),
    "stress-rigid": (4, 272, 1.573871715617e15, 1.110759715724e14, 4.906162285714e05,
                     3.780453300263e04, 1.944595168783e11, 1.377885582006e10),
    "stress-slow": (4, 6104, 7.920228384711e14, 4.510256776142e13, 1.722677698189e06,
                    5.888612030667e04, 7.191855905654e10, 4.347681470820e09),
    "stress-wagon": (4, 7000, 1.627555830170e15, 1.115206675405e14, 2.056703277714e06,
                     6.480023400979e04, 1.953446304783e11, 1.380905833158e10),
}
# fmt: on


def _fingerprint(name: str) -> tuple:
    """The :data:`FINGERPRINTS` row of a scenario as it plans now."""
    plan = plan_scenario(PROBLEMS / f"{name}.toml", runs=1)
    built = [spec.build() for spec in plan.structures.values()]
    row = [len(built), sum(s.n for s in built)]
    for name_ in "KMC":
        mats = [getattr(s, name_) for s in built]
        row.append(sum(float(np.abs(A.data).sum()) for A in mats))
        row.append(sum(float(np.linalg.norm(A @ np.cos(np.arange(A.shape[0])))) for A in mats))
    return tuple(row)


@pytest.mark.parametrize("name", sorted(FINGERPRINTS))
def test_existing_scenarios_plan_identical_structures(name):
    """The new keys at their defaults: every existing scenario plans the structures it
    planned before (the rows were taken from the simulator without the keys)."""
    assert (PROBLEMS / f"{name}.toml").exists(), f"{name}.toml is gone: refresh FINGERPRINTS"
    row = _fingerprint(name)
    ref = FINGERPRINTS[name]
    assert row[:2] == ref[:2]
    np.testing.assert_allclose(row[2:], ref[2:], rtol=1e-10)


def _uses_new_keys(name: str) -> bool:
    cfg = load_scenario(PROBLEMS / f"{name}.toml")
    br_cfg, track_cfg = cfg["bridge"], cfg["track"]
    return (
        br_cfg["bearing"]["k"] is not None
        or br_cfg["soil"]["k_far"] is not None
        or (track_cfg is not None and bool(track_cfg["deck"]))
    )


@pytest.mark.parametrize("name", [n for n in _bridge_scenarios() if not _uses_new_keys(n)])
def test_defaults_resolve_to_the_old_parameters(name):
    """A scenario without the new keys gets no bearings, no deck track, uniform soil and
    structures equal to those of the parameters without them."""
    plan = plan_scenario(PROBLEMS / f"{name}.toml", runs=1)
    spec = plan.structures[(0, "healthy")]
    br = spec.bridge
    assert br.bearing is None and br.deck_track is None
    assert br.soil is None or br.soil.k_far is None
    old = BridgeParams(br.span, br.EI, br.mass, br.damping_ratio, br.element, br.soil)
    assert old == br
    s_new, s_old = spec.build(), build_structure(old, spec.deck_EI, spec.track, spec.fields)
    for which in ("M", "C", "K"):
        assert (getattr(s_new, which) != getattr(s_old, which)).nnz == 0


@pytest.mark.parametrize(
    "name", [n for n in _bridge_scenarios("fleet-") if "units" not in n and "runs" not in n]
)
def test_fleet_scenarios_plan_small(name):
    plan = plan_scenario(PROBLEMS / f"{name}.toml")
    assert [b.damage_percent for b in plan.batches] == [5.0, 10.0, 0.0]
    assert len({b.unit_id for b in plan.batches}) == 3
    assert len(plan.profiles) == 1


def test_fleet_scenarios_say_what_they_are():
    deck = plan_scenario(PROBLEMS / "fleet-deck-track.toml").structures[(0, "healthy")]
    assert deck.bridge.deck_track.ballast_k == pytest.approx(1.5 * deck.track.ballast_k)
    assert deck.bridge.deck_track.subballast_k == pytest.approx(2 * deck.track.subballast_k)
    soil = plan_scenario(PROBLEMS / "fleet-transition.toml").structures[(0, "healthy")]
    assert soil.bridge.soil == SoilParams(8.0, 3e8, 8e4, 800.0, k_far=3e7)
    bear = plan_scenario(PROBLEMS / "fleet-bearings.toml").structures[(0, "healthy")]
    assert bear.bridge.bearing == BearingParams(2e9, 1e5)
    for name, f1 in (("fleet-culvert-6m", 25.0), ("fleet-culvert-8m-noisy", 20.0)):
        br = plan_scenario(PROBLEMS / f"{name}.toml").structures[(0, "healthy")].bridge
        assert br.first_frequency_hz() == pytest.approx(f1, abs=0.1)
    noisy = load_scenario(PROBLEMS / "fleet-culvert-8m-noisy.toml")
    assert noisy["noise"]["relative_rms"] == 0.02


def test_a_fleet_of_unnamed_units_recurs():
    """``units = 2``, ``name_units = false``: every batch is one of two units (their own
    globals, each within the noise of the reference), and batch.json names none."""
    from railopt.simulate.scenarios import _batch_meta

    plan = plan_scenario(PROBLEMS / "fleet-units-unnamed.toml")
    units = {tuple(sorted(b.actual.items())) for b in plan.batches}
    assert len(units) == 2 and all(b.unit_id is None for b in plan.batches)
    assert all("unit_id" not in _batch_meta(plan, b)["vehicle"] for b in plan.batches)
    for b in plan.batches:
        dev = [b.actual[k] / plan.reference[k] - 1 for k in ("k_p", "k_s", "m_b")]
        assert max(map(abs, dev)) < 6 * load_scenario(PROBLEMS / "blind-test.toml")[
            "vehicle"]["global_noise_sd"]  # fmt: skip
    named = plan_scenario(PROBLEMS / "blind-test.toml")
    assert [b.unit_id for b in named.batches][:3] == ["unit-1", "unit-2", "unit-3"]


def test_few_runs_scenario_has_recurring_named_units():
    """``fleet-few-runs``: 5 runs a batch, each batch by one of two named units (so units
    recur across a site's baselines and damaged states), three baselines per profile."""
    plan = plan_scenario(PROBLEMS / "fleet-few-runs.toml")
    assert {len(b.runs) for b in plan.batches} == {5}
    assert len({b.unit_id for b in plan.batches}) == 2
    assert all(b.unit_id is not None for b in plan.batches)
    healthy = [b for b in plan.batches if b.damage_percent == 0.0]
    assert len(healthy) == 3 * len(plan.profiles) and len(plan.profiles) == 2


def _fleet_site(folder, seed, roster, fleet_seed=7):
    p = folder / f"site-{seed}.toml"
    p.write_text(
        f'extends = "{PROBLEMS / "blind-test.toml"}"\n[scenario]\nseed = {seed}\n'
        f"[profile]\ncount = 1\n[vehicle]\nunits = 4\nfleet_seed = {fleet_seed}\n"
        f"roster = {roster}\n"
    )
    return plan_scenario(p, runs=1)


def test_one_fleet_over_several_sites(tmp_path):
    """``fleet_seed``: the same unit has the same globals in scenarios of other seeds (one
    fleet over a network's sites); ``roster``: the unit of each batch, in batch order."""
    a = _fleet_site(tmp_path, 1, [1, 2, 3, 4, 1, 2, 3])
    b = _fleet_site(tmp_path, 2, [3, 3, 1, 4, 2, 2, 1])
    assert [x.unit_id for x in a.batches] == [f"unit-{u}" for u in (1, 2, 3, 4, 1, 2, 3)]
    by_unit = {}
    for x in a.batches + b.batches:
        by_unit.setdefault(x.unit_id, set()).add(tuple(sorted(x.actual.items())))
    assert all(len(v) == 1 for v in by_unit.values()) and len(by_unit) == 4
    # units differ from each other, and another fleet's unit 1 from this one's
    assert len({next(iter(v)) for v in by_unit.values()}) == 4
    other = _fleet_site(tmp_path, 1, [1, 2, 3, 4, 1, 2, 3], fleet_seed=8)
    assert other.batches[0].actual != a.batches[0].actual
    # the tracks are the sites' own
    assert not np.array_equal(a.profiles[0].r, b.profiles[0].r)


@pytest.mark.parametrize("units", ['"some"', "0", "true", "2.5"])
def test_bad_units_give_one_line_errors(tmp_path, units):
    p = tmp_path / "bad.toml"
    p.write_text(f'extends = "{PROBLEMS / "blind-test.toml"}"\n[vehicle]\nunits = {units}\n')
    with pytest.raises(InputError, match="vehicle.units must be") as exc:
        load_scenario(p)
    assert "\n" not in str(exc.value)


def test_deck_overrides_merge_along_extends(tmp_path):
    """``[track.deck]`` keys of a child add to its parent's; a plain ``[track]`` in the
    child keeps them."""
    child = tmp_path / "child.toml"
    child.write_text(
        f'extends = "{PROBLEMS / "fleet-deck-track.toml"}"\n'
        "[track]\npad_k = 2.0e8\n[track.deck]\nballast_mass = 600.0\n"
    )
    cfg = load_scenario(child)
    assert cfg["track"]["pad_k"] == 2.0e8
    assert cfg["track"]["deck"] == {
        "ballast_k": 360.0e6,
        "subballast_k": 260.0e6,
        "ballast_mass": 600.0,
    }
    track = plan_scenario(child).structures[(0, 0)].bridge.deck_track
    assert (track.pad_k, track.ballast_mass, track.ballast_k) == (2.0e8, 600.0, 360.0e6)


@pytest.mark.parametrize(
    "text, msg",
    [
        ("[track.deck]\nsleeper_spacing = 0.5\n", "track.deck.sleeper_spacing cannot differ"),
        ("[track.deck]\nbalast_k = 1e8\n", "unknown key 'track.deck.balast_k'"),
        ("[track.deck]\nballast_k = -1.0\n", "track.deck.ballast_k must be a positive"),
        ("[bridge.bearing]\nc = 1e5\n", "bridge.bearing.c needs bridge.bearing.k"),
        ("[bridge.bearing]\nk = 0.0\n", "bridge.bearing.k must be a positive"),
        ("[bridge.soil]\nk_far = -3e7\n", "bridge.soil.k_far must be a positive"),
        ("[vehicle]\nunits = 4\nroster = [1, 5]\n", "vehicle.roster must be"),
        ("[vehicle]\nunits = 4\nroster = []\n", "vehicle.roster must be"),
        ('[vehicle]\nunits = "per-batch"\nroster = [1]\n', "vehicle.roster must be"),
        ('[vehicle]\nunits = "one"\nfleet_seed = 3\n', "vehicle.fleet_seed must be"),
        ("[vehicle]\nunits = 3\nfleet_seed = 2.5\n", "vehicle.fleet_seed must be"),
    ],
)
def test_bad_variety_keys_give_one_line_errors(tmp_path, text, msg):
    p = tmp_path / "bad.toml"
    p.write_text(f'extends = "{PROBLEMS / "blind-test.toml"}"\n{text}')
    with pytest.raises(InputError, match=msg.replace(".", r"\.")) as exc:
        load_scenario(p)
    assert "\n" not in str(exc.value)
