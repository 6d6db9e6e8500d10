"""Revised local interpolation (docs/reconstruction.md §4.5): in the wear regions, move control
vertices (weights fixed), then weights (vertices fixed), and split the knot spans that still
hold points out of tolerance, until the model passes within tolerance of every wear point."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import scipy.sparse as sp

from toothscan.reconstruct.nurbs import (
    NurbsSurface,
    insert_knots,
    rational_basis,
    scale_rows,
    spd_solve,
)

# Ridge of the vertex-move solve, relative to the mean diagonal: holds control points that no
# data point supports (between scan lines) where they are, at ~1 % damping of supported ones.
LOCAL_RIDGE = 1e-2


def _split_spans(knots: np.ndarray, x: np.ndarray, min_width: float) -> np.ndarray:
    """Midpoints of the knot spans holding any of x (spans wider than ``min_width``, so
    both halves are at least half of it)."""
    span = np.clip(np.searchsorted(knots, x, side="right") - 1, 0, len(knots) - 2)
    span = np.unique(span)
    lo, hi = knots[span], knots[span + 1]
    keep = hi - lo > min_width
    return 0.5 * (lo[keep] + hi[keep])


def _added_knots(old: np.ndarray, new: np.ndarray) -> np.ndarray:
    """Knots of ``new`` that are not in ``old`` (multiset difference)."""
    vals, counts = np.unique(new, return_counts=True)
    before = np.array([np.count_nonzero(old == x) for x in vals])
    return np.repeat(vals, counts - before)


@dataclass(frozen=True)
class LocalFit:
    """Result of :func:`local_interpolation`.

    ``surface`` is the fitted surface; ``uv`` (K, 2) the parameters of the K points on it
    (the check points' foot points, the others' parameters unchanged); ``errors`` (K,) mm the
    construction errors (target - surface(uv)) . normal there; ``info`` the report (see
    :func:`local_interpolation`).
    """

    surface: NurbsSurface
    uv: np.ndarray
    errors: np.ndarray
    info: dict[str, Any]


@dataclass(frozen=True)
class _Targets:
    """What the local interpolation fits: targets (K, 3) mm, normals (K, 3), check (K,)
    bool, point weights (K,)."""

    points: np.ndarray
    normals: np.ndarray
    check: np.ndarray
    weights: np.ndarray


class _State(NamedTuple):
    """A surface with the parameters uv (K, 2) of the points on it and their errors (K,) mm."""

    surface: NurbsSurface
    uv: np.ndarray
    errors: np.ndarray


class _Support(NamedTuple):
    """What one pass changes: control points ``cols`` (flat indices) whose basis touches a
    point out of tolerance, the rational basis ``basis`` (K, len(cols)) of those columns at
    the pass's parameters, and the points ``rows`` (K,) bool the change can move."""

    cols: np.ndarray
    basis: sp.csr_matrix
    rows: np.ndarray


