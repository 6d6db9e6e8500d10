"""Part alignment for I++ DME: where the gear frame sits in the CMM's machine frame.

A :class:`PartFrame` is the gear frame as the user measured it on the CMM: its origin and the
directions of its z axis (the gear axis) and x axis, in machine coordinates (mm), so that
``machine = origin + R @ gear`` with R = [x, y, z] as columns. The driver sends it with
``SetCsyTransformation(PartCsy, X0, Y0, Z0, Theta, Psi, Phi)`` and works in ``PartCsy``.

The spec (§6.3.3) defines the rotation by the Euler angles of its appendix (A.4.2):
``part = M(theta, psi, phi) @ (machine ...)``; the translation is stated two ways: the text
of SetCsyTransformation says X0, Y0, Z0 are "the zero point of the machine coordinate system
in part coordinates" (``part = M @ machine + t``, what NIST's reference server does), the
formula above it subtracts the part origin in machine coordinates
(``part = M @ (machine - x0)``). :func:`csy_arguments` gives the arguments for either
convention (``"nist"`` or ``"origin"``); the driver checks which one a server applies.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from toothscan.geometry.errors import BadInput

CONVENTIONS = ("nist", "origin")
_EPS = 1e-12


def euler_matrix(theta: float, psi: float, phi: float) -> np.ndarray:
    """M of spec A.4.2 (degrees): machine directions -> part directions."""
    t, p, f = (math.radians(a) for a in (theta, psi, phi))
    c1, s1, c2, s2, c3, s3 = (math.cos(t), math.sin(t), math.cos(p), math.sin(p),
                              math.cos(f), math.sin(f))
    return np.array([
        [c2 * c3 - c1 * s2 * s3, s2 * c3 + c1 * c2 * s3, s1 * s3],
        [-c2 * s3 - c1 * s2 * c3, -s2 * s3 + c1 * c2 * c3, s1 * c3],
        [s1 * s2, -s1 * c2, c1],
    ])


def euler_angles(m: np.ndarray) -> tuple[float, float, float]:
    """(theta, psi, phi) in degrees of a rotation matrix: theta in [0, 180], psi and phi in
    [0, 360); for theta 0 or 180 psi is 0."""
    m = np.asarray(m, dtype=float)
    s1 = math.hypot(m[2, 0], m[2, 1])
    theta = math.degrees(math.atan2(s1, m[2, 2]))
    if s1 > 1e-12:
        psi = math.degrees(math.atan2(m[2, 0], -m[2, 1]))
        phi = math.degrees(math.atan2(m[0, 2], m[1, 2]))
    elif m[2, 2] > 0:  # theta 0: M = Rz(psi + phi)
        psi, phi = 0.0, math.degrees(math.atan2(m[0, 1], m[0, 0]))
    else:  # theta 180: M[0, 0] = cos(psi - phi), M[0, 1] = sin(psi - phi)
        psi, phi = 0.0, -math.degrees(math.atan2(m[0, 1], m[0, 0]))
    return theta, _deg360(psi), _deg360(phi)


def _deg360(angle: float) -> float:
    """An angle in [0, 360) degrees."""
    angle %= 360.0
    return 0.0 if angle >= 360.0 else angle


@dataclass(frozen=True)
class PartFrame:
    """The gear frame in machine coordinates: ``machine = origin + rotation @ gear`` (mm)."""

    origin: np.ndarray
    rotation: np.ndarray

    @classmethod
    def identity(cls) -> PartFrame:
        return cls(np.zeros(3), np.eye(3))

    @classmethod
    def from_axes(cls, origin, axis, xdir=None, where: str = "alignment") -> PartFrame:
        """From the origin, the gear axis direction (gear z) and optionally the direction of
        gear x (made orthogonal to the axis; default: machine x, or machine y if the axis is
        along x). BadInput names ``where`` for unusable values."""
        o = _vector(origin, f"{where}: origin")
        z = _vector(axis, f"{where}: axis")
        if np.linalg.norm(z) < 1e-9:
            raise BadInput(f"{where}: axis {tuple(z)} has no direction")
        z = z / np.linalg.norm(z)
        if xdir is None:
            x = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        else:
            x = _vector(xdir, f"{where}: xdir")
        x = x - (x @ z) * z
        if np.linalg.norm(x) < 1e-6:
            raise BadInput(f"{where}: xdir {tuple(xdir)} is parallel to the axis")
        x = x / np.linalg.norm(x)
        return cls(o, np.column_stack([x, np.cross(z, x), z]))

    @property
    def is_identity(self) -> bool:
        return bool(np.allclose(self.origin, 0.0, atol=_EPS)
                    and np.allclose(self.rotation, np.eye(3), atol=_EPS))

    def to_machine(self, gear: np.ndarray) -> np.ndarray:
        """Gear-frame points (..., 3) -> machine points."""
        return np.asarray(gear) @ self.rotation.T + self.origin

    def to_gear(self, machine: np.ndarray) -> np.ndarray:
        """Machine points (..., 3) -> gear-frame points."""
        return (np.asarray(machine) - self.origin) @ self.rotation


def csy_arguments(frame: PartFrame, convention: str = "nist") -> tuple[float, ...]:
    """``X0, Y0, Z0, Theta, Psi, Phi`` of SetCsyTransformation(PartCsy, ...) that make part
    coordinates gear coordinates, for a server applying ``convention``."""
    m = frame.rotation.T  # machine directions -> gear directions
    theta, psi, phi = (round(a, 6) for a in euler_angles(m))  # as sent (6 decimals)
    m = euler_matrix(theta, psi, phi)  # the matrix the server builds from them
    t = -m @ frame.origin if convention == "nist" else frame.origin
    return (*(float(v) for v in t), theta, psi, phi)


@dataclass(frozen=True)
class CsyTransform:
    """A coordinate system as a server applies ``SetCsyTransformation`` arguments."""

    offset: np.ndarray
    angles: tuple[float, float, float]
    convention: str = "nist"

    @classmethod
    def from_arguments(cls, args: tuple[float, ...], convention: str = "nist") -> CsyTransform:
        x0, y0, z0, theta, psi, phi = args
        return cls(np.array([x0, y0, z0], dtype=float), (theta, _deg360(psi), _deg360(phi)),
                   convention)

    @property
    def matrix(self) -> np.ndarray:
        return euler_matrix(*self.angles)

    def from_machine(self, machine: np.ndarray) -> np.ndarray:
        m = self.matrix
        if self.convention == "nist":
            return np.asarray(machine) @ m.T + self.offset
        return (np.asarray(machine) - self.offset) @ m.T

    def to_machine(self, csy: np.ndarray) -> np.ndarray:
        m = self.matrix
        if self.convention == "nist":
            return (np.asarray(csy) - self.offset) @ m
        return np.asarray(csy) @ m + self.offset

    def direction_from_machine(self, v: np.ndarray) -> np.ndarray:
        return np.asarray(v) @ self.matrix.T

    def direction_to_machine(self, v: np.ndarray) -> np.ndarray:
        return np.asarray(v) @ self.matrix


def load_alignment(path: str | Path) -> PartFrame:
    """An alignment file (TOML): ``origin = [x, y, z]``, ``axis = [i, j, k]``, optional
    ``xdir = [i, j, k]``, mm in machine coordinates; BadInput naming the file and key."""
    try:
        data = tomllib.loads(Path(path).read_text())
    except OSError as exc:
        raise BadInput(f"alignment file {path}: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise BadInput(f"alignment file {path}: {exc}") from None
    unknown = sorted(set(data) - {"origin", "axis", "xdir"})
    if unknown:
        raise BadInput(f"alignment file {path}: unknown key {unknown[0]!r} "
                       "(known: origin, axis, xdir)")
    for key in ("origin", "axis"):
        if key not in data:
            raise BadInput(f"alignment file {path}: missing {key} = [x, y, z]")
    return PartFrame.from_axes(data["origin"], data["axis"], data.get("xdir"),
                               where=f"alignment file {path}")


def parse_triple(text: str, where: str) -> np.ndarray:
    """``"x,y,z"`` (a URL option) -> vector."""
    return _vector(text.split(","), where)


def _vector(values, where: str) -> np.ndarray:
    try:
        v = np.array([float(x) for x in values], dtype=float)
    except (TypeError, ValueError):
        raise BadInput(f"{where}: {values!r} is not three numbers") from None
    if v.shape != (3,) or not np.isfinite(v).all():
        raise BadInput(f"{where}: {values!r} is not three finite numbers")
    return v
