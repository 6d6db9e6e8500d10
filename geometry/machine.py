"""Head-cutter surface and the cradle-type generator: cutter -> cradle -> machine -> work.

Sign convention (fixed here, tested in tests/geometry/test_machine.py):

* Cutter frame S_t: z_t is the cutter axis. The straight blade with point radius r_p and
  blade angle alpha gives r_t(s, theta) = [rho cos theta, rho sin theta, -s cos alpha] with
  rho = r_p + s sin alpha for the outside blade (concave flank) and r_p - s sin alpha for the
  inside blade (convex flank); s >= 0 runs from the blade tip up the blade. The normal out of
  the work material is [-cos a cos t, -cos a sin t, -sin a] (concave) and
  [cos a cos t, cos a sin t, -sin a] (convex).
* Machine frame S_m: z_m is the cradle axis; the cradle plane z_m = 0 holds the blade tips and
  the work's root line, which lies along +x_m from the machine centre (origin). The work body
  is at z_m > 0, the cutter body at z_m < 0. The cutter centre sits on the cradle at
  (S_r cos q, S_r sin q, 0); tilt i and swivel j turn the cutter about its centre by
  Rz(j) Rx(i) Rz(-j). The cradle turns by phi about +z_m.
* Work: its axis u = (cos gamma_m, 0, sin gamma_m) (from the root apex into the body) passes
  through the root apex a = dX_D u + dE_m y_m + dX_B z_m (all 0 in first-order settings). The
  work turns by psi about +u; generation rolls phi = R_a psi (R_a cradle per work angle).
* Member frame S_w: z_w points from the body toward the apex (z_w = -u), x_m maps to
  (sin g, 0, -cos g), y_m to -y_w; the root apex is at z_w = root apex beyond crossing point.
* Hand: a right-hand member uses the settings as given; a left-hand member is the mirror
  image (y -> -y), realised by negating q, the swivel, the tilt and the blank offset.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from toothscan.geometry.design import Blank, Settings


def rot_z(angle: np.ndarray | float) -> np.ndarray:
    """Rotation matrices about z, shape (..., 3, 3)."""
    c, s = np.cos(angle), np.sin(angle)
    z, o = np.zeros_like(c), np.ones_like(c)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)],
                    -2)


def turn_z(v: np.ndarray, angle: np.ndarray | float) -> np.ndarray:
    """Vectors (..., 3) turned about z by angles (...,), without building matrices."""
    c, s = np.cos(angle), np.sin(angle)
    x, y = v[..., 0], v[..., 1]
    return np.stack([c * x - s * y, s * x + c * y, np.broadcast_to(v[..., 2], np.shape(c * x))],
                    -1)


def skew(w: np.ndarray) -> np.ndarray:
    """The matrix K of w x: w x v = v @ K.T for vectors v (..., 3) (one matrix product,
    much faster than np.cross for a fixed w)."""
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def turn_axis(v: np.ndarray, axis: np.ndarray, angle: np.ndarray | float) -> np.ndarray:
    """Vectors (..., 3) turned about a fixed unit axis by angles (...,) (Rodrigues)."""
    c, s = np.cos(angle)[..., None], np.sin(angle)[..., None]
    return v * c + (v @ skew(axis).T) * s + np.outer(v @ axis, axis).reshape(v.shape) * (1 - c)


def rot_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


@dataclass(frozen=True)
class Machine:
    """One flank's cutter on a cradle-type generator, with the member it cuts."""

    blank: Blank
    settings: Settings
    side: str  # 'concave' (outside blade) or 'convex' (inside blade)

    @property
    def generated(self) -> bool:
        return self.blank.method == "generated"

    @property
    def blade_sign(self) -> float:
        return 1.0 if self.side == "concave" else -1.0

    @property
    def hand(self) -> float:
        return self.blank.hand_sign

    @cached_property
    def cutter_centre(self) -> np.ndarray:
        s = self.settings
        q = self.hand * s.cradle_angle
        return np.array([s.radial_setting * np.cos(q), s.radial_setting * np.sin(q), 0.0])

    @cached_property
    def cutter_rotation(self) -> np.ndarray:
        s = self.settings
        j, i = self.hand * s.swivel, self.hand * s.tilt
        return rot_z(j) @ rot_x(i) @ rot_z(-j)

    @cached_property
    def work_axis(self) -> np.ndarray:
        g = self.settings.machine_root_angle
        return np.array([np.cos(g), 0.0, np.sin(g)])

    @cached_property
    def root_apex_machine(self) -> np.ndarray:
        s = self.settings
        return (s.machine_center_to_back * self.work_axis
                + np.array([0.0, self.hand * s.blank_offset, s.sliding_base]))

    @cached_property
    def apex_velocity(self) -> np.ndarray:
        """u x a: the velocity term of the offset work axis, per unit work rate."""
        return np.cross(self.work_axis, self.root_apex_machine)

    @cached_property
    def machine_to_member(self) -> np.ndarray:
        """Rotation B taking machine axes to member axes at work angle 0."""
        g = self.settings.machine_root_angle
        return np.array([
            [np.sin(g), 0.0, -np.cos(g)],
            [0.0, -1.0, 0.0],
            [-np.cos(g), 0.0, -np.sin(g)],
        ])

    # --- cutter surface -------------------------------------------------------------------

    def blade(self, s: np.ndarray, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cutter-frame point r_t, d r_t / d s and normal out of the material, each (..., 3)."""
        st = self.settings
        a, k = st.blade_angle, self.blade_sign
        c, sn = np.cos(theta), np.sin(theta)
        rho = st.cutter_point_radius + k * s * np.sin(a)
        r = np.stack([rho * c, rho * sn, -s * np.cos(a)], -1)
        dr = np.stack([k * np.sin(a) * c, k * np.sin(a) * sn, -np.cos(a) * np.ones_like(c)], -1)
        n = np.stack([-k * np.cos(a) * c, -k * np.cos(a) * sn, -np.sin(a) * np.ones_like(c)], -1)
        return r, dr, n

    def mean_theta(self) -> float:
        """Cutter angle theta at which the blade passes the mean root-line point (A_m, 0, 0)."""
        m = np.array([self.blank.mean_cone_distance, 0.0, 0.0]) - self.cutter_centre
        local = self.cutter_rotation.T @ m
        return float(np.arctan2(local[1], local[0]))

    # --- the flank in the member frame --------------------------------------------------

    def _to_member(self, r_m: np.ndarray, n_m: np.ndarray, psi: np.ndarray | None
                   ) -> tuple[np.ndarray, np.ndarray]:
        """Machine frame -> member frame with the work turned by psi (None: not turned)."""
        bm = self.machine_to_member.T
        rel = r_m - self.root_apex_machine
        if psi is not None:
            psi = np.broadcast_to(np.asarray(psi, float), r_m.shape[:-1])
            rel = turn_axis(rel, self.work_axis, -psi)
            n_m = turn_axis(n_m, self.work_axis, -psi)
        return rel @ bm + np.array([0.0, 0.0, self.blank.root_apex]), n_m @ bm

    def formate(self, s: np.ndarray, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Formate (non-generated) flank: the cutter surface placed by the settings."""
        r_t, _, n_t = self.blade(s, theta)
        rot = self.cutter_rotation
        r_m = r_t @ rot.T + self.cutter_centre
        n_m = n_t @ rot.T
        return self._to_member(r_m, n_m, None)

    def relative_velocity(self, r_m: np.ndarray) -> np.ndarray:
        """Velocity of the cutter point relative to the work, machine frame, per unit work rate."""
        u = self.work_axis
        w = self.settings.ratio_of_roll * np.array([0.0, 0.0, 1.0]) - u
        return r_m @ skew(w).T + self.apex_velocity

    def generating_contact(self, theta: np.ndarray, phi: np.ndarray
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Machine-frame point and normal of the cutter where n . v = 0, and the blade s.

        For the straight blade n does not depend on s and v is affine in s, so the equation
        of meshing gives s in closed form.
        """
        theta, phi = np.broadcast_arrays(np.asarray(theta, float), np.asarray(phi, float))
        zero = np.zeros_like(theta)
        r0_t, dr_t, n_t = self.blade(zero, theta)
        rot = self.cutter_rotation.T
        r0 = turn_z(r0_t @ rot + self.cutter_centre, phi)
        r1 = turn_z(dr_t @ rot, phi)
        n = turn_z(n_t @ rot, phi)
        u = self.work_axis
        w = self.settings.ratio_of_roll * np.array([0.0, 0.0, 1.0]) - u
        kw = skew(w).T
        c0 = np.einsum("...i,...i->...", n, r0 @ kw + self.apex_velocity)
        c1 = np.einsum("...i,...i->...", n, r1 @ kw)
        s = -c0 / c1
        return r0 + s[..., None] * r1, n, s

    def generated_flank(self, theta: np.ndarray, phi: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Generated flank point, normal (member frame) and blade s at (theta, cradle angle phi)."""
        r_m, n_m, s = self.generating_contact(theta, phi)
        psi = np.asarray(phi, float) / self.settings.ratio_of_roll
        r_w, n_w = self._to_member(r_m, n_m, psi)
        return r_w, n_w, s

    def meshing_residual(self, theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
        """|n . v| / |v| at generated points (0 up to round-off)."""
        r_m, n_m, _ = self.generating_contact(theta, phi)
        v = self.relative_velocity(r_m)
        return np.abs(np.einsum("...i,...i->...", n_m, v)) / np.linalg.norm(v, axis=-1)

    def surface(self, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Flank point, normal and blade s over the surface parameters (a, b).

        Formate: (a, b) = (s, theta); generated: (a, b) = (theta, phi).
        """
        if self.generated:
            return self.generated_flank(a, b)
        r, n = self.formate(a, b)
        return r, n, np.asarray(a, float) * np.ones(r.shape[:-1])
