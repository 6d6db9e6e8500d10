"""Scan plans: the versioned JSON seam between geometry, acquisition and the instrument.

All coordinates are in mm in the gear (member) frame; normals are unit vectors pointing out of
the material; ``face`` and ``profile`` are the normalized flank coordinates in [-1, 1]
(face: toe -1 to heel +1, profile: root -1 to tip +1). The format is documented in
``docs/plan-format.md``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from toothscan.geometry.errors import BadInput

PLAN_VERSION = 1
ROLES = ("measure", "validation")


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

    def to_dict(self) -> dict[str, Any]:
        return {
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
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=1)

    def save(self, path: str | Path) -> None:
        Path(path).write_text(self.to_json())

    @classmethod
    def from_dict(cls, data: Any, where: str = "plan") -> ScanPlan:
        return _parse_plan(data, where)

    @classmethod
    def load(cls, path: str | Path) -> ScanPlan:
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            raise BadInput(f"{path}: no such plan file") from None
        except json.JSONDecodeError as exc:
            raise BadInput(f"{path}: not JSON: {exc.msg} at line {exc.lineno}") from None
        except UnicodeDecodeError:
            raise BadInput(f"{path}: not a text file") from None
        return _parse_plan(data, str(path))


def _vec(v: np.ndarray) -> list[float]:
    return [float(x) for x in v]


def _get(obj: Any, key: str, where: str) -> Any:
    if not isinstance(obj, dict):
        raise BadInput(f"{where}: expected an object, got {type(obj).__name__}")
    if key not in obj:
        raise BadInput(f"{where}: missing key '{key}'")
    return obj[key]


def _number(obj: Any, key: str, where: str, positive: bool = False) -> float:
    value = _get(obj, key, where)
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise BadInput(f"{where}.{key} = {value!r}: expected a finite number")
    if positive and value <= 0:
        raise BadInput(f"{where}.{key} = {value!r}: expected a number > 0")
    return float(value)


def _vector(obj: Any, key: str, where: str, unit: bool = False) -> np.ndarray:
    value = _get(obj, key, where)
    if (
        not isinstance(value, list)
        or len(value) != 3
        or not all(isinstance(x, int | float) and not isinstance(x, bool) for x in value)
        or not all(math.isfinite(x) for x in value)
    ):
        raise BadInput(f"{where}.{key} = {value!r}: expected 3 finite numbers")
    vec = np.array(value, dtype=float)
    if unit and abs(np.linalg.norm(vec) - 1.0) > 1e-6:
        raise BadInput(f"{where}.{key} = {value!r}: expected a unit vector")
    return vec


def _parse_plan(data: Any, where: str) -> ScanPlan:
    version = _get(data, "version", where)
    if version != PLAN_VERSION:
        raise BadInput(
            f"{where}: plan version {version!r} is not supported (expected {PLAN_VERSION})")
    member = _get(data, "member", where)
    if member not in ("gear", "pinion"):
        raise BadInput(f"{where}.member = {member!r}: expected 'gear' or 'pinion'")
    flank = _get(data, "flank", where)
    if flank not in ("concave", "convex", "both"):
        raise BadInput(f"{where}.flank = {flank!r}: expected 'concave', 'convex' or 'both'")
    radius = _number(data, "probe_radius", where, positive=True)
    gp = _get(data, "gear_pair", where)
    gwhere = f"{where}.gear_pair"
    teeth = {}
    for key in ("gear_teeth", "pinion_teeth"):
        n = _get(gp, key, gwhere)
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise BadInput(f"{gwhere}.{key} = {n!r}: expected a positive integer")
        teeth[key] = n
    pair = GearPair(
        gear_teeth=teeth["gear_teeth"],
        pinion_teeth=teeth["pinion_teeth"],
        gear_axis=_vector(gp, "gear_axis", gwhere, unit=True),
        pinion_axis_point=_vector(gp, "pinion_axis_point", gwhere),
        pinion_axis=_vector(gp, "pinion_axis", gwhere, unit=True),
        pinion_speed_ratio=_number(gp, "pinion_speed_ratio", gwhere),
    )
    raw_lines = _get(data, "lines", where)
    if not isinstance(raw_lines, list) or not raw_lines:
        raise BadInput(f"{where}.lines: expected a non-empty list of lines")
    lines = []
    seen_ids = set()
    for k, raw in enumerate(raw_lines):
        lwhere = f"{where}.lines[{k}]"
        line_id = _get(raw, "id", lwhere)
        if isinstance(line_id, bool) or not isinstance(line_id, int):
            raise BadInput(f"{lwhere}.id = {line_id!r}: expected an integer")
        if line_id in seen_ids:
            raise BadInput(f"{lwhere}.id = {line_id}: duplicated line id")
        seen_ids.add(line_id)
        psi = raw.get("psi") if isinstance(raw, dict) else None
        if psi is not None:
            psi = _number(raw, "psi", lwhere)
        targets = _get(raw, "targets", lwhere)
        if not isinstance(targets, list) or not targets:
            raise BadInput(f"{lwhere}.targets: expected a non-empty list")
        cols: dict[str, list] = {"point": [], "normal": [], "probe_centre": [], "face": [],
                                 "profile": []}
        for j, target in enumerate(targets):
            twhere = f"{lwhere}.targets[{j}]"
            cols["point"].append(_vector(target, "point", twhere))
            cols["normal"].append(_vector(target, "normal", twhere, unit=True))
            cols["probe_centre"].append(_vector(target, "probe_centre", twhere))
            for key in ("face", "profile"):
                value = _number(target, key, twhere)
                if not -1.5 <= value <= 1.5:
                    raise BadInput(f"{twhere}.{key} = {value!r}: expected a value in [-1, 1]")
                cols[key].append(value)
        points = np.array(cols["point"])
        normals = np.array(cols["normal"])
        centres = np.array(cols["probe_centre"])
        offset = np.linalg.norm(centres - points, axis=1)
        bad = np.flatnonzero(np.abs(offset - radius) > 1e-6 * max(1.0, radius))
        if bad.size:
            j = int(bad[0])
            raise BadInput(
                f"{lwhere}.targets[{j}].probe_centre lies {offset[j]:.6f} mm from its point: "
                f"expected the probe radius {radius} mm"
            )
        tooth = raw.get("tooth", 0)
        line_flank = raw.get("flank", flank)
        role = raw.get("role", "measure")
        if role not in ROLES:
            raise BadInput(f"{lwhere}.role = {role!r}: expected 'measure' or 'validation'")
        lines.append(
            ScanLine(
                id=line_id,
                points=points,
                normals=normals,
                probe_centres=centres,
                face=np.array(cols["face"]),
                profile=np.array(cols["profile"]),
                psi=psi,
                tooth=int(tooth),
                flank=str(line_flank),
                role=role,
            )
        )
    return ScanPlan(
        member=member,
        flank=flank,
        probe_radius=radius,
        gear_pair=pair,
        lines=lines,
        kind=str(data.get("kind", "contact-lines")),
        design_hash=str(data.get("design_hash", "")),
        teeth=[int(t) for t in data.get("teeth", [0])],
    )
