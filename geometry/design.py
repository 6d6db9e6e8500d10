"""Design files (TOML) for a hypoid or spiral bevel gear pair: load, validate, write.

Lengths in the file are mm and angles degrees (the key names say so); inside the code they
are mm and radians. Every validation error names the key, the value and what was expected.
The format is documented in ``docs/design-format.md``.
"""

from __future__ import annotations

import hashlib
import json
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from toothscan.geometry.errors import BadInput
from toothscan.geometry.files import MAX_DESIGN_BYTES, read_input
from toothscan.geometry.limits import MAX_TEETH

MEMBERS = ("gear", "pinion")
SIDES = ("concave", "convex")
HANDS = ("right", "left")
METHODS = ("formate", "generated")
MAX_MM = 10000.0
"""Lengths of a design are below 10 m in size."""
SHAFT_ANGLE_DEG = (10.0, 170.0)
"""Shaft angles a hypoid or bevel pair may have, degrees (open interval)."""


@dataclass(frozen=True)
class Blank:
    """Blank data of one member (mm, radians)."""

    teeth: int
    hand: str
    outer_pitch_diameter: float
    face_width: float
    pitch_angle: float
    face_angle: float
    root_angle: float
    pitch_apex: float  # pitch apex beyond crossing point, along the member axis
    face_apex: float
    root_apex: float
    outer_cone_distance: float
    mean_spiral_angle: float
    method: str

    @property
    def inner_cone_distance(self) -> float:
        return self.outer_cone_distance - self.face_width

    @property
    def mean_cone_distance(self) -> float:
        return self.outer_cone_distance - 0.5 * self.face_width

    @property
    def hand_sign(self) -> float:
        """+1 for right hand, -1 for left hand (mirror about the member's xz-plane)."""
        return 1.0 if self.hand == "right" else -1.0


@dataclass(frozen=True)
class Settings:
    """Head-cutter data and basic machine settings of one flank (mm, radians).

    ``ratio_of_roll`` is cradle angle per work angle (dphi_cradle / dpsi_work); it is unused
    for a Formate member.
    """

    cutter_point_radius: float
    blade_angle: float
    radial_setting: float
    cradle_angle: float
    machine_root_angle: float
    tilt: float = 0.0
    swivel: float = 0.0
    machine_center_to_back: float = 0.0
    sliding_base: float = 0.0
    blank_offset: float = 0.0
    ratio_of_roll: float = 0.0
    blade_length: float = 0.0  # 0: as long as the tooth needs


@dataclass(frozen=True)
class Member:
    blank: Blank
    concave: Settings | None
    convex: Settings | None

    def settings(self, side: str) -> Settings:
        s = getattr(self, side)
        if s is None:
            raise BadInput(f"no machine settings for the {side} flank")
        return s


@dataclass(frozen=True)
class Cutter:
    """Head-cutter choice for deriving settings: mean radius, point width, blade angles."""

    mean_radius: float
    point_width: float
    concave_blade_angle: float
    convex_blade_angle: float


