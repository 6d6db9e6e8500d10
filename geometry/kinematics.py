"""Gear-pair kinematics, the contact angle of gear flank points, and the contact ratio.

Gear frame: z is the gear axis (the gear turns about +z), origin at the crossing point on the
gear axis. The pinion axis passes through (0, E, 0) (E the signed offset) with direction
(sin S, 0, -cos S), S the shaft angle. Turning the gear by phi brings a flank point (r, n)
into contact with the conjugate reference pinion where n(phi) . v(phi) = 0, v the velocity of
the gear point relative to the pinion; that function is A + B cos(phi) + C sin(phi), so phi
has a closed form. Of its two roots the physical one puts the point nearest the pinion axis.
"""

from __future__ import annotations

import numpy as np

from toothscan.geometry.design import Design
from toothscan.geometry.errors import BadInput
from toothscan.geometry.machine import rot_z
from toothscan.geometry.plan import GearPair


def gear_pair(design: Design) -> GearPair:
    """Kinematics of the pair in the gear frame (see the module docstring)."""
    shaft = design.shaft_angle
    axis = np.array([np.sin(shaft), 0.0, -np.cos(shaft)])
    point = np.array([0.0, design.offset, 0.0])
    ng, npn = design.gear.blank.teeth, design.pinion.blank.teeth
    # Sign of the pinion rate: its pitch-point velocity must run with the gear's.
    b = design.gear.blank
    a_m = b.mean_cone_distance
    phi = np.linspace(-np.pi, np.pi, 3601)
    pitch_point = np.stack([a_m * np.sin(b.pitch_angle) * np.cos(phi),
                            a_m * np.sin(b.pitch_angle) * np.sin(phi),
                            np.full_like(phi, b.pitch_apex - a_m * np.cos(b.pitch_angle))], -1)
    r = pitch_point[int(np.argmin(_pinion_side_distance(pitch_point, point, axis)))]
    v_gear = np.cross([0.0, 0.0, 1.0], r)
    v_pinion = np.cross(axis, r - point)
    sign = 1.0 if float(v_gear @ v_pinion) >= 0 else -1.0
    return GearPair(
        gear_teeth=ng,
        pinion_teeth=npn,
        gear_axis=np.array([0.0, 0.0, 1.0]),
        pinion_axis_point=point,
        pinion_axis=axis,
        pinion_speed_ratio=sign * ng / npn,
    )


def meshing_coefficients(points: np.ndarray, normals: np.ndarray, pair: GearPair
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A, B, C of n(phi) . v(phi) = A + B cos(phi) + C sin(phi) per point (unit gear rate)."""
    e, a, rho = pair.pinion_axis, pair.pinion_axis_point, pair.pinion_speed_ratio
    m = np.cross(points, normals)
    b = np.cross(e, a)
    n = normals
    coef_a = m[..., 2] - rho * e[2] * m[..., 2] + rho * n[..., 2] * b[2]
    coef_b = rho * (-(e[0] * m[..., 0] + e[1] * m[..., 1]) + n[..., 0] * b[0] + n[..., 1] * b[1])
    coef_c = rho * (-(e[1] * m[..., 0] - e[0] * m[..., 1]) + n[..., 0] * b[1] - n[..., 1] * b[0])
    return coef_a, coef_b, coef_c


def meshing_function(points: np.ndarray, normals: np.ndarray, pair: GearPair,
                     phi: np.ndarray) -> np.ndarray:
    """n(phi) . v(phi) evaluated directly (rotating the point), for checks."""
    rot = rot_z(phi)
    r = np.einsum("...ij,...j->...i", rot, points)
    n = np.einsum("...ij,...j->...i", rot, normals)
    v = np.cross(pair.gear_axis, r) - pair.pinion_speed_ratio * np.cross(
        pair.pinion_axis, r - pair.pinion_axis_point)
    return np.einsum("...i,...i->...", n, v)


def distance_to_pinion_axis(points: np.ndarray, pair: GearPair) -> np.ndarray:
    rel = points - pair.pinion_axis_point
    along = rel @ pair.pinion_axis
    return np.linalg.norm(rel - along[..., None] * pair.pinion_axis, axis=-1)


def _pinion_side_distance(points: np.ndarray, axis_point: np.ndarray, axis: np.ndarray
                          ) -> np.ndarray:
    """Distance from the pinion axis; infinite behind the crossing point or where NaN.

    The pinion body lies along +axis from the crossing point, so a point on the far side of
    the gear axis is not where the pinion is, even when it is as near the (infinite) line.
    """
    rel = points - axis_point
    along = rel @ axis
    dist = np.linalg.norm(rel - along[..., None] * axis, axis=-1)
    return np.where(np.isfinite(dist) & (along > 0), dist, np.inf)


def contact_angle(points: np.ndarray, normals: np.ndarray,
                  pair: GearPair, reference: float | None = None) -> np.ndarray:
    """Gear angle psi (rad) at which each gear flank point is in contact; NaN if never.

    Angles are unwrapped to within pi of ``reference`` (default: their circular mean).
    """
    coef_a, coef_b, coef_c = meshing_coefficients(points, normals, pair)
    amp = np.hypot(coef_b, coef_c)
    base = np.arctan2(coef_c, coef_b)
    with np.errstate(invalid="ignore"):
        half = np.arccos(-coef_a / amp)
    roots = np.stack([base + half, base - half], -1)
    rotated = np.einsum("...kij,...j->...ki", rot_z(roots), points)
    score = _pinion_side_distance(rotated, pair.pinion_axis_point, pair.pinion_axis)
    pick = np.argmin(score, axis=-1)
    psi = np.take_along_axis(roots, pick[..., None], -1)[..., 0]
    if reference is None:
        finite = psi[np.isfinite(psi)]
        reference = float(np.angle(np.mean(np.exp(1j * finite)))) if finite.size else 0.0
    return reference + (psi - reference + np.pi) % (2 * np.pi) - np.pi


def contact_ratio(psi: np.ndarray, gear_teeth: int) -> float:
    """Spread of the contact angle over the flank divided by the angular pitch."""
    finite = psi[np.isfinite(psi)]
    if finite.size < 2:
        raise BadInput("no point of the gear flank meshes with the pinion: check "
                       "pair.shaft_angle_deg, pair.offset_mm and the cone angles")
    return float((finite.max() - finite.min()) / (2 * np.pi / gear_teeth))
