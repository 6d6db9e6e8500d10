"""The blank in the axial plane of its member, and the normalized (face, profile) coordinates.

Axial plane: L = coordinate along the member axis (the member frame's z, mm), R = distance
from the axis (mm). The member's cones have their apexes on the axis at L = apex ("apex
beyond crossing point") and open toward -L: the pitch cone is R = (apex_p - L) tan(delta).

(face, profile) are exact closed-form coordinates: for face f the cone distance along the
pitch generatrix is A = A_m + f F / 2; the line through that pitch point perpendicular to the
generatrix meets the root cone at profile = -1 and the face (tip) cone at profile = +1, and
profile is linear in between. So face = -1 is the toe, +1 the heel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from toothscan.geometry.design import Blank


@dataclass(frozen=True)
class AxialMap:
    """Closed-form map between (face, profile) and the axial plane (L, R) of one member."""

    blank: Blank

    def _cone_offsets(self, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Signed distances t_root(A), t_face(A) along the pitch-normal line at cone distance A."""
        b = self.blank
        d = b.pitch_angle
        pr, pz = a * np.sin(d), b.pitch_apex - a * np.cos(d)

        def offset(angle: float, apex: float) -> np.ndarray:
            num = np.cos(angle) * pr + np.sin(angle) * (pz - apex)
            return -num / np.cos(d - angle)

        return offset(b.root_angle, b.root_apex), offset(b.face_angle, b.face_apex)

    def to_axial(self, face: np.ndarray, profile: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(face, profile) -> (L, R) in mm."""
        b = self.blank
        face, profile = np.broadcast_arrays(np.asarray(face, float), np.asarray(profile, float))
        a = b.mean_cone_distance + 0.5 * b.face_width * face
        t_root, t_face = self._cone_offsets(a)
        t = t_root + 0.5 * (profile + 1.0) * (t_face - t_root)
        d = b.pitch_angle
        r = a * np.sin(d) + t * np.cos(d)
        ell = b.pitch_apex - a * np.cos(d) + t * np.sin(d)
        return ell, r

    def from_axial(self, ell: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(L, R) in mm -> (face, profile)."""
        b = self.blank
        d = b.pitch_angle
        dz = np.asarray(ell, float) - b.pitch_apex
        r = np.asarray(r, float)
        a = r * np.sin(d) - dz * np.cos(d)
        t = r * np.cos(d) + dz * np.sin(d)
        t_root, t_face = self._cone_offsets(a)
        face = (a - b.mean_cone_distance) / (0.5 * b.face_width)
        profile = 2.0 * (t - t_root) / (t_face - t_root) - 1.0
        return face, profile

    def tooth_height(self) -> float:
        """Largest root-to-tip height over the face width, mm."""
        a = np.array([self.blank.inner_cone_distance, self.blank.outer_cone_distance])
        t_root, t_face = self._cone_offsets(a)
        return float(np.max(t_face - t_root))

    def outline(self, n: int = 50) -> tuple[np.ndarray, np.ndarray]:
        """Closed outline of the working flank region in the axial plane: (L, R) arrays."""
        s = np.linspace(-1.0, 1.0, n)
        one = np.ones(n)
        face = np.concatenate([s, one, s[::-1], -one])
        profile = np.concatenate([-one, s, one, s[::-1]])
        return self.to_axial(face, profile)


def axial_coordinates(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Member-frame points (..., 3) -> (L, R): axial coordinate and distance from the z axis."""
    points = np.asarray(points, float)
    return points[..., 2], np.hypot(points[..., 0], points[..., 1])
