"""Scan plans: the versioned JSON seam between geometry, acquisition and the instrument.

All coordinates are in mm in the gear (member) frame; normals are unit vectors pointing out of
the material; ``face`` and ``profile`` are the normalized flank coordinates in [-1, 1]
(face: toe -1 to heel +1, profile: root -1 to tip +1). The format is documented in
``docs/plan-format.md``.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from toothscan.geometry.errors import BadInput
from toothscan.geometry.files import read_input, write_text
from toothscan.geometry.limits import (
    MAX_COORD_MM,
    MAX_LINE_ID,
    MAX_LINE_TARGETS,
    MAX_PLAN_TARGETS,
    MAX_PROBE_RADIUS,
    MAX_TEETH,
)

PLAN_VERSION = 1
ROLES = ("measure", "validation")
KINDS = ("contact-lines", "grid")
_HASH = re.compile(r"[0-9a-f]{0,64}")


@dataclass
class GearPair:
    """Gear-pair kinematics in the gear frame (mm, unit vectors)."""

    gear_teeth: int
    pinion_teeth: int
    gear_axis: np.ndarray
    pinion_axis_point: np.ndarray
    pinion_axis: np.ndarray
    pinion_speed_ratio: float

    def to_dict(self) -> dict[str, Any]:
        return {
            "gear_teeth": self.gear_teeth,
            "pinion_teeth": self.pinion_teeth,
            "gear_axis": _vec(self.gear_axis),
            "pinion_axis_point": _vec(self.pinion_axis_point),
            "pinion_axis": _vec(self.pinion_axis),
            "pinion_speed_ratio": float(self.pinion_speed_ratio),
        }


@dataclass
class ScanLine:
    """One measure line: targets ordered root to tip, arrays of shape (m, 3) and (m,)."""

    id: int
    points: np.ndarray
    normals: np.ndarray
    probe_centres: np.ndarray
    face: np.ndarray
    profile: np.ndarray
    psi: float | None = None
    tooth: int = 0
    flank: str = ""
    role: str = "measure"  # 'measure' (builds the model) or 'validation' (checks it)

    def __len__(self) -> int:
        return len(self.points)


@dataclass
class ScanPlan:
    """A versioned scan plan: member, flank, probe radius, gear pair and lines of targets."""

    member: str
    flank: str
    probe_radius: float
    gear_pair: GearPair
    lines: list[ScanLine]
    kind: str = "contact-lines"
    design_hash: str = ""
    teeth: list[int] = field(default_factory=lambda: [0])
    version: int = PLAN_VERSION

    @property
    def n_targets(self) -> int:
        return sum(len(line) for line in self.lines)

    def line(self, line_id: int) -> ScanLine:
        for line in self.lines:
            if line.id == line_id:
                return line
        raise KeyError(line_id)

    def to_dict(self) -> PlanDict:
        out = PlanDict({
            "version": self.version,
            "kind": self.kind,
            "member": self.member,
            "flank": self.flank,
            "probe_radius": float(self.probe_radius),
            "design_hash": self.design_hash,
            "teeth": list(self.teeth),
            "gear_pair": self.gear_pair.to_dict(),
            "lines": [
                {
                    "id": line.id,
                    "psi": None if line.psi is None else float(line.psi),
                    "tooth": line.tooth,
                    "flank": line.flank or self.flank,
                    "role": line.role,
                    "targets": [
                        {"point": p, "normal": n, "probe_centre": c, "face": f, "profile": q}
                        for p, n, c, f, q in zip(
                            np.asarray(line.points, float).tolist(),
                            np.asarray(line.normals, float).tolist(),
                            np.asarray(line.probe_centres, float).tolist(),
                            np.asarray(line.face, float).tolist(),
                            np.asarray(line.profile, float).tolist(), strict=True)
                    ],
                }
                for line in self.lines
            ],
        })
        out.source = self
        return out

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=1)

    def save(self, path: str | Path) -> None:
        """Write the plan JSON atomically (complete or not at all)."""
        write_text(path, self.to_json(), "plan")

    @classmethod
    def from_dict(cls, data: Any, where: str = "plan") -> ScanPlan:
        return _parse_plan(data, where)

    @classmethod
    def load(cls, path: str | Path) -> ScanPlan:
        path = Path(path)
        return _parse_plan(parse_json(read_input(path, "plan file"), str(path)), str(path))


def parse_json(raw: bytes, where: str) -> Any:
    """JSON text (UTF-8, an optional BOM) as Python data; BadInput naming ``where``."""
    try:
        return json.loads(raw.decode("utf-8-sig"))
    except UnicodeDecodeError:
        raise BadInput(f"{where}: not a UTF-8 text file") from None
    except json.JSONDecodeError as exc:
        raise BadInput(f"{where}: not JSON: {exc.msg} at line {exc.lineno}") from None
    except RecursionError:
        raise BadInput(f"{where}: JSON nested too deeply") from None


class PlanDict(dict):
    """What :meth:`ScanPlan.to_dict` returns: the plan as a dict (docs/plan-format.md) that
    also holds the :class:`ScanPlan` it was made from (``source``), so a consumer in this
    process (the run store) need not parse and check it again. JSON writes it as a plain
    object; like every document, it must not be modified."""

    source: ScanPlan


def plan_of(data: Any, where: str = "plan") -> ScanPlan:
    """The ScanPlan of a plan dict: its ``source`` if :meth:`ScanPlan.to_dict` made it, else
    parsed and checked (BadInput naming ``where``)."""
    if isinstance(data, PlanDict):
        return data.source
    return _parse_plan(data, where)


def _vec(v: np.ndarray) -> list[float]:
    return [float(x) for x in v]


def _get(obj: Any, key: str, where: str) -> Any:
    if not isinstance(obj, dict):
        raise BadInput(f"{where}: expected an object, got {type(obj).__name__}")
    if key not in obj:
        raise BadInput(f"{where}: missing key '{key}'")
    return obj[key]


def _finite(value: Any) -> bool:
    """A finite int or float (not a bool; an int too large for a float is not finite)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:
        return False


