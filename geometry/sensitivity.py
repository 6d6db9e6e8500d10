"""Settings <-> flank sensitivity: how the flank moves along its normal when one basic machine
setting or cutter datum changes.

:func:`sensitivity` gives the matrix S (N points x k variables): S[i, j] is the normal
displacement of the flank (mm, > 0 adds material: the flank moves out of the material along
its normal) at point i per unit change of variable j (per mm, per degree, per unit of ratio of
roll; see :mod:`geometry.variables`). It is analytic: the flank point at fixed surface
parameters moves by dr/dx when a setting x changes, and only its component n . dr/dx along
the unit normal n moves the surface (any motion along the surface, including the change of the
generated point's blade position s, is tangent to it). With the chain of
:mod:`geometry.machine` (cutter frame t, cradle, machine frame m, member frame w;
v = R_c r_t the blade point relative to the cutter centre C, n_c = R_c n_t, R_phi the cradle
turn, a the root apex in the machine frame, B the machine-to-member rotation, u the work axis,
psi = phi / R_a the work turn of a generated flank):

    radial setting S_r      n_c . (cos q, sin q, 0)
    cradle angle q          S_r n_c . (-sin q, cos q, 0)
    point radius r_p        -k cos(alpha)            (k = +1 outside blade / concave, -1 inside)
    blade angle alpha       -s                       (the blade turns about its tip)
    tilt i                  n_c . (w x v)            w = Rz(j) x: the tilt axis
    swivel j                n_c . (z x v - R_c (z x r_t))
    centre to back dX_D     -n_m . u
    blank offset dE_m       -n_m . y_m
    sliding base dX_B       -n_m . z_m
    machine root angle g    (B n_m) . (B' (r_m - a)) - n_m . (dX_D u')
    ratio of roll R_a       -(phi / R_a^2) n_w . (z_w x r_w)    (generated members)

times the hand sign where the mirror image negates the setting (cradle angle, tilt, swivel,
blank offset) and pi/180 for the angles given in degrees. :func:`finite_differences` is the
independent check: it regenerates the whole flank (:class:`geometry.flank.NominalFlank`) with
each setting moved by +-h and takes the signed distance of the design flank's points from it;
:func:`check_sensitivity` compares the two.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from toothscan.geometry.flank import NominalFlank
from toothscan.geometry.machine import Machine, turn_z
from toothscan.geometry.variables import variable

# Finite-difference steps in operator units: about 1 µm of flank motion each.
FD_STEPS = {"mm": 1e-3, "deg": 1e-3, "ratio": 1e-5}
HANDED = ("cradle_angle", "tilt", "swivel", "blank_offset")


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("...i,...i->...", a, b)


class ChainPoint(NamedTuple):
    """The machine chain at N flank points (machine frame m unless said): blade parameters s,
    theta and cradle angle phi (N,); blade point r_t and normal n_t (cutter frame); v = R_c r_t
    and n_c = R_c n_t (cradle frame, before the cradle turn); r_m, n_m; member point r_w and
    normal n_w (N, 3)."""

    s: np.ndarray
    theta: np.ndarray
    phi: np.ndarray
    r_t: np.ndarray
    n_t: np.ndarray
    v: np.ndarray
    n_c: np.ndarray
    r_m: np.ndarray
    n_m: np.ndarray
    r_w: np.ndarray
    n_w: np.ndarray


def chain_point(machine: Machine, params: np.ndarray) -> ChainPoint:
    """The chain at surface parameters (N, 2): (s, theta) Formate, (theta, phi) generated."""
    a, b = np.asarray(params, float).T
    if machine.generated:
        theta, phi = a, b
        _, _, s = machine.generating_contact(theta, phi)
    else:
        s, theta, phi = a, b, np.zeros_like(a)
    r_t, _, n_t = machine.blade(s, theta)
    rc = machine.cutter_rotation
    v, n_c = r_t @ rc.T, n_t @ rc.T
    r_m, n_m = turn_z(v + machine.cutter_centre, phi), turn_z(n_c, phi)
    r_w, n_w, _ = machine.surface(a, b)
    return ChainPoint(s, theta, phi, r_t, n_t, v, n_c, r_m, n_m, r_w, n_w)


def _column(machine: Machine, c: ChainPoint, name: str) -> np.ndarray:
    """Normal displacement, mm per internal unit (mm, rad, ratio) of ``name``."""
    st = machine.settings
    q = machine.hand * st.cradle_angle
    z = np.array([0.0, 0.0, 1.0])
    g = st.machine_root_angle
    if name == "radial_setting":
        return _dot(c.n_c, np.array([np.cos(q), np.sin(q), 0.0]))
    if name == "cradle_angle":
        return st.radial_setting * _dot(c.n_c, np.array([-np.sin(q), np.cos(q), 0.0]))
    if name == "cutter_point_radius":
        return np.full(len(c.s), -machine.blade_sign * np.cos(st.blade_angle))
    if name == "blade_angle":
        return -c.s
    if name == "tilt":
        j = machine.hand * st.swivel
        return _dot(c.n_c, np.cross(np.array([np.cos(j), np.sin(j), 0.0]), c.v))
    if name == "swivel":
        turned = np.cross(z, c.r_t) @ machine.cutter_rotation.T
        return _dot(c.n_c, np.cross(z, c.v) - turned)
    if name == "machine_center_to_back":
        return -_dot(c.n_m, machine.work_axis)
    if name == "blank_offset":
        return -c.n_m[:, 1]
    if name == "sliding_base":
        return -c.n_m[:, 2]
    if name == "machine_root_angle":
        b_prime = np.array([[np.cos(g), 0.0, np.sin(g)], [0.0, 0.0, 0.0],
                            [np.sin(g), 0.0, -np.cos(g)]])
        rel = c.r_m - machine.root_apex_machine
        u_prime = np.array([-np.sin(g), 0.0, np.cos(g)])
        bn = c.n_m @ machine.machine_to_member.T
        return (_dot(bn, rel @ b_prime.T)
                - st.machine_center_to_back * _dot(c.n_m, u_prime))
    if name == "ratio_of_roll":
        ra = st.ratio_of_roll
        return -(c.phi / ra**2) * _dot(c.n_w, np.cross(z, c.r_w))
    raise ValueError(name)


def sensitivity(machine: Machine, params: np.ndarray, names: Sequence[str]) -> np.ndarray:
    """Analytic sensitivity (N, k): normal flank displacement, mm per operator unit of each
    variable (mm, degree, ratio), at the surface parameters (N, 2) of the flank points."""
    c = chain_point(machine, params)
    cols = []
    for name in names:
        v = variable(name)
        col = _column(machine, c, name) * v.to_internal
        cols.append(machine.hand * col if name in HANDED else col)
    return np.stack(cols, axis=1)


def flank_sensitivity(flank: NominalFlank, face: np.ndarray, profile: np.ndarray,
                      names: Sequence[str]) -> np.ndarray:
    """:func:`sensitivity` at flank coordinates (face, profile) (N,) of ``flank``."""
    params = flank.parameters(np.asarray(face, float), np.asarray(profile, float))
    return sensitivity(flank.machine, params, names)


def moved(machine: Machine, name: str, delta: float) -> Machine:
    """The machine with setting ``name`` changed by ``delta`` operator units."""
    v = variable(name)
    old = getattr(machine.settings, name)
    settings = dataclasses.replace(machine.settings, **{name: old + delta * v.to_internal})
    return Machine(machine.blank, settings, machine.side)


def finite_differences(flank: NominalFlank, points: np.ndarray, names: Sequence[str]
                       ) -> np.ndarray:
    """Central differences (N, k) of the normal flank displacement at the flank's own points
    (N, 3): for each variable the whole flank is regenerated with the setting moved by
    +-h (:data:`FD_STEPS`) and the points' signed distance from it taken (a flank that moves
    out of the material leaves the points inside it, at negative distance)."""
    cols = []
    for name in names:
        h = FD_STEPS[variable(name).unit]
        dist = [NominalFlank(moved(flank.machine, name, sign * h)).project(points).distance
                for sign in (1.0, -1.0)]
        cols.append(-(dist[0] - dist[1]) / (2.0 * h))
    return np.stack(cols, axis=1)


class SensitivityCheck(NamedTuple):
    """Analytic and finite-difference columns at the sample points, and per variable the
    largest difference as a fraction of the largest column (max |entry| over all columns)."""

    analytic: np.ndarray
    finite: np.ndarray
    error: dict[str, float]


def check_sensitivity(flank: NominalFlank, face: np.ndarray, profile: np.ndarray,
                      names: Sequence[str]) -> SensitivityCheck:
    """Compare :func:`flank_sensitivity` with :func:`finite_differences` at (face, profile)."""
    points, _ = flank.evaluate(face, profile)
    analytic = flank_sensitivity(flank, face, profile, names)
    finite = finite_differences(flank, points, names)
    largest = float(np.max(np.abs(analytic)))
    err = np.max(np.abs(analytic - finite), axis=0) / largest
    return SensitivityCheck(analytic, finite, dict(zip(names, map(float, err), strict=True)))
