"""The topography grid (reconstruct.topography): fixed points over physical axes, values of
the reconstructed surface, points outside the measured area left out."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.reconstruct.helpers import simulated_scan
from tests.reconstruct.test_pipeline import _scans
from toothscan.geometry.errors import BadInput
from toothscan.geometry.flank import nominal_flank
from toothscan.geometry.planning import contact_line_plan
from toothscan.reconstruct.pipeline import build_surface
from toothscan.reconstruct.topography import (
    FlankAxes,
    GridSpec,
    locate,
    reference_axes,
    topography,
)
from toothscan.simulator.instrument import SimInstrument, Timing


def test_grid_points_depend_on_the_spec_alone():
    face, profile = GridSpec().levels()
    assert np.allclose(face, np.linspace(-0.8, 0.8, 9))
    assert np.allclose(profile, np.linspace(-0.8, 0.8, 5))
    face, profile = GridSpec(15, 15, 0.05, 0.2).levels()
    assert face[0] == pytest.approx(-0.9) and profile[-1] == pytest.approx(0.6)
    for bad in ({"n_face": 1}, {"n_profile": 52}, {"margin_face": 0.5}, {"n_face": 3.0}):
        with pytest.raises(BadInput):
            GridSpec(**bad)


def test_axes_are_arc_lengths_on_the_reference(worn):
    axes = FlankAxes.of(lambda f, p: worn.evaluate(f, p)[0])
    # the synthetic patch is 40 x 10 mm in (x, y), gently curved: arc length a bit more
    assert 40.0 < axes.face_width < 40.2 and 10.0 < axes.profile_length < 10.1
    assert axes.face(np.array(-1.0)) == 0.0 and axes.profile(np.array(-1.0)) == 0.0
    assert np.all(np.diff(axes.face_mm) > 0)
    # along a circle of radius R the arc length is exact: R * angle
    r = 30.0
    circle = FlankAxes.of(lambda f, p: np.stack([r * np.cos(f), r * np.sin(f), 10 * p], -1))
    assert circle.face_width == pytest.approx(2 * r, rel=1e-4)


def test_the_grid_reads_the_planted_deviation(worn):
    build, _ = _scans(worn, sigma=0.0)
    res = build_surface(build, 1.0, worn)
    topo = topography(res, worn, GridSpec(9, 5))
    ff, pp = np.meshgrid(topo.face, topo.profile)
    truth = worn.displacement(ff, pp) * 1e3
    ok = topo.measured
    assert ok.sum() >= 40
    error = np.abs(topo.values_um - truth)
    # far from the wear patches (no wear within 0.25 in face and profile) the model is exact;
    # next to their steep edges its smooth base fit is off by up to 1.5 µm
    near = [worn.wear_depth(ff + df, pp + dp) for df in (-0.25, 0, 0.25)
            for dp in (-0.25, 0, 0.25)]
    clear = ok & (np.max(near, axis=0) == 0)
    assert clear.sum() >= 12 and error[clear].max() < 0.1
    assert error[ok].max() < 2.0
    # the scan's lines run from face -0.85 to 0.85: a grid at face ±0.95 is not measured
    wide = topography(res, worn, GridSpec(9, 5, margin_face=0.025))
    assert not wide.measured[:, [0, -1]].any() and wide.measured[:, 1:-1].all()


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000), st.floats(0.01, 0.98), st.floats(0.01, 0.98))
def test_locate_finds_the_triangle_of_a_point(worn_result_for_locate, k, a, b):
    res = worn_result_for_locate
    faces = res.comp.faces
    t = faces[k % len(faces)]
    w = np.array([1 - a * (1 - b) - a * b, a * (1 - b), a * b])
    xy = np.column_stack([res.deviation.face, res.deviation.profile])
    q = w @ xy[t]
    tri, bary = locate(res, q[:1], q[1:])
    assert tri[0] >= 0
    assert np.allclose(bary[0] @ xy[faces[tri[0]]], q, atol=1e-12)
    assert np.all(bary[0] >= -1e-9)


@pytest.fixture(scope="module")
def worn_result_for_locate(worn):
    build, _ = _scans(worn, sigma=0.0)
    return build_surface(build, 1.0, worn)


def test_outside_points_are_not_located(worn_result_for_locate):
    tri, bary = locate(worn_result_for_locate, np.array([1.5, 0.0]), np.array([0.0, 1.5]))
    assert np.all(tri == -1) and np.isnan(bary).all()


def test_two_runs_of_one_part_agree_within_the_noise(hypoid):
    """The severely worn convex flank scanned twice (new noise on each scan), and once with
    another plan (21 lines instead of 17): the same grid points, and values within three
    standard deviations of the difference of two noisy readings at every point."""
    flank = nominal_flank(hypoid, "gear", "convex")
    sim = SimInstrument(hypoid, "severe", seed=1, noise_um=0.3, probe_radius=1.0,
                        timing=Timing(accel=None))
    sim.home()
    p17 = contact_line_plan(hypoid, "convex", lines=17, points=31)
    p21 = contact_line_plan(hypoid, "convex", lines=21, points=31)
    grids = [topography(build_surface(simulated_scan(sim, plan.lines), 1.0, flank), flank)
             for plan in (p17, p17, p21)]
    first, again, other = grids
    assert np.array_equal(first.face_mm, other.face_mm)
    assert np.array_equal(first.profile_mm, other.profile_mm)
    bound = 3 * np.sqrt(2) * 0.3
    for grid in (again, other):
        both = first.measured & grid.measured
        assert both.sum() >= 40
        assert np.abs(first.values_um - grid.values_um)[both].max() <= bound
    axes = reference_axes(build_surface(simulated_scan(sim, p17.lines), 1.0, flank), flank)
    assert first.face_mm == pytest.approx(axes.face(first.face))