def _number(obj: Any, key: str, where: str, positive: bool = False) -> float:
    value = _get(obj, key, where)
    if not _finite(value):
        raise BadInput(f"{where}.{key} = {_short(value)}: expected a finite number")
    if positive and value <= 0:
        raise BadInput(f"{where}.{key} = {value!r}: expected a number > 0")
    return float(value)


def _vector(obj: Any, key: str, where: str, unit: bool = False,
            reach: bool = False) -> np.ndarray:
    value = _get(obj, key, where)
    if (
        not isinstance(value, list)
        or len(value) != 3
        or not all(_finite(x) for x in value)
    ):
        raise BadInput(f"{where}.{key} = {_short(value)}: expected 3 finite numbers")
    vec = np.array(value, dtype=float)
    if reach and np.abs(vec).max() > MAX_COORD_MM:
        raise BadInput(f"{where}.{key} = {_short(value)}: outside ±{MAX_COORD_MM:g} mm")
    if unit and abs(np.linalg.norm(vec) - 1.0) > 1e-6:
        raise BadInput(f"{where}.{key} = {value!r}: expected a unit vector")
    return vec


def _integer(obj: Any, key: str, where: str, lo: int, hi: int, default: Any = None) -> int:
    value = obj.get(key, default) if isinstance(obj, dict) and default is not None else \
        _get(obj, key, where)
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise BadInput(f"{where}.{key} = {_short(value)}: expected an integer {lo}..{hi}")
    return value


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _parse_plan(data: Any, where: str) -> ScanPlan:
    version = _get(data, "version", where)
    if version != PLAN_VERSION:
        raise BadInput(
            f"{where}: plan version {_short(version)} is not supported (expected {PLAN_VERSION})")
    member = _get(data, "member", where)
    if member not in ("gear", "pinion"):
        raise BadInput(f"{where}.member = {_short(member)}: expected 'gear' or 'pinion'")
    flank = _get(data, "flank", where)
    if flank not in ("concave", "convex", "both"):
        raise BadInput(f"{where}.flank = {_short(flank)}: expected 'concave', 'convex' or "
                       "'both'")
    radius = _number(data, "probe_radius", where, positive=True)
    if radius > MAX_PROBE_RADIUS:
        raise BadInput(f"{where}.probe_radius = {radius!r}: expected at most "
                       f"{MAX_PROBE_RADIUS:g} mm")
    pair = _parse_pair(_get(data, "gear_pair", where), f"{where}.gear_pair")
    n_teeth = pair.gear_teeth if member == "gear" else pair.pinion_teeth
    raw_lines = _get(data, "lines", where)
    if not isinstance(raw_lines, list) or not raw_lines:
        raise BadInput(f"{where}.lines: expected a non-empty list of lines")
    total = sum(len(raw["targets"]) for raw in raw_lines
                if isinstance(raw, dict) and isinstance(raw.get("targets"), list))
    if total > MAX_PLAN_TARGETS:
        raise BadInput(f"{where}: {total} targets, more than the {MAX_PLAN_TARGETS} a plan "
                       "may have")
    lines = []
    seen_ids: set[int] = set()
    fast = _fast_plan_columns(raw_lines)
    for k, raw in enumerate(raw_lines):
        line = _parse_line(raw, f"{where}.lines[{k}]", flank, radius, n_teeth,
                           None if fast is None else fast[k])
        if line.id in seen_ids:
            raise BadInput(f"{where}.lines[{k}].id = {line.id}: duplicated line id")
        seen_ids.add(line.id)
        lines.append(line)
    kind = data.get("kind", "contact-lines")
    if kind not in KINDS:
        raise BadInput(f"{where}.kind = {_short(kind)}: expected one of {', '.join(KINDS)}")
    design_hash = data.get("design_hash", "")
    if not isinstance(design_hash, str) or not _HASH.fullmatch(design_hash):
        raise BadInput(f"{where}.design_hash = {_short(design_hash)}: expected '' or a sha256 "
                       "in hex")
    teeth = data.get("teeth", [0])
    if (not isinstance(teeth, list) or not teeth or not all(
            isinstance(t, int) and not isinstance(t, bool) and 0 <= t < n_teeth for t in teeth)):
        raise BadInput(f"{where}.teeth = {_short(teeth)}: expected a list of tooth numbers "
                       f"0..{n_teeth - 1}")
    return ScanPlan(member=member, flank=flank, probe_radius=radius, gear_pair=pair,
                    lines=lines, kind=kind, design_hash=design_hash, teeth=list(teeth))