@dataclass(frozen=True)
class Design:
    name: str
    shaft_angle: float
    offset: float
    gear: Member
    pinion: Member
    raw: dict[str, Any]
    source: str = "design"

    def member(self, name: str) -> Member:
        if name not in MEMBERS:
            raise BadInput(f"member {name!r}: expected 'gear' or 'pinion'")
        return getattr(self, name)

    @property
    def hash(self) -> str:
        """sha256 of the canonical design data (independent of file formatting)."""
        text = json.dumps(self.raw, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()


# --- key tables: file key, field, kind, constraint --------------------------------------

_BLANK_KEYS: list[tuple[str, str, str, tuple[float, float] | None]] = [
    ("face_width_mm", "face_width", "mm", (0.0, MAX_MM)),
    ("pitch_angle_deg", "pitch_angle", "deg", (0.0, 180.0)),
    ("face_angle_deg", "face_angle", "deg", (0.0, 180.0)),
    ("root_angle_deg", "root_angle", "deg", (-90.0, 180.0)),
    ("pitch_apex_beyond_crossing_mm", "pitch_apex", "mm", (-MAX_MM, MAX_MM)),
    ("face_apex_beyond_crossing_mm", "face_apex", "mm", (-MAX_MM, MAX_MM)),
    ("root_apex_beyond_crossing_mm", "root_apex", "mm", (-MAX_MM, MAX_MM)),
    ("outer_cone_distance_mm", "outer_cone_distance", "mm", (0.0, MAX_MM)),
    ("mean_spiral_angle_deg", "mean_spiral_angle", "deg", (0.0, 70.0)),
]

_SETTINGS_KEYS: list[tuple[str, str, str, tuple[float, float] | None, bool]] = [
    ("cutter_point_radius_mm", "cutter_point_radius", "mm", (0.0, MAX_MM), True),
    ("blade_angle_deg", "blade_angle", "deg", (0.0, 60.0), True),
    ("radial_setting_mm", "radial_setting", "mm", (0.0, MAX_MM), True),
    ("cradle_angle_deg", "cradle_angle", "deg", (-360.0, 360.0), True),
    ("machine_root_angle_deg", "machine_root_angle", "deg", (-90.0, 90.0), True),
    ("tilt_deg", "tilt", "deg", (-45.0, 45.0), False),
    ("swivel_deg", "swivel", "deg", (-360.0, 360.0), False),
    ("machine_center_to_back_mm", "machine_center_to_back", "mm", (-MAX_MM, MAX_MM), False),
    ("sliding_base_mm", "sliding_base", "mm", (-MAX_MM, MAX_MM), False),
    ("blank_offset_mm", "blank_offset", "mm", (-MAX_MM, MAX_MM), False),
    ("blade_length_mm", "blade_length", "mm", (0.0, MAX_MM), False),
]

_ROLL_KEYS = ("ratio_of_roll_cradle_per_work", "ratio_of_roll_work_per_cradle")


def _finite(value: float) -> bool:
    try:
        return math.isfinite(value)
    except OverflowError:  # an int too large for a float
        return False


class _Reader:
    """Typed look-ups into the raw TOML with error messages naming the key."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, key: str, value: Any, expected: str) -> BadInput:
        text = repr(value)
        text = text if len(text) <= 60 else text[:57] + "..."
        return BadInput(f"{self.source}: {key} = {text}: expected {expected}")

    def table(self, data: dict[str, Any], key: str, prefix: str = "") -> dict[str, Any]:
        full = f"{prefix}{key}"
        if key not in data:
            raise BadInput(f"{self.source}: missing table [{full}]")
        value = data[key]
        if not isinstance(value, dict):
            raise self.fail(full, value, "a table")
        return value

    def number(
        self,
        data: dict[str, Any],
        key: str,
        prefix: str,
        bounds: tuple[float, float] | None = None,
        default: float | None = None,
    ) -> float:
        full = f"{prefix}{key}"
        if key not in data:
            if default is not None:
                return default
            raise BadInput(f"{self.source}: missing key {full}")
        value = data[key]
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.fail(full, value, "a number")
        if not _finite(value):
            raise self.fail(full, value, "a finite number")
        if bounds is not None:
            lo, hi = bounds
            if not lo < value < hi:
                if hi == math.inf:
                    raise self.fail(full, value, f"a number > {lo:g}")
                raise self.fail(full, value, f"a number between {lo:g} and {hi:g}")
        return float(value)

    def integer(self, data: dict[str, Any], key: str, prefix: str, lo: int, hi: int) -> int:
        full = f"{prefix}{key}"
        if key not in data:
            raise BadInput(f"{self.source}: missing key {full}")
        value = data[key]
        if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
            raise self.fail(full, value, f"an integer {lo}..{hi}")
        return value

    def choice(self, data: dict[str, Any], key: str, prefix: str, options: tuple[str, ...]) -> str:
        full = f"{prefix}{key}"
        if key not in data:
            raise BadInput(f"{self.source}: missing key {full}")
        value = data[key]
        if value not in options:
            raise self.fail(full, value, "one of " + ", ".join(repr(o) for o in options))
        return value


def _parse_blank(r: _Reader, data: dict[str, Any], name: str) -> Blank:
    p = f"{name}."
    teeth = r.integer(data, "teeth", p, 1, MAX_TEETH)
    hand = r.choice(data, "hand", p, HANDS)
    method = r.choice(data, "method", p, METHODS)
    values: dict[str, float] = {}
    for key, attr, kind, bounds in _BLANK_KEYS:
        v = r.number(data, key, p, bounds)
        values[attr] = math.radians(v) if kind == "deg" else v
    if "outer_pitch_diameter_mm" in data:
        diameter = r.number(data, "outer_pitch_diameter_mm", p, (0.0, 2 * MAX_MM))
    elif "module_mm" in data:
        diameter = r.number(data, "module_mm", p, (0.0, MAX_MM)) * teeth
    else:
        raise BadInput(f"{r.source}: missing key {p}outer_pitch_diameter_mm (or {p}module_mm)")
    blank = Blank(teeth=teeth, hand=hand, outer_pitch_diameter=diameter, method=method, **values)
    _check_blank(r, blank, name)
    return blank


def _check_blank(r: _Reader, b: Blank, name: str) -> None:
    p = f"{name}."
    deg = math.degrees
    if not b.root_angle < b.pitch_angle < b.face_angle:
        raise BadInput(
            f"{r.source}: inconsistent cone angles of the {name}: root {deg(b.root_angle):.4f}, "
            f"pitch {deg(b.pitch_angle):.4f}, face {deg(b.face_angle):.4f} deg: expected "
            "root < pitch < face"
        )
    if b.face_width >= b.outer_cone_distance:
        raise r.fail(
            f"{p}face_width_mm", b.face_width,
            f"less than the outer cone distance {b.outer_cone_distance:g} mm",
        )
    radius = b.outer_cone_distance * math.sin(b.pitch_angle)
    if abs(radius - 0.5 * b.outer_pitch_diameter) > 0.01 * radius:
        raise r.fail(
            f"{p}outer_pitch_diameter_mm", b.outer_pitch_diameter,
            f"about 2 * outer cone distance * sin(pitch angle) = {2 * radius:.2f} mm (within 1 %)",
        )


def _parse_settings(r: _Reader, data: dict[str, Any], prefix: str, method: str) -> Settings:
    values: dict[str, float] = {}
    for key, attr, kind, bounds, required in _SETTINGS_KEYS:
        v = r.number(data, key, prefix, bounds, default=None if required else 0.0)
        values[attr] = math.radians(v) if kind == "deg" else v
    given = [k for k in _ROLL_KEYS if k in data]
    if method == "generated":
        if not given:
            raise BadInput(
                f"{r.source}: missing key {prefix}ratio_of_roll_cradle_per_work "
                f"(or {prefix}ratio_of_roll_work_per_cradle) for a generated member"
            )
        if len(given) == 2:
            raise BadInput(
                f"{r.source}: {prefix}: give one of {', '.join(_ROLL_KEYS)}, not both"
            )
        ratio = r.number(data, given[0], prefix, (0.0, 100.0))
        values["ratio_of_roll"] = ratio if given[0] == _ROLL_KEYS[0] else 1.0 / ratio
    return Settings(**values)


_KNOWN = {
    "": {"design", "pair", "gear", "pinion"},
    "design": {"name", "description"},
    "pair": {"shaft_angle_deg", "offset_mm"},
    "member": {k for k, *_ in _BLANK_KEYS} | {"teeth", "hand", "method", "outer_pitch_diameter_mm",
                                              "module_mm", "concave", "convex", "cutter"},
    "side": {k for k, *_ in _SETTINGS_KEYS} | set(_ROLL_KEYS),
    "cutter": {"mean_radius_mm", "point_width_mm", "concave_blade_angle_deg",
               "convex_blade_angle_deg"},
}


def _check_keys(data: dict[str, Any], source: str) -> None:
    """Refuse unknown keys: a misspelt key must not silently fall back to a default."""
    def check(table: Any, kind: str, where: str) -> None:
        if not isinstance(table, dict):
            return
        for key in table:
            if key not in _KNOWN[kind]:
                raise BadInput(f"{source}: {where}{key}: unknown key (expected one of "
                               f"{', '.join(sorted(_KNOWN[kind]))})")
    check(data, "", "")
    check(data.get("design"), "design", "design.")
    check(data.get("pair"), "pair", "pair.")
    for member in MEMBERS:
        table = data.get(member)
        check(table, "member", f"{member}.")
        if isinstance(table, dict):
            for side in SIDES:
                check(table.get(side), "side", f"{member}.{side}.")
            check(table.get("cutter"), "cutter", f"{member}.cutter.")


def parse_design(data: dict[str, Any], source: str = "design") -> Design:
    """Validate raw design data (as read from TOML) into a :class:`Design`."""
    _check_keys(data, source)
    r = _Reader(source)
    pair = r.table(data, "pair")
    shaft = math.radians(r.number(pair, "shaft_angle_deg", "pair.", SHAFT_ANGLE_DEG))
    offset = r.number(pair, "offset_mm", "pair.")
    members = {}
    for name in MEMBERS:
        table = r.table(data, name)
        blank = _parse_blank(r, table, name)
        sides: dict[str, Settings | None] = {}
        for side in SIDES:
            sub = table.get(side)
            if sub is None:
                sides[side] = None
                continue
            if not isinstance(sub, dict):
                raise r.fail(f"{name}.{side}", sub, "a table of machine settings")
            sides[side] = _parse_settings(r, sub, f"{name}.{side}.", blank.method)
        members[name] = Member(blank=blank, **sides)
    if members["gear"].concave is None and members["gear"].convex is None:
        raise BadInput(f"{source}: missing table [gear.concave] or [gear.convex]")
    gear, pinion = members["gear"].blank, members["pinion"].blank
    if abs(offset) >= 0.5 * gear.outer_pitch_diameter:
        raise r.fail("pair.offset_mm", offset, f"less in size than the gear's outer pitch "
                     f"radius {0.5 * gear.outer_pitch_diameter:g} mm")
    if offset == 0.0:
        total = gear.pitch_angle + pinion.pitch_angle
        if abs(total - shaft) > math.radians(0.05):
            dg, dp = math.degrees(gear.pitch_angle), math.degrees(pinion.pitch_angle)
            raise BadInput(
                f"{source}: inconsistent cone angles: pitch angles {dg:.4f} + {dp:.4f} deg: "
                "expected the shaft angle "
                f"{math.degrees(shaft):.4f} deg for a pair without offset"
            )
    if gear.hand == pinion.hand:
        raise r.fail("pinion.hand", pinion.hand, f"the opposite hand of the gear ({gear.hand!r})")
    name = data.get("design", {}).get("name", Path(source).stem) if isinstance(
        data.get("design"), dict) else Path(source).stem
    return Design(
        name=str(name), shaft_angle=shaft, offset=offset, gear=members["gear"],
        pinion=members["pinion"], raw=data, source=source,
    )


def read_toml(path: str | Path) -> dict[str, Any]:
    """The data of a TOML file (at most MAX_DESIGN_BYTES); BadInput naming the file."""
    path = Path(path)
    raw = read_input(path, "design file (TOML)", MAX_DESIGN_BYTES)
    try:
        return tomllib.loads(raw.decode("utf-8-sig"))
    except UnicodeDecodeError:
        raise BadInput(f"{path}: not a UTF-8 text file") from None
    except tomllib.TOMLDecodeError as exc:
        raise BadInput(f"{path}: not valid TOML: {exc}") from None
    except RecursionError:
        raise BadInput(f"{path}: TOML nested too deeply") from None


def load_design(path: str | Path) -> Design:
    """Read and validate a design file."""
    return parse_design(read_toml(path), str(path))


def parse_cutter(data: dict[str, Any], member: str, source: str) -> Cutter:
    r = _Reader(source)
    table = r.table(r.table(data, member), "cutter", f"{member}.")
    p = f"{member}.cutter."
    return Cutter(
        mean_radius=r.number(table, "mean_radius_mm", p, (0.0, MAX_MM)),
        point_width=r.number(table, "point_width_mm", p, (0.0, MAX_MM)),
        concave_blade_angle=math.radians(r.number(table, "concave_blade_angle_deg", p, (0, 60))),
        convex_blade_angle=math.radians(r.number(table, "convex_blade_angle_deg", p, (0, 60))),
    )


def settings_to_raw(s: Settings, method: str) -> dict[str, float]:
    out: dict[str, float] = {}
    for key, attr, kind, _bounds, _required in _SETTINGS_KEYS:
        v = getattr(s, attr)
        if attr == "blade_length" and v == 0.0:
            continue
        out[key] = round(math.degrees(v), 10) if kind == "deg" else round(v, 10)
    if method == "generated":
        out[_ROLL_KEYS[0]] = round(s.ratio_of_roll, 10)
    return out


def to_toml(data: dict[str, Any], header: str = "") -> str:
    """Write nested tables of numbers, strings and booleans as TOML (tables after scalars)."""
    lines = [f"# {h}" if h else "#" for h in header.splitlines()] if header else []

    def emit(table: dict[str, Any], name: str) -> None:
        scalars = {k: v for k, v in table.items() if not isinstance(v, dict)}
        subs = {k: v for k, v in table.items() if isinstance(v, dict)}
        if name and (scalars or not subs):
            lines.append("")
            lines.append(f"[{name}]")
        for key, value in scalars.items():
            lines.append(f"{key} = {_toml_value(value)}")
        for key, sub in subs.items():
            emit(sub, f"{name}.{key}" if name else key)

    emit(data, "")
    return "\n".join(lines).lstrip("\n") + "\n"


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} as TOML")

