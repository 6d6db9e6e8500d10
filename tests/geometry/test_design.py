"""Design files: validation messages, first-order settings, writing and reading back."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import pytest

from toothscan.geometry.derive import cradle_angle, derive_design, radial_setting
from toothscan.geometry.design import load_design, parse_design, read_toml, to_toml
from toothscan.geometry.errors import BadInput
from toothscan.geometry.flank import nominal_flank

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
HYPOID = EXAMPLES / "hypoid-6x37.toml"


def _raw() -> dict:
    return read_toml(HYPOID)


def _write(tmp_path: Path, raw: dict) -> Path:
    path = tmp_path / "design.toml"
    path.write_text(to_toml(raw))
    return path


def test_settings_from_blank_data_reproduce_published_values() -> None:
    """38/51 spiral bevel gear (NOTES.md): ratio of roll 0.8025, S_r about 95.6, q about 54.7."""
    design = parse_design(derive_design(read_toml(EXAMPLES / "spiral-bevel-38x51.blank.toml")))
    s = design.gear.concave
    assert round(s.ratio_of_roll, 4) == 0.8025
    assert round(s.radial_setting, 1) == 95.6
    assert round(math.degrees(s.cradle_angle), 1) == 54.7
    assert math.isclose(s.machine_root_angle, design.gear.blank.root_angle)
    assert radial_setting(109.84, 95.25, math.radians(35)) == pytest.approx(95.58, abs=0.01)
    assert math.degrees(cradle_angle(109.84, 95.25, math.radians(35))) == pytest.approx(
        54.72, abs=0.01)


def test_derived_design_round_trips_through_toml(tmp_path: Path) -> None:
    raw = derive_design(read_toml(EXAMPLES / "hypoid-6x37.blank.toml"))
    path = _write(tmp_path, raw)
    again = load_design(path)
    first = parse_design(raw)
    assert again.gear == first.gear and again.pinion == first.pinion
    assert again.hash == first.hash


def test_shipped_examples_match_their_blank_files() -> None:
    for name in ("hypoid-6x37", "spiral-bevel-38x51"):
        derived = parse_design(derive_design(read_toml(EXAMPLES / f"{name}.blank.toml")))
        shipped = load_design(EXAMPLES / f"{name}.toml")
        assert derived.gear == shipped.gear and derived.pinion == shipped.pinion


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda r: r["gear"].pop("face_width_mm"), "missing key gear.face_width_mm"),
        (lambda r: r["gear"].__setitem__("face_width_mm", float("nan")),
         "gear.face_width_mm = nan: expected a finite number"),
        (lambda r: r["gear"].__setitem__("face_width_mm", -40.0),
         "gear.face_width_mm = -40.0: expected a number between 0 and 10000"),
        (lambda r: r["gear"].__setitem__("root_angle_deg", 79.0),
         "inconsistent cone angles of the gear"),
        (lambda r: r["gear"].__setitem__("teeth", 0),
         "gear.teeth = 0: expected an integer 1..1000"),
        (lambda r: r["gear"].__setitem__("hand", "up"), "gear.hand = 'up'"),
        (lambda r: r["pinion"].__setitem__("hand", "right"), "pinion.hand = 'right'"),
        (lambda r: r["gear"]["convex"].__setitem__("blade_angle_deg", "steep"),
         "gear.convex.blade_angle_deg = 'steep': expected a number"),
        (lambda r: r.pop("pair"), "missing table [pair]"),
        (lambda r: r["pinion"]["concave"].pop("ratio_of_roll_cradle_per_work"),
         "missing key pinion.concave.ratio_of_roll_cradle_per_work"),
        (lambda r: r["gear"].__setitem__("outer_pitch_diameter_mm", 200.0),
         "gear.outer_pitch_diameter_mm = 200.0"),
        (lambda r: r["gear"]["convex"].__setitem__("radial_seting_mm", 1.0),
         "gear.convex.radial_seting_mm: unknown key"),
    ],
)
def test_validation_names_key_value_and_expectation(edit, message: str) -> None:
    raw = _raw()
    edit(raw)
    with pytest.raises(BadInput) as err:
        parse_design(raw, "d.toml")
    text = str(err.value)
    assert message in text and "\n" not in text and text.startswith("d.toml")


def test_spiral_bevel_pitch_angles_must_add_up_to_the_shaft_angle() -> None:
    raw = read_toml(EXAMPLES / "spiral-bevel-38x51.toml")
    raw["pinion"]["pitch_angle_deg"] = 37.0
    raw["pinion"]["face_angle_deg"] = 39.0
    with pytest.raises(BadInput, match="expected the shaft angle 90.0000 deg"):
        parse_design(raw, "s.toml")


def test_settings_with_which_the_cutter_never_reaches_the_blank() -> None:
    raw = _raw()
    raw["gear"]["convex"]["radial_setting_mm"] = 900.0
    design = parse_design(raw, "d.toml")
    with pytest.raises(BadInput, match=r"gear\.convex: with these settings the cutter never"):
        nominal_flank(design, "gear", "convex")


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "toothscan.cli", *args], capture_output=True,
                          text=True, timeout=60)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda r: r["gear"].pop("root_angle_deg"), "missing key gear.root_angle_deg"),
        (lambda r: r["gear"].__setitem__("face_width_mm", float("nan")), "expected a finite"),
        (lambda r: r["gear"].__setitem__("face_width_mm", -1.0),
         "expected a number between 0 and 10000"),
        (lambda r: r["gear"].__setitem__("face_angle_deg", 70.0), "inconsistent cone angles"),
        (lambda r: r["gear"]["convex"].__setitem__("radial_setting_mm", 900.0),
         "never reaches the blank"),
    ],
)
def test_plan_command_reports_bad_designs_in_one_line(tmp_path: Path, edit, message: str) -> None:
    raw = _raw()
    edit(raw)
    path = _write(tmp_path, raw)
    out = _cli("plan", str(path), "--flank", "convex", "-o", str(tmp_path / "p.json"))
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0] and "Traceback" not in out.stderr
    assert not (tmp_path / "p.json").exists()


def test_unreadable_design_files(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[gear\nteeth = 3")
    for path, message in ((bad, "not valid TOML"), (tmp_path / "none.toml", "no such file")):
        out = _cli("plan", str(path), "-o", str(tmp_path / "p.json"))
        assert out.returncode == 2 and message in out.stderr and "Traceback" not in out.stderr


def test_design_derive_command_writes_a_complete_design(tmp_path: Path) -> None:
    out = tmp_path / "d.toml"
    res = _cli("design", "derive", str(EXAMPLES / "hypoid-6x37.blank.toml"), "-o", str(out))
    assert res.returncode == 0, res.stderr
    design = load_design(out)
    assert design.gear.convex is not None and design.pinion.concave is not None
    assert "Assumed" in out.read_text()