def _parse_pair(gp: Any, gwhere: str) -> GearPair:
    teeth = {key: _integer(gp, key, gwhere, 1, MAX_TEETH)
             for key in ("gear_teeth", "pinion_teeth")}
    return GearPair(
        gear_teeth=teeth["gear_teeth"],
        pinion_teeth=teeth["pinion_teeth"],
        gear_axis=_vector(gp, "gear_axis", gwhere, unit=True),
        pinion_axis_point=_vector(gp, "pinion_axis_point", gwhere),
        pinion_axis=_vector(gp, "pinion_axis", gwhere, unit=True),
        pinion_speed_ratio=_number(gp, "pinion_speed_ratio", gwhere),
    )


def _parse_line(raw: Any, lwhere: str, flank: str, radius: float, n_teeth: int,
                cols: dict[str, np.ndarray] | None = None) -> ScanLine:
    line_id = _integer(raw, "id", lwhere, 0, MAX_LINE_ID)
    psi = raw.get("psi")
    if psi is not None:
        psi = _number(raw, "psi", lwhere)
    targets = _get(raw, "targets", lwhere)
    if not isinstance(targets, list) or not targets or len(targets) > MAX_LINE_TARGETS:
        raise BadInput(f"{lwhere}.targets: expected a list of 1..{MAX_LINE_TARGETS} targets")
    if cols is None:  # something is wrong: find the first target and key to name
        cols = _checked_columns(targets, lwhere)
    points, centres = cols["point"], cols["probe_centre"]
    offset = np.linalg.norm(centres - points, axis=1)
    bad = np.flatnonzero(np.abs(offset - radius) > 1e-6 * max(1.0, radius))
    if bad.size:
        j = int(bad[0])
        raise BadInput(
            f"{lwhere}.targets[{j}].probe_centre lies {offset[j]:.6f} mm from its point: "
            f"expected the probe radius {radius} mm"
        )
    tooth = _integer(raw, "tooth", lwhere, 0, n_teeth - 1, default=0)
    line_flank = raw.get("flank", flank)
    if line_flank not in ("concave", "convex"):
        raise BadInput(f"{lwhere}.flank = {_short(line_flank)}: expected 'concave' or 'convex'"
                       + (" (the plan is of both flanks)" if "flank" not in raw else ""))
    role = raw.get("role", "measure")
    if role not in ROLES:
        raise BadInput(f"{lwhere}.role = {_short(role)}: expected 'measure' or 'validation'")
    return ScanLine(id=line_id, points=points, normals=cols["normal"], probe_centres=centres,
                    face=cols["face"], profile=cols["profile"], psi=psi, tooth=tooth,
                    flank=line_flank, role=role)


