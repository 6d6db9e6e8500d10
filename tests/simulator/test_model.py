"""Deviation model, scenarios and the true flank (form error, wear, pits, ground truth)."""

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from sim_standin import standin_gear

from toothscan.geometry.errors import BadInput
from toothscan.simulator.scenarios import SCENARIOS, Scenario, get_scenario
from toothscan.simulator.truth import GroundTruth, TrueFlank
from toothscan.simulator.wear import WEAR_THRESHOLD, Deviation, FormError, Pits, Wear

GRID = np.meshgrid(np.linspace(-1, 1, 201), np.linspace(-1, 1, 201), indexing="ij")
SCAN = np.meshgrid(np.linspace(-1, 1, 17), np.linspace(-1, 1, 31), indexing="ij")


def area_peak(dev):
    f, p = GRID
    return dev.label(f, p).mean(), -dev.depth(f, p).min()


def full_deviation():
    return Deviation(
        form=FormError(2e-3, -1e-3, 1.5e-3, 2.5e-3, 1e-3),
        wear=Wear.at_km(3000, centre=0.03, slope=0.3),
        pits=Pits(face=(0.1, -0.3), profile=(-0.3, -0.5), depth=(0.012, 0.018)),
    )


@settings(max_examples=60, deadline=None)
@given(st.floats(-1.2, 1.2), st.floats(-1.2, 1.2))
@example(-0.5, -0.5)  # on a pit rim
def test_partials_match_central_differences(f, p):
    dev = full_deviation()
    _, df, dp = dev.evaluate(f, p)
    h = 1e-8  # small: the pit rims are C1 only, so differences across them err by ~h
    fd_f = (dev.evaluate(f + h, p)[0] - dev.evaluate(f - h, p)[0]) / (2 * h)
    fd_p = (dev.evaluate(f, p + h)[0] - dev.evaluate(f, p - h)[0]) / (2 * h)
    assert df == pytest.approx(fd_f, abs=1e-7)
    assert dp == pytest.approx(fd_p, abs=1e-7)


def test_form_terms_are_the_named_polynomials():
    f, p = GRID
    assert np.allclose(FormError(pressure=1.0).evaluate(f, p)[0], p)
    assert np.allclose(FormError(spiral=1.0).evaluate(f, p)[0], f)
    assert np.allclose(FormError(twist=1.0).evaluate(f, p)[0], f * p)
    crown = FormError(profile_crowning=1.0).evaluate(f, p)[0]
    assert crown[100, 100] == pytest.approx(1 / 3) and crown[100, 0] == pytest.approx(-2 / 3)
    assert abs(crown.mean()) < 1e-2
    lengthwise = FormError(lengthwise_crowning=1.0).evaluate(f, p)[0]
    assert np.allclose(lengthwise, 1 / 3 - f * f)


def test_wear_removes_material_only_and_grows_with_km():
    f, p = GRID
    depths = [Wear.at_km(km).evaluate(f, p)[0] for km in (0, 1000, 2000, 5000)]
    assert np.all(depths[0] == 0)
    for d in depths[1:]:
        assert d.max() <= 0
    for shallow, deep in zip(depths[1:], depths[2:], strict=False):
        assert np.all(deep <= shallow)
        assert deep.min() < 1.5 * shallow.min()


def test_wear_lies_along_the_contact_band():
    wear = Wear.at_km(2000, centre=0.0, slope=0.35)
    f = np.linspace(-0.5, 0.5, 11)
    on_band = wear.evaluate(f, 0.35 * f)[0]
    off_band = wear.evaluate(f, 0.35 * f + 0.9)[0]
    assert np.all(on_band < -2e-3)
    assert np.all(np.abs(off_band) < 0.1 * np.abs(on_band))


def test_wear_grows_with_sliding_away_from_pitch_line():
    wide = Wear(depth=5e-3, width=50.0, slope=0.0, face_half_length=50.0, rolling=0.7)
    d = wide.evaluate(0.0, np.array([0.0, 0.4, 0.8]))[0]
    assert d[0] > d[1] > d[2]
    assert d[2] / d[0] == pytest.approx((0.7 + 0.3 * 0.64) / 0.7, rel=1e-3)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_scenarios_have_the_documented_depths_and_areas(seed):
    stats = {name: [area_peak(s.deviation(seed, side)) for side in ("concave", "convex")]
             for name, s in SCENARIOS.items()}
    for side in range(2):
        new, mild, severe, pitted = (stats[n][side] for n in ("new", "mild", "severe", "pitted"))
        assert new == (0.0, 0.0)
        assert 0.33 < mild[0] < 0.40 and 4e-3 < mild[1] < 8e-3
        assert 0.37 < severe[0] < 0.44 and 9e-3 < severe[1] < 14e-3
        assert severe[0] > mild[0] and severe[1] > mild[1]
        assert pitted[1] >= 10e-3 and pitted[0] > 0.35


