"""The basic machine settings and cutter data a correction can change, and design files with
changed settings.

A *variable* is one setting of one flank's ``[member.side]`` table, named as in
:class:`geometry.design.Settings` (``radial_setting``, ``cradle_angle``, ...). Changes are in
the units an operator dials: mm for lengths, degrees for angles, and the plain ratio for the
ratio of roll (cradle angle per work angle, whatever direction the design file's key names).
A changed design is written with :func:`changed_design` in the design-file format
(docs/design-format.md): the input's data with only the changed keys different.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from toothscan.geometry.design import SIDES, Design, Member, Settings, parse_design, to_toml
from toothscan.geometry.errors import BadInput

ROLL_CRADLE_PER_WORK = "ratio_of_roll_cradle_per_work"
ROLL_WORK_PER_CRADLE = "ratio_of_roll_work_per_cradle"


@dataclass(frozen=True)
class Variable:
    """One correctable setting: its name, design-file key, unit ('mm', 'deg' or 'ratio') and
    what it is to an operator."""

    name: str
    key: str
    unit: str
    label: str
    generated_only: bool = False

    @property
    def to_internal(self) -> float:
        """Internal units (mm, rad, ratio) per operator unit (mm, deg, ratio)."""
        return math.pi / 180.0 if self.unit == "deg" else 1.0


VARIABLES: tuple[Variable, ...] = (
    Variable("radial_setting", "radial_setting_mm", "mm", "radial setting S_r"),
    Variable("cradle_angle", "cradle_angle_deg", "deg", "cradle angle q"),
    Variable("machine_root_angle", "machine_root_angle_deg", "deg", "machine root angle"),
    Variable("machine_center_to_back", "machine_center_to_back_mm", "mm",
             "machine centre to back"),
    Variable("sliding_base", "sliding_base_mm", "mm", "sliding base"),
    Variable("blank_offset", "blank_offset_mm", "mm", "blank offset"),
    Variable("ratio_of_roll", ROLL_CRADLE_PER_WORK, "ratio", "ratio of roll (cradle per work)",
             generated_only=True),
    Variable("blade_angle", "blade_angle_deg", "deg", "blade angle"),
    Variable("cutter_point_radius", "cutter_point_radius_mm", "mm", "cutter point radius"),
    Variable("tilt", "tilt_deg", "deg", "cutter tilt"),
    Variable("swivel", "swivel_deg", "deg", "cutter swivel"),
)
BY_NAME: dict[str, Variable] = {v.name: v for v in VARIABLES}


def variable(name: str) -> Variable:
    """The variable called ``name``; BadInput naming the known ones otherwise."""
    try:
        return BY_NAME[name]
    except KeyError:
        raise BadInput(f"variable {name!r}: unknown (known: {', '.join(BY_NAME)})") from None


def default_variables(member: Member, sides: Sequence[str]) -> list[str]:
    """Every setting the design holds for these flanks: the ratio of roll only for a generated
    member, tilt and swivel only where a flank's cutter is tilted."""
    tilted = any(abs(member.settings(side).tilt) > 0.0 for side in sides)
    out = []
    for v in VARIABLES:
        if v.generated_only and member.blank.method != "generated":
            continue
        if v.name in ("tilt", "swivel") and not tilted:
            continue
        out.append(v.name)
    return out


def check_variables(names: Sequence[str], member: Member) -> list[str]:
    """Validated, de-duplicated variable names (order kept) for this member."""
    out: list[str] = []
    for name in names:
        v = variable(name)
        if v.generated_only and member.blank.method != "generated":
            raise BadInput(f"variable {name!r}: the {member.blank.method} member has no roll")
        if name not in out:
            out.append(name)
    if not out:
        raise BadInput("variables: none given")
    return out


def value(settings: Settings, name: str) -> float:
    """A setting in operator units (mm, deg, ratio)."""
    v = variable(name)
    return getattr(settings, name) / v.to_internal


def shared(member: Member, name: str) -> bool:
    """Whether both flanks of the member hold this setting with the same value (one cutter
    position for both sides): a correction then keeps it shared."""
    if member.concave is None or member.convex is None:
        return False
    return getattr(member.concave, name) == getattr(member.convex, name)


def changed_design(design: Design, member: str, changes: Mapping[tuple[str, str], float],
                   header: str = "") -> tuple[Design, str]:
    """The design with ``changes`` {(side, variable): change in operator units} added to the
    settings of ``member``, and its design-file text (with ``header`` as a comment). Every
    other key of the input is kept as it was; a key the input left at its default is added."""
    raw = copy.deepcopy(design.raw)
    table = raw.get(member, {})
    for (side, name), delta in changes.items():
        if side not in SIDES or not isinstance(table.get(side), dict):
            raise BadInput(f"{design.source}: no machine settings [{member}.{side}] to change")
        _change_key(table[side], variable(name), delta)
    source = f"{design.source} (changed)"
    new = parse_design(raw, source)
    return new, to_toml(raw, header)


def _change_key(table: dict[str, Any], v: Variable, delta: float) -> None:
    if v.name == "ratio_of_roll":
        if ROLL_WORK_PER_CRADLE in table:
            new = 1.0 / table[ROLL_WORK_PER_CRADLE] + delta
            table[ROLL_WORK_PER_CRADLE] = round(1.0 / new, 12)
        else:
            table[ROLL_CRADLE_PER_WORK] = round(table[ROLL_CRADLE_PER_WORK] + delta, 12)
        return
    table[v.key] = round(float(table.get(v.key, 0.0)) + delta, 12)
