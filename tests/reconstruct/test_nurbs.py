"""NURBS model: independent evaluation, fairing, local interpolation, model.json
(docs/reconstruction.md §4.5-§4.6)."""

from __future__ import annotations

import json

import numpy as np
from scipy.interpolate import BSpline, make_interp_spline

from toothscan.reconstruct.fairing import fair_surface, farin_fair_curve
from toothscan.reconstruct.local_interpolation import local_interpolation
from toothscan.reconstruct.nurbs import (
    Closest,
    NurbsSurface,
    averaged_knots,
    fit_grid,
    grid_parameters,
)


def de_boor(t: np.ndarray, c: np.ndarray, p: int, x: float) -> np.ndarray:
    """Direct de Boor evaluation of a clamped B-spline curve (independent reference)."""
    k = int(np.clip(np.searchsorted(t, x, side="right") - 1, p, len(c) - 1))
    d = [c[j + k - p].astype(float).copy() for j in range(p + 1)]
    for r in range(1, p + 1):
        for j in range(p, r - 1, -1):
            a = (x - t[j + k - p]) / (t[j + 1 + k - r] - t[j + k - p])
            d[j] = (1 - a) * d[j - 1] + a * d[j]
    return d[p]


def reference_point(data: dict, u: float, v: float) -> np.ndarray:
    """Evaluate a model.json surface by de Boor in homogeneous coordinates, v then u."""
    ctrl = np.asarray(data["control_points"])
    w = np.asarray(data["weights"])
    hom = np.concatenate([ctrl * w[..., None], w[..., None]], axis=-1)
    tv, tu = np.asarray(data["knots_v"]), np.asarray(data["knots_u"])
    rows = np.array([de_boor(tv, hom[i], data["degree_v"], v) for i in range(len(hom))])
    h = de_boor(tu, rows, data["degree_u"], u)
    return h[:3] / h[3]


def _random_surface(seed: int = 0) -> NurbsSurface:
    rng = np.random.default_rng(seed)
    nu, nv = 7, 6
    tu = averaged_knots(np.sort(np.r_[0, rng.uniform(0, 1, nu - 2), 1]), nu)
    tv = averaged_knots(np.sort(np.r_[0, rng.uniform(0, 1, nv - 2), 1]), nv)
    u, v = np.meshgrid(np.linspace(0, 10, nu), np.linspace(0, 5, nv), indexing="ij")
    ctrl = np.stack([u, v, rng.normal(0, 0.5, u.shape)], -1)
    return NurbsSurface(tu, tv, ctrl, rng.uniform(0.5, 2.0, (nu, nv)))


def test_rational_evaluation_matches_de_boor():
    surf = _random_surface()
    data = json.loads(json.dumps(surf.to_dict()))
    rng = np.random.default_rng(1)
    uv = np.r_[rng.uniform(0, 1, (40, 2)), [[0, 0], [1, 1], [0, 1], [1, 0]]]
    ref = np.array([reference_point(data, u, v) for u, v in uv])
    assert np.abs(surf.points(uv) - ref).max() < 1e-12


def test_model_json_layout_and_roundtrip():
    surf = _random_surface(2)
    data = surf.to_dict()
    assert data["type"] == "nurbs_surface" and data["degree_u"] == data["degree_v"] == 3
    nu, nv = surf.shape
    assert np.asarray(data["control_points"]).shape == (nu, nv, 3)
    assert np.asarray(data["weights"]).shape == (nu, nv)
    assert len(data["knots_u"]) == nu + 4 and data["knots_u"][:4] == [0.0] * 4
    assert data["knots_u"][-4:] == [1.0] * 4
    back = NurbsSurface.from_dict(json.loads(json.dumps(data)))
    uv = np.random.default_rng(3).uniform(0, 1, (50, 2))
    assert np.abs(back.points(uv) - surf.points(uv)).max() == 0.0


def test_derivatives_and_closest_point():
    surf = _random_surface(4)
    uv = np.array([[0.3, 0.6], [0.7, 0.2]])
    h = 1e-6
    s, su, sv = surf.derivatives(uv)
    fd_u = (surf.points(uv + [h, 0]) - surf.points(uv - [h, 0])) / (2 * h)
    fd_v = (surf.points(uv + [0, h]) - surf.points(uv - [0, h])) / (2 * h)
    assert np.abs(su - fd_u).max() < 1e-6 and np.abs(sv - fd_v).max() < 1e-6
    q = s + 0.01 * surf.normals(uv)
    fp = surf.closest(q, uv + 0.02)
    assert isinstance(fp, Closest)
    assert np.abs(fp.distance - 0.01).max() < 1e-10 and np.abs(fp.uv - uv).max() < 1e-8
    assert np.abs(fp.foot - s).max() < 1e-10 and np.abs(fp.normal - surf.normals(uv)).max() < 1e-8
    uv2, foot, n, dist = fp  # still a 4-tuple
    assert uv2 is fp.uv and foot is fp.foot and n is fp.normal and dist is fp.distance


