"""Correctable settings and design files with changed settings."""

from __future__ import annotations

import copy
import math
import tomllib

import pytest

from toothscan.geometry.design import parse_design
from toothscan.geometry.errors import BadInput
from toothscan.geometry.variables import (
    changed_design,
    check_variables,
    default_variables,
    shared,
    value,
    variable,
)


def _diff(a: dict, b: dict, where: str = "") -> set[str]:
    """Keys (dotted) whose values differ between two nested tables."""
    out = set()
    for key in set(a) | set(b):
        va, vb = a.get(key), b.get(key)
        if isinstance(va, dict) and isinstance(vb, dict):
            out |= _diff(va, vb, f"{where}{key}.")
        elif va != vb:
            out.add(f"{where}{key}")
    return out


def test_only_the_changed_settings_differ_and_the_header_is_a_comment(hypoid):
    changes = {("concave", "radial_setting"): 0.0123, ("convex", "radial_setting"): 0.0123,
               ("concave", "blade_angle"): -0.01, ("convex", "tilt"): 0.02}
    new, text = changed_design(hypoid, "gear", changes, header="from run X\nsecond line")
    assert text.startswith("# from run X\n# second line\n")
    data = tomllib.loads(text)
    assert _diff(hypoid.raw, data) == {"gear.concave.radial_setting_mm",
                                       "gear.convex.radial_setting_mm",
                                       "gear.concave.blade_angle_deg", "gear.convex.tilt_deg"}
    assert parse_design(data).hash == new.hash != hypoid.hash
    old, cc = hypoid.gear.concave, new.gear.concave
    assert cc.radial_setting == pytest.approx(old.radial_setting + 0.0123, abs=1e-12)
    assert cc.blade_angle == pytest.approx(old.blade_angle - math.radians(0.01), abs=1e-14)
    assert new.gear.convex.tilt == pytest.approx(math.radians(0.02), abs=1e-14)
    assert new.pinion == hypoid.pinion


def test_the_ratio_of_roll_keeps_the_direction_the_file_names(hypoid):
    raw = copy.deepcopy(hypoid.raw)
    for side in ("concave", "convex"):
        table = raw["pinion"][side]
        table["ratio_of_roll_work_per_cradle"] = 1.0 / table.pop("ratio_of_roll_cradle_per_work")
    design = parse_design(raw, "work-per-cradle.toml")
    before = design.pinion.concave.ratio_of_roll
    new, text = changed_design(design, "pinion", {("concave", "ratio_of_roll"): 2e-5})
    table = tomllib.loads(text)["pinion"]["concave"]
    assert "ratio_of_roll_cradle_per_work" not in table
    assert 1.0 / table["ratio_of_roll_work_per_cradle"] == pytest.approx(before + 2e-5, rel=1e-10)
    assert new.pinion.concave.ratio_of_roll == pytest.approx(before + 2e-5, rel=1e-10)
    assert value(new.pinion.concave, "ratio_of_roll") == pytest.approx(before + 2e-5, rel=1e-10)


def test_variable_names_and_defaults(hypoid):
    gear, pinion = hypoid.gear, hypoid.pinion
    assert "ratio_of_roll" not in default_variables(gear, ["concave"])
    assert "ratio_of_roll" in default_variables(pinion, ["concave", "convex"])
    assert "tilt" not in default_variables(gear, ["convex"])  # the example is untilted
    tilted, _ = changed_design(hypoid, "gear", {("convex", "tilt"): 0.5})
    assert {"tilt", "swivel"} <= set(default_variables(tilted.gear, ["convex"]))
    assert shared(gear, "radial_setting") and not shared(gear, "blade_angle")
    assert check_variables(["cradle_angle", "blade_angle", "cradle_angle"], gear) == [
        "cradle_angle", "blade_angle"]
    assert variable("blade_angle").unit == "deg"


def test_bad_variables_are_refused_with_the_known_names(hypoid):
    with pytest.raises(BadInput, match="variable 'radial': unknown .*radial_setting"):
        check_variables(["radial"], hypoid.gear)
    with pytest.raises(BadInput, match="formate member has no roll"):
        check_variables(["ratio_of_roll"], hypoid.gear)
    with pytest.raises(BadInput, match="none given"):
        check_variables([], hypoid.gear)