def _construction_errors(surf: NurbsSurface, uv: np.ndarray, tg: _Targets,
                         rows: np.ndarray | None = None,
                         errors: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """New uv and errors along the normals on ``surf``: check points re-projected (two
    Gauss-Newton steps from uv), the others at their uv. With ``rows`` (the points the last
    change can move) only those are recomputed; the others keep uv and ``errors``."""
    sel = np.ones(len(uv), dtype=bool) if rows is None else rows
    out = np.empty(len(uv)) if errors is None else errors.copy()
    uv = uv.copy()
    chk, near = sel & tg.check, sel & ~tg.check
    fp = surf.closest(tg.points[chk], uv[chk], iterations=2)
    uv[chk] = fp.uv
    out[chk] = np.einsum("ij,ij->i", tg.points[chk] - fp.foot, tg.normals[chk])
    out[near] = np.einsum("ij,ij->i", tg.points[near] - surf.points(uv[near]),
                          tg.normals[near])
    return uv, out


def _knot_step(state: _State, bad: np.ndarray, min_span: tuple[float, float],
               max_ctrl: int) -> tuple[_State, int]:
    """Split the knot spans holding the points ``bad`` (exact knot insertion: the surface,
    uv and errors do not change), keeping spans of at least ``min_span`` (u, v) and at most
    ``max_ctrl`` control points per direction. Returns the state and the knots inserted."""
    surf, uv = state.surface, state.uv
    us = _split_spans(surf.knots_u, uv[bad, 0], 2.0 * min_span[0])
    vs = _split_spans(surf.knots_v, uv[bad, 1], 2.0 * min_span[1])
    nu, nv = surf.shape
    us = us if nu + len(us) <= max_ctrl else us[:0]
    vs = vs if nv + len(vs) <= max_ctrl else vs[:0]
    if not len(us) and not len(vs):
        return state, 0
    return state._replace(surface=insert_knots(surf, us, vs)), len(us) + len(vs)


def _support(surf: NurbsSurface, uv: np.ndarray, bad: np.ndarray) -> _Support:
    """The control points and points a pass for the points ``bad`` works on."""
    r = rational_basis(surf, uv)
    cols = np.unique(r[bad].indices)
    rc = r[:, cols]
    return _Support(cols, rc, np.diff(rc.indptr) > 0)


def _vertex_step(state: _State, tg: _Targets, sup: _Support) -> _State:
    """Move the control vertices ``sup.cols`` (weights fixed): ridge-damped weighted least
    squares of the errors along the normals (ridge ``LOCAL_RIDGE`` x mean diagonal)."""
    surf, rc, wts = state.surface, sup.basis, tg.weights
    a = (rc.T @ scale_rows(rc, wts)).tocsc()
    mu = LOCAL_RIDGE * a.diagonal().mean()
    dv = spd_solve(a + mu * sp.identity(len(sup.cols)),
                   np.asarray(rc.T @ ((wts * state.errors)[:, None] * tg.normals)))
    ctrl = surf.control.reshape(-1, 3).copy()
    ctrl[sup.cols] += dv
    surf = surf.with_net(ctrl.reshape(surf.control.shape))
    uv, errors = _construction_errors(surf, state.uv, tg, sup.rows, state.errors)
    return _State(surf, uv, errors)


def _weight_jacobian(state: _State, tg: _Targets, sup: _Support) -> sp.csr_matrix:
    """d(P_i . n_i) / d w_j = R_ij / w_j (V_j - P_i) . n_i, on the pass's basis ``sup``
    (weights unchanged by the vertex step), per stored entry of the CSR basis."""
    surf, uv, rc, rows = state.surface, state.uv, sup.basis, sup.rows
    pn = np.zeros(len(uv))
    pn[rows] = np.einsum("ij,ij->i", surf.points(uv[rows]), tg.normals[rows])
    cnt = np.diff(rc.indptr)
    vc = surf.control.reshape(-1, 3)[sup.cols]
    col = rc.indices
    vn = -np.repeat(pn, cnt)
    for k in range(3):
        vn += vc[col, k] * np.repeat(tg.normals[:, k], cnt)
    return sp.csr_matrix((rc.data / surf.weights.ravel()[sup.cols][col] * vn, col, rc.indptr),
                         shape=rc.shape)


def _weight_step(state: _State, tg: _Targets, sup: _Support,
                 max_dw: float) -> tuple[_State, bool]:
    """Change the weights ``sup.cols`` along the normals (vertices fixed; |dw| <= max_dw,
    weights kept in [0.2, 5]); the trial surface, with its re-projected uv and errors, is
    kept only if it lowers the weighted squared error. Returns the state and whether."""
    surf, wts = state.surface, tg.weights
    jac = _weight_jacobian(state, tg, sup)
    a = (jac.T @ scale_rows(jac, wts)).tocsc()
    mu = 1e-6 * max(a.diagonal().mean(), 1e-300)
    dw = spd_solve(a + mu * sp.identity(len(sup.cols)), jac.T @ (wts * state.errors))
    weights = surf.weights.ravel().copy()
    weights[sup.cols] = np.clip(weights[sup.cols] + np.clip(dw, -max_dw, max_dw), 0.2, 5.0)
    trial = surf.with_net(surf.control, weights.reshape(surf.weights.shape))
    uv, errors = _construction_errors(trial, state.uv, tg, sup.rows, state.errors)
    if np.sum(wts * errors**2) < np.sum(wts * state.errors**2):
        return _State(trial, uv, errors), True
    return state, False


def _worst(errors: np.ndarray, check: np.ndarray) -> float:
    """Largest |error| of the check points, mm (0 without check points)."""
    return float(np.abs(errors[check]).max()) if check.any() else 0.0


def _local_info(start: NurbsSurface, state: _State, check: np.ndarray, tol: float,
                iterations: int, rejected: int) -> dict[str, Any]:
    """The report of :func:`local_interpolation`; dV and dw against ``start`` refined to the
    final knots."""
    surf = state.surface
    ref = insert_knots(start, _added_knots(start.knots_u, surf.knots_u),
                       _added_knots(start.knots_v, surf.knots_v))
    err = np.abs(state.errors)
    return {
        "iterations": iterations,
        "control_net": list(surf.shape),
        "max_dV_um": float(np.linalg.norm(surf.control - ref.control, axis=-1).max() * 1e3),
        "max_dw": float(np.abs(surf.weights - ref.weights).max()),
        "max_error_um": float(err[check].max() * 1e3) if check.any() else 0.0,
        "within_tolerance": bool(np.all(err[check] <= tol)),
        "weight_rejected": rejected,
    }


def local_interpolation(
    surf: NurbsSurface,
    uv: np.ndarray,
    targets: np.ndarray,
    normals: np.ndarray,
    tol: float,
    check: np.ndarray,
    point_weights: np.ndarray | None = None,
    max_iter: int = 4,
    max_dw: float = 0.1,
    min_span: float | tuple[float, float] = 1e-3,
    max_ctrl: int = 400,
    min_gain: float = 0.05,
) -> LocalFit:
    """Revised local interpolation (docs/reconstruction.md §4.5): move control vertices
    (weights fixed), then weights along the normal (vertices fixed), until every ``check``
    point is within ``tol`` of the surface (distance along ``normals``); where points stay
    out of tolerance the knot spans holding them are split (exact knot insertion), which
    densifies the control net there for the next pass (up to ``max_ctrl`` control points per
    direction).

    ``uv`` (K, 2), ``targets`` (K, 3) mm: wear-region points (and densified ones), plus the
    other points with their current model point as target (they keep the change local).
    Each step solves the sparse, banded least-squares system with a tiny ridge; the
    construction error is the distance to the surface along ``normals`` at the foot point
    (re-projected after each step, since a weight change also reparametrizes the surface).
    A weight step is kept only if it lowers the weighted squared error (with it, the foot
    points it moved; a rejected step leaves surface, uv and errors as they were).
    A pass that can insert no knot (the net is full) repeats the previous pass's system;
    it is skipped when the previous pass lowered the largest check-point error by less than
    ``min_gain`` x ``tol`` (on large scans such passes gain nm and cost seconds).
    ``min_span`` (u, v) is the narrowest span a split may leave: no narrower than the data
    spacing in that direction, or control points between scan lines lose their support
    and swing.

    Returns a :class:`LocalFit`: the surface, the points' uv and errors on it, and ``info``:
    ``iterations`` (passes run), ``control_net`` (nu, nv), ``max_dV_um`` and ``max_dw`` (the
    largest |dV| in µm and |dw| against the start surface), ``max_error_um`` (largest
    check-point error), ``within_tolerance`` and ``weight_rejected`` (weight steps not kept).
    """
    span = (min_span, min_span) if np.isscalar(min_span) else tuple(min_span)
    wts = np.ones(len(uv)) if point_weights is None else point_weights
    tg = _Targets(targets, normals, check, wts)
    state = _State(surf, *_construction_errors(surf, np.array(uv, dtype=float), tg))
    gain, last = np.inf, _worst(state.errors, check)
    it = rejected = 0
    for it in range(1, max_iter + 1):
        bad = check & (np.abs(state.errors) > tol)
        if not bad.any():
            it -= 1
            break
        if it > 1:
            state, added = _knot_step(state, bad, span, max_ctrl)
            if not added and gain < min_gain * tol:
                it -= 1
                break
        sup = _support(state.surface, state.uv, bad)
        state = _vertex_step(state, tg, sup)
        state, kept = _weight_step(state, tg, sup, max_dw)
        rejected += not kept
        err = _worst(state.errors, check)
        gain, last = last - err, err
    return LocalFit(state.surface, state.uv, state.errors,
                    _local_info(surf, state, check, tol, it, rejected))