def test_grid_interpolation_is_exact():
    v, u = np.meshgrid(np.linspace(0, 20, 9), np.linspace(0, 8, 13), indexing="ij")
    q = np.stack([u, v, 0.02 * u**2 + np.sin(v / 6)], -1)
    pu, pv = grid_parameters(q)
    surf = fit_grid(q, pu, pv)
    uv = np.stack(np.meshgrid(pu, pv), -1).reshape(-1, 2)
    assert np.abs(surf.points(uv) - q.reshape(-1, 3)).max() < 1e-12


def test_farin_leaves_cubic_untouched():
    x = np.linspace(0, 1, 12)
    spl = make_interp_spline(x, np.c_[x**3 - x, 2 * x**2 + 1, x], k=3)
    idx = np.arange(2, len(spl.c) - 2)
    assert np.abs(farin_fair_curve(spl.c, spl.t, idx) - spl.c[idx]).max() < 1e-13


def test_farin_removes_third_derivative_jump():
    x = np.linspace(0, 1, 12)
    t = make_interp_spline(x, x, k=3).t
    c = np.random.default_rng(5).normal(size=(len(t) - 4, 2))
    u = 5
    faired = c.copy()
    faired[u] = farin_fair_curve(c, t, np.array([u]))[0]
    knot = t[u + 2]

    def jump(cc: np.ndarray) -> float:
        b = BSpline(t, cc, 3)
        return float(np.abs(b(knot + 1e-9, 3) - b(knot - 1e-9, 3)).max())

    assert jump(c) > 1.0
    assert jump(faired) < 1e-8


def test_fairing_is_capped_and_keeps_smooth_surfaces():
    v, u = np.meshgrid(np.linspace(0, 20, 12), np.linspace(0, 8, 15), indexing="ij")
    q = np.stack([u, v, 0.01 * u**2 + 0.002 * v**2], -1)
    pu, pv = grid_parameters(q)
    smooth = fit_grid(q, pu, pv)
    faired, _ = fair_surface(smooth, cap=1e-3)
    assert np.abs(faired.control - smooth.control).max() < 1e-9
    noisy = q + np.random.default_rng(6).normal(0, 1e-3, q.shape) * [0, 0, 1]
    surf = fit_grid(noisy, pu, pv)
    faired, info = fair_surface(surf, cap=5e-4)
    assert info["faired_vertices"] > 0
    assert np.linalg.norm(faired.control - surf.control, axis=-1).max() <= 5e-4 + 1e-15


def _worn_patch() -> tuple[NurbsSurface, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A coarse fit (8 x 6) of a 15 x 11 grid with a 4 µm dent: base surface, uv (K, 2),
    points (K, 3) mm, the base normals (K, 3) and the wear mask (K,) around the dent."""
    v, u = np.meshgrid(np.linspace(0, 20, 11), np.linspace(0, 8, 15), indexing="ij")
    z = 0.01 * u**2 - 0.004 * np.exp(-((u - 4) ** 2 + (v - 10) ** 2) / 4)
    q = np.stack([u, v, z], -1)
    pu, pv = grid_parameters(q)
    base = fit_grid(q, pu, pv, n_ctrl=(8, 6))
    uv = np.stack(np.meshgrid(pu, pv), -1).reshape(-1, 2)
    pts = q.reshape(-1, 3)
    wear = np.hypot(pts[:, 0] - 4, pts[:, 1] - 10) < 3
    return base, uv, pts, base.normals(uv), wear


def test_local_interpolation_reaches_tolerance():
    base, uv, pts, normals, wear = _worn_patch()
    start = np.abs(np.einsum("ij,ij->i", pts - base.points(uv), normals))[wear].max()
    tol = 1e-4  # 0.1 µm
    assert start > 5 * tol
    targets = np.where(wear[:, None], pts, base.points(uv))
    fit = local_interpolation(base, uv, targets, normals, tol, wear,
                              np.where(wear, 1.0, 0.1), max_iter=8)
    surf, info = fit.surface, fit.info
    dist = surf.closest(pts[wear], uv[wear]).distance
    assert info["within_tolerance"] and np.abs(dist).max() <= 1.05 * tol


def test_local_interpolation_result_belongs_to_its_surface():
    """fit.uv and fit.errors are those of fit.surface, also when weight trials were rejected
    (a rejected trial must leave the parameters of the kept surface)."""
    base, uv, pts, normals, wear = _worn_patch()
    targets = np.where(wear[:, None], pts, base.points(uv))
    fit = local_interpolation(base, uv, targets, normals, 1e-4, wear,
                              np.where(wear, 1.0, 0.1), max_iter=8)
    assert fit.info["weight_rejected"] >= 1
    surf = fit.surface
    assert fit.uv.shape == uv.shape and fit.errors.shape == (len(uv),)
    # non-check points: the error at their (fixed) parameters; check points: at their feet
    err = np.einsum("ij,ij->i", targets - surf.points(fit.uv), normals)
    off = float(np.abs(fit.errors - err).max())
    assert off < 1e-9, f"errors off the surface's by {off:.3g} mm"
    again = surf.closest(targets[wear], fit.uv[wear])
    moved = float(np.abs(again.uv - fit.uv[wear]).max())
    assert moved < 1e-10, f"check points re-project by {moved:.3g} in uv"
    assert np.abs(fit.uv[~wear] - uv[~wear]).max() == 0.0
    assert fit.info["max_error_um"] == np.abs(fit.errors[wear]).max() * 1e3
