"""The correction fit on deviations made exactly by the machine chain: the flank a mis-set
machine cuts, measured along the design normals at a grid of points, plus noise and wear.

The end-to-end loop (simulated instrument, run store, reconstruction) is tested in
tests/app/test_correct.py; here every seed of the 20 is cheap enough to run."""

from __future__ import annotations

import numpy as np
import pytest

from toothscan.geometry.correction import FlankData, fit_correction
from toothscan.geometry.errors import BadInput
from toothscan.geometry.flank import nominal_flank
from toothscan.geometry.variables import changed_design, default_variables
from toothscan.simulator.mis_set import machine_error
from toothscan.simulator.wear import Wear

SIDES = ("concave", "convex")
TRUTH = np.linspace(-0.9, 0.9, 15)


def grid(rows: int, cols: int) -> tuple[np.ndarray, np.ndarray]:
    f, p = np.meshgrid(np.linspace(-0.9, 0.9, cols), np.linspace(-0.9, 0.9, rows))
    return f.ravel(), p.ravel()


_FLANKS: dict[tuple[str, str, str], object] = {}


def flank(design, member, side):
    """Nominal flanks, built once per design (the pinion's takes 0.2 s)."""
    key = (design.hash, member, side)
    if key not in _FLANKS:
        _FLANKS[key] = nominal_flank(design, member, side)
    return _FLANKS[key]


def design_flanks(design, member):
    return {side: flank(design, member, side) for side in SIDES}


def motion(design, cut, member, side, face, profile):
    """Normal displacement (mm) of the flank ``cut`` makes from the design's flank."""
    points, _ = flank(design, member, side).evaluate(face, profile)
    return -flank(cut, member, side).project(points).distance


def measure(design, member, error, sides=SIDES, shape=(9, 11), noise=3e-4, seed=0,
            wear_km=0.0):
    cut, _ = changed_design(design, member, error)
    face, profile = grid(*shape)
    rng = np.random.default_rng(seed)
    wear = Wear.at_km(wear_km).evaluate(face, profile)[0]
    return [FlankData(side, face, profile,
                      motion(design, cut, member, side, face, profile) + wear
                      + rng.normal(0.0, noise, len(face)), np.zeros(len(face), bool))
            for side in sides]


def true_rms(design, member, changes, sides=SIDES) -> float:
    """Worst flank's RMS form error (mm) of the part cut with the design plus ``changes``."""
    cut, _ = changed_design(design, member, changes)
    f, p = (x.ravel() for x in np.meshgrid(TRUTH, TRUTH))
    return max(float(np.sqrt(np.mean(motion(design, cut, member, s, f, p) ** 2)))
               for s in sides)


def recut(error, corr):
    total = dict(error)
    for key, change in corr.changes().items():
        total[key] = total.get(key, 0.0) + change
    return total


def _recovery(design, member, seeds):
    rows = []
    for seed in seeds:
        error = machine_error(design, member, seed)
        assert len({name for _, name in error}) >= 3
        data = measure(design, member, error, seed=seed)
        names = default_variables(design.member(member), SIDES)
        corr = fit_correction(design, member, data, names, noise=3e-4,
                              flanks=design_flanks(design, member))
        before = true_rms(design, member, error)
        after = true_rms(design, member, recut(error, corr))
        rows.append((seed, before, after))
        assert after <= 0.1 * before and after < 0.5e-3, (seed, before, after, error)
    return rows


def test_recovery_of_the_formate_gear_over_20_seeds(hypoid):
    _recovery(hypoid, "gear", range(20))


@pytest.mark.slow
def test_recovery_of_the_generated_pinion_over_20_seeds(hypoid):
    _recovery(hypoid, "pinion", range(20))


@pytest.mark.parametrize("member", ["gear", "pinion"])
def test_no_machine_error_gives_zero_within_the_stated_uncertainty(hypoid, member):
    names = default_variables(hypoid.member(member), ["convex"])
    for seed in range(3):
        data = measure(hypoid, member, {}, sides=("convex",), seed=seed)
        corr = fit_correction(hypoid, member, data, names, noise=3e-4)
        assert corr.kept and not corr.worn
        for e in corr.kept:
            assert abs(e.correction) <= 3.0 * e.uncertainty + 1e-5, (seed, e)
        assert corr.sigma == pytest.approx(3e-4, rel=0.25)


def test_wear_is_kept_out_and_named(hypoid):
    """Severe wear (about 11 µm deep over 40 % of the flank) on top of a machine error: the
    run is found worn, and the wear does not pull the correction."""
    error = machine_error(hypoid, "gear", 3)
    names = default_variables(hypoid.gear, SIDES)
    before = true_rms(hypoid, "gear", error)
    for km, worn in ((5000, True), (0, False)):
        corr = fit_correction(hypoid, "gear", measure(hypoid, "gear", error, wear_km=km),
                              names, noise=3e-4)
        assert corr.worn == worn
        if worn:
            assert 0.25 < corr.worn_fraction < 0.6 and 8e-3 < corr.wear_depth < 14e-3
        else:
            assert corr.worn_fraction < 0.01 and corr.wear_depth == 0.0
        after = true_rms(hypoid, "gear", recut(error, corr))
        assert after <= 0.1 * before and after < 0.5e-3, (km, before, after)


