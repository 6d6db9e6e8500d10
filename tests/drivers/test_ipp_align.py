"""Part alignment: the spec's Euler angles, both readings of the translation, the inputs."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from toothscan.drivers.ipp_align import (
    CONVENTIONS,
    CsyTransform,
    PartFrame,
    csy_arguments,
    euler_angles,
    euler_matrix,
    load_alignment,
)
from toothscan.drivers.ipp_options import parse_options
from toothscan.geometry.errors import BadInput

angles = st.tuples(st.floats(0, 180), st.floats(0, 360), st.floats(0, 360))


@given(angles)
def test_euler_angles_give_back_the_matrix(a):
    m = euler_matrix(*a)
    assert np.allclose(m @ m.T, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(m), 1)
    theta, psi, phi = euler_angles(m)
    assert 0 <= theta <= 180 and 0 <= psi < 360 and 0 <= phi < 360
    assert np.allclose(euler_matrix(theta, psi, phi), m, atol=1e-9)


@pytest.mark.parametrize("seed", range(20))
def test_any_rotation_has_euler_angles(seed):
    m = Rotation.random(random_state=seed).as_matrix()
    if seed % 4 == 0:  # theta 0 and 180: psi and phi are not separable
        m = Rotation.from_euler("zx", [seed * 17.0, 180 * (seed % 8 == 0)], degrees=True
                                ).as_matrix()
    assert np.allclose(euler_matrix(*euler_angles(m)), m, atol=1e-12)


@pytest.mark.parametrize("args, expected", [  # NIST's reference server, machine at (2, 3, 4)
    ((0, 0, 0, 0, 180, 0), (-2, -3, 4)), ((0, 0, 0, 0, 0, 180), (-2, -3, 4)),
    ((0, 0, 0, 0, 29, 151), (-2, -3, 4)), ((0, 0, 0, 180, 0, 0), (2, -3, -4)),
    ((5, 6, 7, 0, 0, 0), (7, 9, 11)), ((1, 0, 0, 90, 0, 0), (3, 4, -3)),
])
def test_the_nist_reading_reproduces_nists_recorded_positions(args, expected):
    """SetCsyTransformation.res of the NIST test suite (transcripts)."""
    csy = CsyTransform.from_arguments(args, "nist")
    assert np.allclose(csy.from_machine(np.array([2.0, 3.0, 4.0])), expected, atol=1e-9)


@pytest.mark.parametrize("convention", CONVENTIONS)
@given(origin=st.tuples(*[st.floats(-400, 400)] * 3), seed=st.integers(0, 1000))
def test_csy_arguments_make_part_coordinates_gear_coordinates(convention, origin, seed):
    rot = Rotation.random(random_state=seed).as_matrix()
    frame = PartFrame(np.array(origin), rot)
    csy = CsyTransform.from_arguments(csy_arguments(frame, convention), convention)
    gear = np.random.default_rng(seed).uniform(-200, 200, (5, 3))
    machine = frame.to_machine(gear)
    assert np.allclose(csy.from_machine(machine), gear, atol=1e-4)  # angles sent to 1e-6 deg
    assert np.allclose(csy.to_machine(gear), machine, atol=1e-4)
    assert np.allclose(frame.to_gear(machine), gear, atol=1e-9)


def test_the_two_readings_differ_unless_the_origin_is_zero():
    frame = PartFrame.from_axes([100, 20, 5], [0, 0, 1], [0, 1, 0])
    nist, origin = (csy_arguments(frame, c) for c in CONVENTIONS)
    assert nist[3:] == origin[3:] and not np.allclose(nist[:3], origin[:3])
    assert csy_arguments(PartFrame.identity(), "nist") == (0, 0, 0, 0, 0, 0)


def test_frames_from_axes_are_right_handed_and_orthonormal():
    frame = PartFrame.from_axes([1, 2, 3], [0, 0, 2], [1, 1, 0.5])
    r = frame.rotation
    assert np.allclose(r.T @ r, np.eye(3)) and np.isclose(np.linalg.det(r), 1)
    assert np.allclose(r[:, 2], [0, 0, 1]) and np.allclose(r[:, 0], [2**-0.5, 2**-0.5, 0])
    default = PartFrame.from_axes([0, 0, 0], [1, 0, 0])
    assert np.allclose(default.rotation[:, 0], [0, 1, 0])  # gear x along machine y
    for axis, xdir in (([0, 0, 0], None), ([0, 0, 1], [0, 0, 5])):
        with pytest.raises(BadInput):
            PartFrame.from_axes([0, 0, 0], axis, xdir)


def test_alignment_file_and_url_options(tmp_path):
    good = tmp_path / "align.toml"
    good.write_text("origin = [10.0, 20.0, 30.0]\naxis = [0, 0, 1]\nxdir = [0, 1, 0]\n")
    frame = load_alignment(good)
    assert np.allclose(frame.origin, [10, 20, 30]) and np.allclose(frame.rotation[:, 0],
                                                                     [0, 1, 0])
    _, _, options = parse_options(f"ipp://h:1?align={good}")
    assert np.allclose(options.frame.origin, frame.origin)
    _, _, options = parse_options("ipp://h:1?origin=1,2,3&axis=0,1,0")
    assert np.allclose(options.frame.rotation[:, 2], [0, 1, 0])
    for text, message in (("origin = [1, 2]\naxis = [0, 0, 1]\n", "three"),
                          ("axis = [0, 0, 1]\n", "missing origin"),
                          ("origin = [0, 0, 0]\naxis = [0, 0, 1]\nangle = 3\n", "unknown key"),
                          ("origin = [0,", "align")):
        bad = tmp_path / "bad.toml"
        bad.write_text(text)
        with pytest.raises(BadInput, match=message):
            load_alignment(bad)
    with pytest.raises(BadInput, match="No such file"):
        load_alignment(tmp_path / "none.toml")
    for url, message in ((f"ipp://h:1?align={good}&origin=1,2,3", "not both"),
                         ("ipp://h:1?origin=1,2,3", "needs origin"),
                         ("ipp://h:1?origin=1,2&axis=0,0,1", "three")):
        with pytest.raises(BadInput, match=message):
            parse_options(url)


def test_the_worked_example_of_the_docs():
    """docs/ipp-dme.md, Part alignment: the gear axis along machine y."""
    frame = PartFrame.from_axes([400, 250, -120], [0, 1, 0], [1, 0, 0])
    assert np.allclose(csy_arguments(frame, "nist"), (-400, -120, -250, 90, 180, 180))
    assert np.allclose(csy_arguments(frame, "origin"), (400, 250, -120, 90, 180, 180))
    machine = frame.to_machine(np.array([150.0, 0.0, -30.0]))
    assert np.allclose(machine, (550, 220, -120))
    csy = CsyTransform.from_arguments((-400, -120, -250, 90, 180, 180), "nist")
    assert np.allclose(csy.from_machine(machine), (150, 0, -30), atol=1e-9)