def test_pits_are_sharp_local_and_resolved_by_a_17_by_31_scan():
    dev = SCENARIOS["pitted"].deviation(7, "concave")
    pits = dev.pits
    assert len(pits.face) == 5
    f, p = SCAN
    crater = pits.evaluate(f, p)[0]
    for fc, pc, depth in zip(pits.face, pits.profile, pits.depth, strict=True):
        assert -dev.pits.evaluate(fc, pc)[0] == pytest.approx(depth)
        near = (np.abs(f - fc) < pits.radius_face) & (np.abs(p - pc) < pits.radius_profile)
        assert (crater[near] < -WEAR_THRESHOLD).sum() >= 4
        single = Pits(face=(fc,), profile=(pc,), depth=(depth,))
        assert single.evaluate(fc + 1.01 * pits.radius_face, pc)[0] == 0.0
        assert single.evaluate(fc, pc - 1.01 * pits.radius_profile)[0] == 0.0
    ef = np.subtract.outer(pits.face, pits.face) / (2 * pits.radius_face)
    ep = np.subtract.outer(pits.profile, pits.profile) / (2 * pits.radius_profile)
    assert np.all((ef**2 + ep**2)[~np.eye(5, dtype=bool)] > 1.0)


def test_wear_is_smooth_on_the_scan_grid():
    f, p = SCAN
    for name in ("mild", "severe"):
        d = SCENARIOS[name].deviation(0, "convex").depth(f, p)
        peak = -d.min()
        assert np.abs(np.diff(d, axis=0)).max() < 0.6 * peak
        assert np.abs(np.diff(d, axis=1)).max() < 0.4 * peak
        assert d.reshape(-1).tolist().count(d.min()) == 1


def test_label_is_depth_below_threshold():
    dev = SCENARIOS["severe"].deviation(0, "concave")
    f, p = GRID
    assert np.array_equal(dev.label(f, p), dev.depth(f, p) < -1e-3)
    assert dev.label(f, p).any() and not dev.label(f, p).all()


def test_scenarios_are_seeded():
    a = SCENARIOS["pitted"].deviation(3, "convex")
    assert a == SCENARIOS["pitted"].deviation(3, "convex")
    assert a != SCENARIOS["pitted"].deviation(4, "convex")
    assert a != SCENARIOS["pitted"].deviation(3, "concave")


def test_scenario_lookup():
    assert get_scenario("mild").km == 2000
    custom = Scenario("long", 8000)
    assert get_scenario(custom) is custom
    with pytest.raises(BadInput, match="'worn'"):
        get_scenario("worn")
    with pytest.raises(BadInput):
        SCENARIOS["new"].deviation(0, "left")


@pytest.mark.parametrize("side", ["concave", "convex"])
def test_true_flank_normal_is_the_unit_normal_of_the_displaced_surface(side):
    nominal = standin_gear()[side]
    true = TrueFlank(nominal, SCENARIOS["pitted"].deviation(2, side))
    f, p = (x.ravel() for x in SCAN)
    S, n, Sf, Sp = true.evaluate(f, p)
    h = 1e-6
    fd_f = (true.point(f + h, p) - true.point(f - h, p)) / (2 * h)
    fd_p = (true.point(f, p + h) - true.point(f, p - h)) / (2 * h)
    assert np.allclose(Sf, fd_f, atol=1e-7) and np.allclose(Sp, fd_p, atol=1e-7)
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-14)
    assert np.abs(np.einsum("ij,ij->i", n, fd_f)).max() < 1e-7
    assert np.abs(np.einsum("ij,ij->i", n, fd_p)).max() < 1e-7
    P, N = nominal.evaluate(f, p)
    assert np.all(np.einsum("ij,ij->i", n, N) > 0.99)
    d = true.deviation.evaluate(f, p)[0]
    assert np.allclose(S, P + d[:, None] * N, atol=1e-13)


def test_ground_truth_rotates_teeth_and_reports_depth_and_labels():
    flanks = standin_gear()
    dev = SCENARIOS["severe"].deviation(0, "convex")
    truth = GroundTruth({s: TrueFlank(flanks[s], dev) for s in flanks}, teeth=37)
    q0 = truth.point(0.2, -0.3, side="convex")
    q5 = truth.point(0.2, -0.3, side="convex", tooth=5)
    angle = np.arctan2(q5[1], q5[0]) - np.arctan2(q0[1], q0[0])
    assert angle == pytest.approx(2 * np.pi * 5 / 37)
    assert np.hypot(*q5[:2]) == pytest.approx(np.hypot(*q0[:2]))
    assert truth.depth(0.2, -0.3, side="convex") == dev.depth(0.2, -0.3)
    assert truth.label(0.0, 0.0, side="convex") == (dev.depth(0.0, 0.0) < -1e-3)
    assert truth.deviation(0.5, 0.5, side="convex") == dev.evaluate(0.5, 0.5)[0]