def test_an_exactly_collinear_pair_is_merged(hypoid):
    """Sliding base and cutter point radius move an untilted cutter's flank the same way
    (tests/geometry/test_sensitivity.py): the second is merged into the first, and the answer
    is the first's alone."""
    error = {("concave", "sliding_base"): 0.05}
    data = measure(hypoid, "gear", error, sides=("concave",))
    pair = fit_correction(hypoid, "gear", data, ["sliding_base", "cutter_point_radius"])
    alone = fit_correction(hypoid, "gear", data, ["sliding_base"])
    merged = pair.estimates[1]
    assert not merged.kept and merged.merged_into == ["sliding_base"]
    assert "not separable from sliding_base" in merged.note
    assert pair.estimates[0].correction == alone.estimates[0].correction
    assert pair.estimates[0].correction == pytest.approx(-0.05, abs=3 * alone.kept[0].uncertainty)


def test_a_nearly_collinear_pair_is_named_and_gets_a_stable_answer(hypoid):
    """On the gear's concave flank the cradle angle and the machine centre to back have
    effects 99.999 % alike; a 7 x 9 grid at 0.3 µm cannot tell them apart. The answer is the
    cradle angle's alone, the same for every noise draw within its uncertainty, where plain
    least squares on the pair scatters a hundred times more, with opposite corrections."""
    from toothscan.geometry.sensitivity import flank_sensitivity

    error = {(s, "machine_center_to_back"): 0.05 for s in SIDES}
    names = ["cradle_angle", "machine_center_to_back"]
    ours, plain = [], []
    for seed in range(4):
        data = measure(hypoid, "gear", error, sides=("concave",), shape=(7, 9), seed=seed)
        pair = fit_correction(hypoid, "gear", data, names)
        merged = pair.estimates[1]
        assert not merged.kept and merged.merged_into == ["cradle_angle"], merged
        assert "machine_center_to_back" not in {k[1] for k in pair.changes()}
        alone = fit_correction(hypoid, "gear", data, names[:1])
        assert pair.estimates[0].correction == alone.estimates[0].correction
        ours.append(pair.estimates[0].correction)
        s = flank_sensitivity(flank(hypoid, "gear", "concave"), data[0].face,
                              data[0].profile, names)
        plain.append(-np.linalg.lstsq(s, data[0].d, rcond=None)[0])
        before = true_rms(hypoid, "gear", error, ("concave",))
        assert true_rms(hypoid, "gear", recut(error, pair), ("concave",)) < 0.1 * before
    plain = np.array(plain)
    assert np.std(ours) < 3 * alone.kept[0].uncertainty
    assert np.std(plain[:, 0]) > 100 * np.std(ours)
    assert np.all(np.sign(plain[:, 0] - np.mean(ours)) != np.sign(plain[:, 1]))


def test_shared_settings_stay_shared_unless_freed(hypoid):
    data = measure(hypoid, "gear", {(s, "radial_setting"): 0.03 for s in SIDES})
    corr = fit_correction(hypoid, "gear", data, ["radial_setting", "blade_angle"])
    labels = [e.unknown.label for e in corr.estimates]
    assert labels == ["radial_setting", "concave.blade_angle", "convex.blade_angle"]
    changes = corr.changes()
    assert changes["concave", "radial_setting"] == changes["convex", "radial_setting"]
    free = fit_correction(hypoid, "gear", data, ["radial_setting"], free=["radial_setting"])
    assert [e.unknown.label for e in free.estimates] == ["concave.radial_setting",
                                                         "convex.radial_setting"]
    one = fit_correction(hypoid, "gear", data[:1], ["radial_setting"])
    assert one.estimates[0].unknown.sides == SIDES  # measured on one flank, changed on both
    with pytest.raises(BadInput, match="--free tilt: not among the variables asked"):
        fit_correction(hypoid, "gear", data, ["radial_setting"], free=["tilt"])


def test_variables_without_effect_and_too_few_points(hypoid):
    data = measure(hypoid, "gear", {}, sides=("concave",))
    corr = fit_correction(hypoid, "gear", data, ["radial_setting", "swivel"])
    assert corr.estimates[1].note == "no effect on the measured flank"
    few = [FlankData("concave", f[:10], p[:10], d[:10], w[:10])
           for f, p, d, w in [(data[0].face, data[0].profile, data[0].d, data[0].worn)]]
    with pytest.raises(BadInput, match="10 measured points for 8 unknowns"):
        fit_correction(hypoid, "gear", few, default_variables(hypoid.gear, ["concave"]))
    with pytest.raises(BadInput, match="has a measurable effect.*swivel: no effect"):
        fit_correction(hypoid, "gear", data, ["swivel"])
