"""Triangulation between scan lines and inertia normals (docs/reconstruction.md §4.2, §4.3)."""

from __future__ import annotations

import numpy as np
import pytest

from toothscan.reconstruct.mesh import (
    _min_angle,
    beyond_boundary,
    boundary_edges,
    closest_points_on_mesh,
    face_geometry,
    inertia_normals,
    triangulate_lines,
)


def _grid_offsets(n: int, m: int) -> np.ndarray:
    return np.arange(n + 1) * m


def test_every_point_once_no_degenerate_or_flipped(worn):
    f, p = worn.lines(17, 31)
    scan = worn.scan(f, p, 1.0, sigma=3e-4, seed=3)
    faces = triangulate_lines(scan.centres, scan.offsets)
    n, m = 17, 31
    assert faces.shape == ((n - 1) * (2 * m - 2), 3)
    assert np.array_equal(np.unique(faces), np.arange(n * m))
    nrm, area, _ = face_geometry(scan.centres, faces)
    a, b, c = (scan.centres[faces[:, k]] for k in range(3))
    assert _min_angle(a, b, c).min() > np.radians(3)
    assert area.min() > 0
    # one orientation everywhere: (along profile, +y) x (along face, -x) = +z
    assert np.all(nrm @ np.array([0, 0, 1.0]) > 0.9)
    # each strip triangle uses two adjacent lines
    line = np.repeat(np.arange(n), m)[faces]
    assert np.all(line.max(axis=1) - line.min(axis=1) == 1)


def test_lines_of_different_lengths():
    rng = np.random.default_rng(0)
    counts = [9, 12, 7, 10, 15]
    pts = np.concatenate([np.c_[np.linspace(0, 10, c), np.full(c, 2.0 * k),
                                rng.normal(0, 1e-3, c)] for k, c in enumerate(counts)])
    off = np.r_[0, np.cumsum(counts)]
    faces = triangulate_lines(pts, off)
    assert len(faces) == sum(a + b - 2 for a, b in zip(counts[:-1], counts[1:], strict=True))
    assert np.array_equal(np.unique(faces), np.arange(off[-1]))
    nrm, _, _ = face_geometry(pts, faces)
    assert np.all(nrm[:, 2] > 0.99)


def _sphere(radius: float, n: int, m: int, span: float):
    th = np.linspace(-span, span, m)
    ph = np.linspace(-span, span, n)
    t, q = np.meshgrid(th, ph)
    pts = radius * np.stack([np.sin(t) * np.cos(q), np.sin(q), np.cos(t) * np.cos(q)], -1)
    pts = pts.reshape(-1, 3)
    return pts, pts / radius


def _cylinder(radius: float, n: int, m: int, span: float):
    th = np.linspace(-span, span, m)
    y = np.linspace(-5, 5, n)
    t, yy = np.meshgrid(th, y)
    pts = np.stack([radius * np.sin(t), yy, radius * np.cos(t)], -1).reshape(-1, 3)
    nrm = np.stack([np.sin(t), 0 * t, np.cos(t)], -1).reshape(-1, 3)
    return pts, nrm


@pytest.mark.parametrize("exact", [False, True])
@pytest.mark.parametrize("surface", [_sphere, _cylinder])
def test_inertia_normals_match_analytic(surface, exact):
    n, m = 21, 25
    pts, true = surface(60.0, n, m, 0.1)
    faces = triangulate_lines(pts, _grid_offsets(n, m))
    normals = inertia_normals(pts, faces, orient=true, exact=exact)
    interior = np.zeros((n, m), dtype=bool)
    interior[1:-1, 1:-1] = True
    err = np.arccos(np.clip(np.einsum("ij,ij->i", normals, true), -1, 1))
    assert err.reshape(n, m)[interior].max() < 1e-4
    assert np.allclose(np.linalg.norm(normals, axis=1), 1.0)


def test_exact_moment_is_defined_at_corners():
    pts, true = _sphere(60.0, 6, 6, 0.1)
    faces = triangulate_lines(pts, _grid_offsets(6, 6))
    normals = inertia_normals(pts, faces, orient=true, exact=True)
    err = np.arccos(np.clip(np.einsum("ij,ij->i", normals, true), -1, 1))
    assert err.max() < 0.05  # one-sided fans: first order in spacing / radius


def test_closest_points_on_mesh_barycentric():
    x, y = np.meshgrid(np.linspace(0, 10, 11), np.linspace(0, 8, 5))
    pts = np.c_[x.ravel(), y.ravel(), 0.01 * x.ravel()]
    faces = triangulate_lines(pts, _grid_offsets(5, 11))
    q = np.array([[3.3, 2.7, 1.0], [7.1, 5.5, -2.0]])
    foot, dist, face, bary = closest_points_on_mesh(pts, faces, q)
    plane_n = np.array([-0.01, 0, 1]) / np.hypot(0.01, 1)
    expect = q - np.outer((q - pts[0]) @ plane_n, plane_n)
    assert np.allclose(foot, expect, atol=1e-12)
    assert np.allclose(dist, np.abs((q - pts[0]) @ plane_n))
    assert np.allclose((bary[:, :, None] * pts[faces[face]]).sum(axis=1), foot)


def test_beyond_boundary():
    """Over the mesh (inner triangle, inner edge, inner vertex, just above the boundary): 0;
    beyond a boundary edge or corner: the distance in the tangent plane."""
    x, y = np.meshgrid(np.linspace(0, 10, 11), np.linspace(0, 8, 5))
    pts = np.c_[x.ravel(), y.ravel(), np.zeros(x.size)]
    faces = triangulate_lines(pts, _grid_offsets(5, 11))
    assert len(boundary_edges(faces)) == 2 * (10 + 4)
    q = np.array([[3.3, 2.7, 1.0], [3.0, 2.5, 0.5], [3.0, 2.0, -0.5], [0.0, 4.0, 0.3],
                  [-0.25, 4.0, 0.1], [5.5, 8.5, -0.2], [-0.3, -0.4, 0.0]])
    foot, _, face, bary = closest_points_on_mesh(pts, faces, q)
    beyond = beyond_boundary(pts, faces, q, foot, face, bary)
    assert np.allclose(beyond, [0, 0, 0, 0, 0.25, 0.5, 0.5], atol=1e-12)


def test_real_contact_line_strips(hypoid):
    """The 6 x 37 gear's 17 x 31 contact-line plan: every point once, no sliver, no flip."""
    from toothscan.geometry.planning import contact_line_plan

    plan = contact_line_plan(hypoid, "convex", lines=17, points=31, probe_radius=1.0)
    pts = np.concatenate([ln.points for ln in plan.lines])
    nominal = np.concatenate([ln.normals for ln in plan.lines])
    off = np.r_[0, np.cumsum([len(ln.points) for ln in plan.lines])]
    faces = triangulate_lines(pts, off)
    assert np.array_equal(np.unique(faces), np.arange(len(pts)))
    nrm, area, _ = face_geometry(pts, faces)
    a, b, c = (pts[faces[:, k]] for k in range(3))
    assert _min_angle(a, b, c).min() > np.radians(1) and area.min() > 0
    dots = np.einsum("ij,ij->i", nrm, nominal[faces].mean(axis=1))
    assert np.all(np.abs(dots) > 0.9) and (np.all(dots > 0) or np.all(dots < 0))