_NUMBER_TYPES = {int, float}
_VECTOR_KEYS = ("point", "normal", "probe_centre")


def _fast_plan_columns(raw_lines: list[Any]) -> list[dict[str, np.ndarray]] | None:
    """The target columns of every line of a well-formed plan in one vectorized pass (a
    stored or generated plan parses in about a millisecond); None if anything is off (each
    line is then checked target by target, and the first problem named)."""
    try:
        targets = [t for raw in raw_lines for t in raw["targets"]]
        sizes = np.cumsum([len(raw["targets"]) for raw in raw_lines])[:-1]
    except (TypeError, KeyError):
        return None
    cols = _fast_columns(targets)
    if cols is None:
        return None
    parts = {key: np.split(value, sizes) for key, value in cols.items()}
    return [{key: parts[key][k] for key in parts} for k in range(len(raw_lines))]


def _fast_columns(targets: list[Any]) -> dict[str, np.ndarray] | None:
    """The target columns of well-formed targets in one vectorized pass; None if anything is
    off."""
    try:
        vectors = [t[key] for t in targets for key in _VECTOR_KEYS]
        scalars = [t[key] for t in targets for key in ("face", "profile")]
        if set(map(len, vectors)) != {3} or set(map(type, vectors)) != {list}:
            return None
        flat = [v for vec in vectors for v in vec]
        if not set(map(type, flat + scalars)) <= _NUMBER_TYPES:  # no bool, no str
            return None
        a = np.c_[np.array(flat, dtype=float).reshape(-1, 9),
                  np.array(scalars, dtype=float).reshape(-1, 2)]
    except (TypeError, KeyError, ValueError, OverflowError):
        return None
    unit = np.abs(np.linalg.norm(a[:, 3:6], axis=1) - 1.0) <= 1e-6
    if (len(a) == 0 or not np.isfinite(a).all() or not unit.all()
            or np.abs(a[:, [0, 1, 2, 6, 7, 8]]).max() > MAX_COORD_MM
            or np.abs(a[:, 9:]).max() > 1.5):
        return None
    return {"point": a[:, 0:3], "normal": a[:, 3:6], "probe_centre": a[:, 6:9],
            "face": a[:, 9].copy(), "profile": a[:, 10].copy()}


def _checked_columns(targets: list[Any], lwhere: str) -> dict[str, np.ndarray]:
    """The target columns, checked one by one: BadInput names the first bad target and key."""
    cols: dict[str, list] = {"point": [], "normal": [], "probe_centre": [], "face": [],
                             "profile": []}
    for j, target in enumerate(targets):
        twhere = f"{lwhere}.targets[{j}]"
        for key in ("point", "probe_centre"):
            cols[key].append(_vector(target, key, twhere, reach=True))
        cols["normal"].append(_vector(target, "normal", twhere, unit=True))
        for key in ("face", "profile"):
            value = _number(target, key, twhere)
            if not -1.5 <= value <= 1.5:
                raise BadInput(f"{twhere}.{key} = {value!r}: expected a value in [-1, 1]")
            cols[key].append(value)
    return {key: np.array(values, dtype=float) for key, values in cols.items()}
