"""Ball probe: noise-free contacts are exact (centre at r from the true flank, on its normal)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from sim_standin import nearest_on, standin_gear

from toothscan.geometry.flank import nominal_flank
from toothscan.simulator.probe import touch
from toothscan.simulator.scenarios import SCENARIOS
from toothscan.simulator.truth import TrueFlank
from toothscan.simulator.wear import Deviation

FLANKS = standin_gear()


def true_flank(side="convex", scenario="pitted", seed=1):
    return TrueFlank(FLANKS[side], SCENARIOS[scenario].deviation(seed, side))


def targets(nominal, f, p, radius, tilt=0.0, offset=0.0, seed=0):
    """Probe-centre targets ``offset`` mm beyond the nominal offset point, approached along
    directions ``tilt`` rad off the nominal normal (in a random direction)."""
    P, N = nominal.evaluate(f, p)
    rng = np.random.default_rng(seed)
    side = rng.normal(size=N.shape)
    side -= np.einsum("ij,ij->i", side, N)[:, None] * N
    side /= np.linalg.norm(side, axis=1, keepdims=True)
    a = np.cos(tilt) * N + np.sin(tilt) * side
    return P + (radius + offset) * N, a


@pytest.mark.parametrize("side", ["concave", "convex"])
@pytest.mark.parametrize("radius", [0.5, 1.0, 3.0])
def test_noise_free_contact_is_exact(side, radius):
    true = true_flank(side)
    f, p = (x.ravel() for x in np.meshgrid(np.linspace(-1, 1, 9), np.linspace(-1, 1, 13)))
    c0, a = targets(true.nominal, f, p, radius, tilt=0.1, offset=0.05)
    con = touch(true, c0, a, radius)
    assert con.ok.all()
    # on the approach line
    assert np.abs(np.cross(con.centre - c0, a)).max() < 1e-9
    assert np.allclose(con.centre, c0 - con.travel[:, None] * a, atol=1e-9)
    # touching the true flank at the point its normal says
    S, n, _, _ = true.evaluate(con.face, con.profile)
    assert np.allclose(con.point, S, atol=1e-12)
    assert np.abs(con.centre - (S + radius * n)).max() < 1e-9
    for i in range(0, len(f), 9):
        dist, foot, fp = nearest_on(true, con.centre[i])
        assert abs(dist - radius) < 1e-6
        assert np.linalg.norm(foot - con.point[i]) < 1e-5
        assert np.allclose(fp, [con.face[i], con.profile[i]], atol=1e-5)


def test_no_deviation_gives_the_nominal_offset_point():
    true = TrueFlank(FLANKS["convex"], Deviation())
    f, p = np.linspace(-0.8, 0.8, 7), np.linspace(0.6, -0.6, 7)
    P, N = true.nominal.evaluate(f, p)
    c0, a = P + 1.5 * N + 0.3 * N, N
    con = touch(true, c0, a, 1.5)
    assert np.allclose(con.centre, P + 1.5 * N, atol=1e-10)
    assert np.allclose(con.travel, 0.3, atol=1e-10)
    # the stand-in is a sphere: the centre is R + r from the sphere's centre
    assert np.allclose(np.linalg.norm(con.centre - true.nominal.c, axis=1), 41.5, atol=1e-10)


def test_wear_moves_the_centre_along_the_normal_by_the_depth():
    true = true_flank("concave", "severe", seed=0)
    f, p = np.array([0.0, 0.3]), np.array([0.0, 0.1])
    P, N = true.nominal.evaluate(f, p)
    con = touch(true, P + N, N, 1.0)
    d = true.deviation.evaluate(f, p)[0]
    # to first order the centre moves by d along N (slopes are µm per mm: second order tiny)
    assert np.allclose(np.einsum("ij,ij->i", con.centre - (P + N), N), d, atol=1e-6)
    assert np.all(d < -1e-3)


def test_vectorized_equals_one_by_one():
    true = true_flank("convex")
    f, p = np.linspace(-0.9, 0.9, 6), np.linspace(-0.9, 0.9, 6)
    c0, a = targets(true.nominal, f, p, 1.0, tilt=0.2, seed=3)
    together = touch(true, c0, a, 1.0)
    for i in range(len(f)):
        alone = touch(true, c0[i:i + 1], a[i:i + 1], 1.0)
        assert np.allclose(alone.centre[0], together.centre[i], atol=1e-9)


@settings(max_examples=40, deadline=None)
@given(
    f=st.floats(-0.95, 0.95), p=st.floats(-0.95, 0.95), radius=st.floats(0.3, 3.0),
    tilt=st.floats(0.0, 0.3), offset=st.floats(-0.5, 1.0), side=st.sampled_from(["concave",
                                                                                "convex"]),
    seed=st.integers(0, 20),
)
def test_property_contact_touches_the_true_flank(f, p, radius, tilt, offset, side, seed):
    true = true_flank(side, "pitted", seed)
    c0, a = targets(true.nominal, np.array([f]), np.array([p]), radius, tilt, offset, seed)
    con = touch(true, c0, a, radius)
    assert con.ok[0]
    S, n, _, _ = true.evaluate(con.face, con.profile)
    assert np.linalg.norm(con.centre[0] - S[0] - radius * n[0]) < 1e-9
    assert np.linalg.norm(np.cross(con.centre[0] - c0[0], a[0])) < 1e-9
    dist, _, _ = nearest_on(true, con.centre[0])
    assert abs(dist - radius) < 1e-6


@pytest.mark.parametrize("side", ["concave", "convex"])
def test_exact_on_the_real_nominal_flank(hypoid, side):
    nominal = nominal_flank(hypoid, member="gear", side=side)
    true = TrueFlank(nominal, SCENARIOS["pitted"].deviation(3, side))
    f, p = (x.ravel() for x in np.meshgrid(np.linspace(-1, 1, 17), np.linspace(-1, 1, 31)))
    c0, a = targets(nominal, f, p, 1.0, tilt=0.05, offset=0.3)
    con = touch(true, c0, a, 1.0)
    assert con.ok.all()
    assert np.abs(np.cross(con.centre - c0, a)).max() < 1e-9
    for i in range(0, len(f), 41):
        dist, foot, _ = nearest_on(true, con.centre[i])
        assert abs(dist - 1.0) < 1e-6
        assert np.linalg.norm(foot - con.point[i]) < 1e-5
