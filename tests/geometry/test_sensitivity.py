"""The settings <-> flank sensitivity: analytic columns against finite differences through
regenerated flanks, and the identities the machine chain implies."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from toothscan.geometry.flank import nominal_flank
from toothscan.geometry.sensitivity import check_sensitivity, flank_sensitivity
from toothscan.geometry.variables import VARIABLES, changed_design

ALL = [v.name for v in VARIABLES]
FORMATE = [n for n in ALL if n != "ratio_of_roll"]
rng = np.random.default_rng(5)
FACE, PROFILE = rng.uniform(-0.9, 0.9, 12), rng.uniform(-0.9, 0.9, 12)


def tilted(design, member):
    """The design with a tilted, swivelled cutter and work offsets on both flanks."""
    moves = {"tilt": 0.3, "swivel": 30.0, "machine_center_to_back": 0.3, "sliding_base": -0.5,
             "blank_offset": -0.2}
    return changed_design(design, member, {(s, k): v for k, v in moves.items()
                                           for s in ("concave", "convex")})[0]


def _assert_agree(flank, names, tol=1e-6):
    check = check_sensitivity(flank, FACE, PROFILE, names)
    largest = np.max(np.abs(check.analytic))
    assert largest > 0
    # the goal is 1 % of the largest column; the analytic chain is exact to round-off
    assert max(check.error.values()) < tol, check.error
    return check


@pytest.mark.parametrize("side", ["concave", "convex"])
def test_formate_gear_columns_equal_regenerated_flanks(hypoid, side):
    check = _assert_agree(nominal_flank(hypoid, "gear", side), FORMATE)
    swivel = FORMATE.index("swivel")
    assert np.all(check.analytic[:, swivel] == 0.0)  # no tilt: the swivel does nothing


@pytest.mark.parametrize("side", ["concave", "convex"])
def test_tilted_formate_gear_columns_equal_regenerated_flanks(hypoid, side):
    check = _assert_agree(nominal_flank(tilted(hypoid, "gear"), "gear", side), FORMATE)
    assert np.max(np.abs(check.analytic[:, FORMATE.index("swivel")])) > 1e-4


@pytest.mark.slow
def test_generated_pinion_columns_equal_regenerated_flanks(hypoid):
    """The generated, left-hand pinion: every setting including the ratio of roll, untilted
    on one flank and tilted on the other."""
    _assert_agree(nominal_flank(hypoid, "pinion", "concave"), ALL)
    _assert_agree(nominal_flank(tilted(hypoid, "pinion"), "pinion", "convex"), ALL)


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.floats(-1.0, 1.0), min_size=7, max_size=7), st.sampled_from(["concave",
                                                                                 "convex"]))
def test_any_gear_settings_agree_with_finite_differences(hypoid, moves, side):
    """Random settings (cutter position, root angle, work offsets, tilt, swivel, blade)."""
    names = ["radial_setting", "cradle_angle", "machine_root_angle", "blank_offset", "tilt",
             "swivel", "blade_angle"]
    scale = [2.0, 1.0, 0.5, 2.0, 0.4, 90.0, 1.0]
    changes = {(side, n): m * s for n, m, s in zip(names, moves, scale, strict=True)}
    design, _ = changed_design(hypoid, "gear", changes)
    _assert_agree(nominal_flank(design, "gear", side), FORMATE)


def test_column_identities(hypoid):
    """Blade angle: the blade turns about its tip (-s); point radius: -cos(alpha) outside,
    +cos(alpha) inside; an untilted cutter: the sliding base acts exactly like the point
    radius (the pair the correction cannot separate)."""
    for side, sign in (("concave", -1.0), ("convex", 1.0)):
        flank = nominal_flank(hypoid, "gear", side)
        params = flank.parameters(FACE, PROFILE)
        s = flank.machine.surface(params[:, 0], params[:, 1])[2]
        cols = flank_sensitivity(flank, FACE, PROFILE, ["blade_angle", "cutter_point_radius",
                                                         "sliding_base"])
        alpha = flank.machine.settings.blade_angle
        np.testing.assert_allclose(cols[:, 0], -s * np.pi / 180.0, rtol=1e-12)
        np.testing.assert_allclose(cols[:, 1], sign * np.cos(alpha), rtol=1e-12)
        np.testing.assert_allclose(cols[:, 2] / cols[:, 1], sign * np.tan(alpha), rtol=1e-9)


def test_cutter_point_radius_removes_material_from_the_concave_flank(hypoid):
    """A larger outside-blade radius cuts deeper into the concave flank: the regenerated
    flank lies inside the material (the flank moves against its normal)."""
    flank = nominal_flank(hypoid, "gear", "concave")
    col = flank_sensitivity(flank, FACE, PROFILE, ["cutter_point_radius"])[:, 0]
    assert np.all(col < 0)
