"""Bicubic NURBS surface: evaluation, fitting, capped Farin fairing, revised local interpolation.

u runs along the profile (root to tip), v along the face (toe to heel), both in [0, 1]. The
surface is evaluated as a tensor-product B-spline in homogeneous coordinates
(w x, w y, w z, w) with scipy's ``NdBSpline`` and divided by w; fits use
``BSpline.design_matrix`` / ``NdBSpline.design_matrix`` and sparse solves. Coordinates in mm.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np
import scipy.sparse as sp
from scipy.interpolate import BSpline, NdBSpline
from scipy.sparse.linalg import splu

DEGREE = 3


@dataclass
class NurbsSurface:
    """P(u, v) = sum B_i(u) B_j(v) w_ij V_ij / sum B_i(u) B_j(v) w_ij; V (nu, nv, 3) mm."""

    knots_u: np.ndarray
    knots_v: np.ndarray
    control: np.ndarray
    weights: np.ndarray
    degree: int = DEGREE
    info: dict[str, Any] = field(default_factory=dict, compare=False)

    @property
    def shape(self) -> tuple[int, int]:
        return self.control.shape[0], self.control.shape[1]

    @cached_property
    def _spline(self) -> NdBSpline:
        hom = np.concatenate([self.control * self.weights[..., None], self.weights[..., None]],
                             axis=-1)
        return NdBSpline((self.knots_u, self.knots_v), hom, self.degree)

    def _hom(self, uv: np.ndarray, du: int = 0, dv: int = 0) -> np.ndarray:
        return self._spline(np.clip(uv, 0.0, 1.0), nu=(du, dv))

    def points(self, uv: np.ndarray) -> np.ndarray:
        """Surface points (N, 3) at parameters uv (N, 2)."""
        h = self._hom(np.atleast_2d(uv))
        return h[:, :3] / h[:, 3:]

    def derivatives(self, uv: np.ndarray, second: bool = False) -> tuple[np.ndarray, ...]:
        """S, S_u, S_v (and S_uu, S_uv, S_vv with ``second``) of the rational surface."""
        uv = np.atleast_2d(uv)
        h = self._hom(uv)
        hu, hv = self._hom(uv, 1, 0), self._hom(uv, 0, 1)
        w, wu, wv = h[:, 3:], hu[:, 3:], hv[:, 3:]
        s = h[:, :3] / w
        su = (hu[:, :3] - wu * s) / w
        sv = (hv[:, :3] - wv * s) / w
        if not second:
            return s, su, sv
        huu, huv, hvv = self._hom(uv, 2, 0), self._hom(uv, 1, 1), self._hom(uv, 0, 2)
        suu = (huu[:, :3] - 2 * wu * su - huu[:, 3:] * s) / w
        svv = (hvv[:, :3] - 2 * wv * sv - hvv[:, 3:] * s) / w
        suv = (huv[:, :3] - wu * sv - wv * su - huv[:, 3:] * s) / w
        return s, su, sv, suu, suv, svv

    def normals(self, uv: np.ndarray) -> np.ndarray:
        """Unit normals S_u x S_v (N, 3)."""
        _, su, sv = self.derivatives(uv)
        n = np.cross(su, sv)
        return n / np.linalg.norm(n, axis=1, keepdims=True)

    def closest(self, query: np.ndarray, uv0: np.ndarray, iterations: int = 12):
        """Foot points of ``query`` (N, 3) by Gauss-Newton iteration from uv0 (N, 2).

        Measured points lie within µm of the surface, where Gauss-Newton converges like
        Newton at half the evaluations. Returns uv (N, 2), foot (N, 3), unit normal (N, 3)
        and the signed distance along it.
        """
        uv = np.clip(np.array(uv0, dtype=float), 0.0, 1.0)
        for _ in range(iterations):
            s, su, sv = self.derivatives(uv)
            r = s - query
            g = np.stack([np.einsum("ij,ij->i", su, r), np.einsum("ij,ij->i", sv, r)], 1)
            a = np.einsum("ij,ij->i", su, su)
            b = np.einsum("ij,ij->i", su, sv)
            c = np.einsum("ij,ij->i", sv, sv)
            det = a * c - b * b
            det = np.where(np.abs(det) < 1e-300, 1e-300, det)
            step = np.stack([(c * g[:, 0] - b * g[:, 1]) / det, (a * g[:, 1] - b * g[:, 0]) / det],
                            axis=1)
            uv = np.clip(uv - step, 0.0, 1.0)
            if np.max(np.abs(step)) < 1e-13:
                break
        foot, su, sv = self.derivatives(uv)
        n = np.cross(su, sv)
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        return uv, foot, n, np.einsum("ij,ij->i", query - foot, n)

    def to_dict(self) -> dict[str, Any]:
        """The documented model.json content (full clamped knots, nu x nv x 3, mm)."""
        return {
            "type": "nurbs_surface",
            "degree_u": self.degree,
            "degree_v": self.degree,
            "knots_u": self.knots_u.tolist(),
            "knots_v": self.knots_v.tolist(),
            "control_points": self.control.tolist(),
            "weights": self.weights.tolist(),
            "u": "profile, root to tip",
            "v": "face, toe to heel",
            "units": "mm",
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> NurbsSurface:
        return cls(np.asarray(data["knots_u"], float), np.asarray(data["knots_v"], float),
                   np.asarray(data["control_points"], float), np.asarray(data["weights"], float),
                   int(data["degree_u"]))

    def with_net(self, control: np.ndarray, weights: np.ndarray | None = None) -> NurbsSurface:
        """A copy with a new control net (and weights)."""
        w = self.weights if weights is None else weights
        return NurbsSurface(self.knots_u, self.knots_v, control, w, self.degree, dict(self.info))


# Ridge of the vertex-move solve, relative to the mean diagonal: holds control points that no
# data point supports (between scan lines) where they are, at ~1 % damping of supported ones.
LOCAL_RIDGE = 1e-2

def greville(knots: np.ndarray, degree: int = DEGREE) -> np.ndarray:
    """Greville abscissae of the control points."""
    n = len(knots) - degree - 1
    idx = np.arange(n)[:, None] + np.arange(1, degree + 1)
    return knots[idx].mean(axis=1)


def averaged_knots(params: np.ndarray, n_ctrl: int, degree: int = DEGREE) -> np.ndarray:
    """Full clamped knots by averaging (Piegl & Tiller eq. 9.8; eq. 9.69 when n_ctrl < m)."""
    m = len(params)
    if n_ctrl >= m:
        idx = np.arange(1, m - degree)[:, None] + np.arange(degree)
        inner = params[idx].mean(axis=1)
    else:
        d = m / (n_ctrl - degree)
        j = np.arange(1, n_ctrl - degree)
        i = np.floor(j * d).astype(int)
        alpha = j * d - i
        inner = (1 - alpha) * params[i - 1] + alpha * params[i]
    return np.r_[np.zeros(degree + 1), inner, np.ones(degree + 1)]


def chord_parameters(q: np.ndarray, axis: int) -> np.ndarray:
    """Normalized cumulative chord length of a grid q (..., 3) along ``axis``, in [0, 1]."""
    d = np.linalg.norm(np.diff(q, axis=axis), axis=-1)
    c = np.cumsum(d, axis=axis)
    c = np.concatenate([np.zeros_like(np.take(c, [0], axis=axis)), c], axis=axis)
    return c / np.take(c, [-1], axis=axis)


def grid_parameters(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Chord-length parameters averaged across lines: u (m,) along points, v (n,) across lines.

    ``q`` is (n_lines, m, 3).
    """
    return chord_parameters(q, 1).mean(axis=0), chord_parameters(q, 0).mean(axis=1)


def _solve_axis(b: sp.csr_matrix, rhs: np.ndarray, ridge: float) -> np.ndarray:
    """Least squares b x = rhs (rows of rhs along axis 0) by sparse normal equations."""
    if b.shape[0] == b.shape[1] and ridge == 0.0:
        return splu(b.tocsc()).solve(rhs.reshape(len(rhs), -1)).reshape((b.shape[1],)
                                                                            + rhs.shape[1:])
    a = (b.T @ b).tocsc()
    if ridge:
        a = a + ridge * _second_difference_penalty(b.shape[1])
    x = splu(a.tocsc()).solve(np.asarray(b.T @ rhs.reshape(len(rhs), -1)))
    return x.reshape((b.shape[1],) + rhs.shape[1:])


def spd_solve(a: sp.spmatrix, rhs: np.ndarray) -> np.ndarray:
    """Solve a x = rhs for a sparse symmetric positive definite ``a`` (normal equations with
    a ridge): SuperLU in symmetric mode (minimum degree ordering of A + A^T, no pivoting),
    about five times faster than the default column ordering on the tensor-product systems."""
    lu = splu(sp.csc_matrix(a), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
              options={"SymmetricMode": True})
    return lu.solve(rhs)


def _second_difference_penalty(n: int) -> sp.csc_matrix:
    d = sp.diags([1.0, -2.0, 1.0], [0, 1, 2], shape=(max(n - 2, 1), n))
    return (d.T @ d).tocsc()


def fit_grid(
    q: np.ndarray,
    u: np.ndarray,
    v: np.ndarray,
    n_ctrl: tuple[int, int] | None = None,
    ridge: float = 0.0,
) -> NurbsSurface:
    """Bicubic fit of grid data q (n_lines, m, 3) at parameters u (m,), v (n,); weights 1.

    With one control point per data point (the default) this is global interpolation
    (Piegl & Tiller A9.4), solved one direction after the other; with fewer it is the
    separable least-squares fit. ``ridge`` adds a second-difference penalty per direction.
    """
    n_lines, m, _ = q.shape
    nu, nv = n_ctrl if n_ctrl is not None else (m, n_lines)
    tu, tv = averaged_knots(u, nu), averaged_knots(v, nv)
    bu = BSpline.design_matrix(u, tu, DEGREE)
    bv = BSpline.design_matrix(v, tv, DEGREE)
    x = _solve_axis(bu, np.swapaxes(q, 0, 1), ridge)            # (nu, n_lines, 3)
    c = _solve_axis(bv, np.swapaxes(x, 0, 1), ridge)            # (nv, nu, 3)
    ctrl = np.ascontiguousarray(np.swapaxes(c, 0, 1))
    return NurbsSurface(tu, tv, ctrl, np.ones((nu, nv)))


def design_matrix(uv: np.ndarray, knots_u: np.ndarray, knots_v: np.ndarray,
                  degree: int = DEGREE) -> sp.csr_matrix:
    """Tensor-product B-spline design matrix (N, nu*nv), C order over (u, v).

    scipy's ``NdBSpline.design_matrix`` sizes its result by the largest column touched, so
    the shape is set explicitly here.
    """
    nu, nv = len(knots_u) - degree - 1, len(knots_v) - degree - 1
    b = NdBSpline.design_matrix(np.clip(uv, 0, 1), (knots_u, knots_v), degree).tocsr()
    return sp.csr_matrix((b.data, b.indices, b.indptr), shape=(len(uv), nu * nv))


def _net_penalty(nu: int, nv: int) -> sp.csr_matrix:
    """Second differences of a control net along u and along v (nu*nv square, C order)."""
    return (sp.kron(_second_difference_penalty(nu), sp.identity(nv))
            + sp.kron(sp.identity(nu), _second_difference_penalty(nv))).tocsr()


def fit_scattered(
    uv: np.ndarray,
    q: np.ndarray,
    knots_u: np.ndarray,
    knots_v: np.ndarray,
    point_weights: np.ndarray | None = None,
    ridge: float = 1e-6,
) -> NurbsSurface:
    """Weighted least-squares bicubic fit of scattered points q (N, 3) at uv (N, 2).

    A small second-difference penalty (``ridge``, relative to the mean diagonal) keeps
    control points without data well defined.
    """
    nu, nv = len(knots_u) - DEGREE - 1, len(knots_v) - DEGREE - 1
    b = design_matrix(uv, knots_u, knots_v)
    wts = np.ones(len(q)) if point_weights is None else point_weights
    bw = _scale_rows(b, wts)
    a = (b.T @ bw).tocsc()
    pen = _net_penalty(nu, nv)
    scale = a.diagonal().mean()
    a = (a + ridge * scale * pen + 1e-12 * scale * sp.identity(nu * nv)).tocsc()
    ctrl = spd_solve(a, np.asarray(bw.T @ q))
    return NurbsSurface(knots_u, knots_v, ctrl.reshape(nu, nv, 3), np.ones((nu, nv)))


def farin_fair_curve(ctrl: np.ndarray, knots: np.ndarray, index: np.ndarray) -> np.ndarray:
    """Faired positions of cubic control points ``index`` (2 <= u <= n-3) by knot removal and
    reinsertion (Farin; SPEC 4.6). ``ctrl`` is (n, ...) with the curve axis first."""
    t = knots
    u = np.asarray(index)
    i = u + 2
    shape = (-1,) + (1,) * (ctrl.ndim - 1)

    def k(off: int) -> np.ndarray:
        return t[i + off].reshape(shape)

    left = ((k(1) - k(-3)) * ctrl[u - 1] - (k(1) - k(0)) * ctrl[u - 2]) / (k(0) - k(-3))
    right = ((k(3) - k(-1)) * ctrl[u + 1] - (k(0) - k(-1)) * ctrl[u + 2]) / (k(3) - k(0))
    return ((k(2) - k(0)) * left + (k(0) - k(-2)) * right) / (k(2) - k(-2))


def curvature_flags(kappa: np.ndarray) -> np.ndarray:
    """Noisy points along axis 0: curvature differences change sign on both sides (eq. 29)."""
    dk = np.diff(kappa, axis=0)  # dk[i-1] = kappa_i - kappa_(i-1)
    flags = np.zeros(kappa.shape, dtype=bool)
    flags[2:-1] = (dk[:-2] * dk[1:-1] < 0) & (dk[1:-1] * dk[2:] < 0)
    return flags


def fair_surface(surf: NurbsSurface, cap: float) -> tuple[NurbsSurface, dict[str, Any]]:
    """Capped Farin fairing along u and along v (averaged); vertices move at most ``cap`` mm.

    Curvature kappa = |P' x P''| / |P'|^3 of the iso-curves is taken at the Greville
    abscissae of the control points.
    """
    nu, nv = surf.shape
    gu, gv = greville(surf.knots_u), greville(surf.knots_v)
    uu, vv = np.meshgrid(gu, gv, indexing="ij")
    uv = np.stack([uu.ravel(), vv.ravel()], axis=1)
    _, su, sv, suu, _, svv = surf.derivatives(uv, second=True)

    def kappa(d1: np.ndarray, d2: np.ndarray) -> np.ndarray:
        return (np.linalg.norm(np.cross(d1, d2), axis=1)
                / np.linalg.norm(d1, axis=1) ** 3).reshape(nu, nv)

    ctrl = surf.control
    moves = []
    flagged = np.zeros((nu, nv), dtype=bool)
    for axis, kap, t, n in ((0, kappa(su, suu), surf.knots_u, nu),
                            (1, kappa(sv, svv), surf.knots_v, nv)):
        move = np.zeros_like(ctrl)
        if n >= 5:
            flags = curvature_flags(np.moveaxis(kap, axis, 0))
            flags[n - 2:] = False
            c = np.moveaxis(ctrl, axis, 0)
            idx = np.arange(2, n - 2)
            new = farin_fair_curve(c, t, idx)
            d = np.zeros_like(c)
            d[idx] = new - c[idx]
            d[~flags] = 0.0
            move = np.moveaxis(d, 0, axis)
            flagged |= np.moveaxis(flags, 0, axis)
        moves.append(move)
    move = 0.5 * (moves[0] + moves[1])
    norm = np.linalg.norm(move, axis=-1, keepdims=True)
    move *= np.minimum(1.0, cap / np.maximum(norm, 1e-300))
    info = {"faired_vertices": int(flagged.sum()),
            "max_move_um": float(np.linalg.norm(move, axis=-1).max() * 1e3)}
    return surf.with_net(ctrl + move), info


def insert_knots(surf: NurbsSurface, us: np.ndarray, vs: np.ndarray) -> NurbsSurface:
    """The same surface with knots ``us`` and ``vs`` inserted (exact, ``BSpline.insert_knot``
    on the homogeneous net)."""
    hom = np.concatenate([surf.control * surf.weights[..., None], surf.weights[..., None]], -1)
    tu, tv = surf.knots_u, surf.knots_v
    for axis, knots in ((0, us), (1, vs)):
        spl = BSpline(tu if axis == 0 else tv, np.moveaxis(hom, axis, 0), surf.degree)
        for x in np.sort(knots):
            spl = spl.insert_knot(float(x))
        hom = np.moveaxis(spl.c, 0, axis)
        if axis == 0:
            tu = spl.t
        else:
            tv = spl.t
    w = hom[..., 3]
    return NurbsSurface(tu, tv, hom[..., :3] / w[..., None], w, surf.degree, dict(surf.info))


def _split_spans(knots: np.ndarray, x: np.ndarray, min_width: float) -> np.ndarray:
    """Midpoints of the knot spans holding any of x (spans wider than ``min_width``, so
    both halves are at least half of it)."""
    span = np.clip(np.searchsorted(knots, x, side="right") - 1, 0, len(knots) - 2)
    span = np.unique(span)
    lo, hi = knots[span], knots[span + 1]
    keep = hi - lo > min_width
    return 0.5 * (lo[keep] + hi[keep])


def rational_basis(surf: NurbsSurface, uv: np.ndarray) -> sp.csr_matrix:
    """Sparse rational basis R (N, nu*nv): P(uv) = R @ V.reshape(-1, 3)."""
    b = design_matrix(uv, surf.knots_u, surf.knots_v, surf.degree)
    data = b.data * surf.weights.ravel()[b.indices]
    den = np.add.reduceat(data, b.indptr[:-1]) if len(data) else np.zeros(0)
    data /= np.repeat(den, np.diff(b.indptr))
    return sp.csr_matrix((data, b.indices, b.indptr), shape=b.shape)


def _scale_rows(m: sp.csr_matrix, w: np.ndarray) -> sp.csr_matrix:
    """diag(w) @ m without a sparse product."""
    m = m.tocsr()
    return sp.csr_matrix((m.data * np.repeat(w, np.diff(m.indptr)), m.indices, m.indptr),
                         shape=m.shape)


def _added_knots(old: np.ndarray, new: np.ndarray) -> np.ndarray:
    """Knots of ``new`` that are not in ``old`` (multiset difference)."""
    vals, counts = np.unique(new, return_counts=True)
    before = np.array([np.count_nonzero(old == x) for x in vals])
    return np.repeat(vals, counts - before)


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
) -> tuple[NurbsSurface, dict[str, Any]]:
    """Revised local interpolation (SPEC 4.5): move control vertices (weights fixed), then
    weights along the normal (vertices fixed), until every ``check`` point is within ``tol``
    of the surface (distance along ``normals``); where points stay out of tolerance the knot
    spans holding them are split (exact knot insertion), which densifies the control net
    there for the next pass (up to ``max_ctrl`` control points per direction).

    ``uv`` (K, 2), ``targets`` (K, 3) mm: wear-region points (and densified ones), plus the
    other points with their current model point as target (they keep the change local).
    Each step solves the sparse, banded least-squares system with a tiny ridge; the
    construction error is the distance to the surface along ``normals`` at the foot point
    (re-projected after each step, since a weight change also reparametrizes the surface).
    A pass that can insert no knot (the net is full) repeats the previous pass's system;
    it is skipped when the previous pass lowered the largest check-point error by less than
    ``min_gain`` x ``tol`` (on large scans such passes gain nm and cost seconds).
    ``min_span`` (u, v) is the narrowest span a split may leave: no narrower than the data
    spacing in that direction, or control points between scan lines lose their support
    and swing. Reports the largest |dV| (µm) and |dw| against the start surface.
    """
    min_u, min_v = (min_span, min_span) if np.isscalar(min_span) else min_span
    start = surf
    wts = np.ones(len(uv)) if point_weights is None else point_weights
    uv = np.array(uv, dtype=float)

    def normal_error(s: NurbsSurface, rows: np.ndarray | None = None) -> np.ndarray:
        """Errors along the normals after re-projecting the check points; with ``rows`` (a
        mask of the points whose basis touches the changed control points) only those are
        recomputed, the others keep ``en`` (the surface did not move there)."""
        if rows is None:
            sel = np.ones(len(uv), dtype=bool)
            out = np.empty(len(uv))
        else:
            sel = rows
            out = en.copy()
        chk = sel & check
        near = np.zeros(len(uv), dtype=bool)
        near[sel] = ~chk[sel]
        uv[chk], foot, _, _ = s.closest(targets[chk], uv[chk], iterations=2)
        out[chk] = np.einsum("ij,ij->i", targets[chk] - foot, normals[chk])
        out[near] = np.einsum("ij,ij->i", targets[near] - s.points(uv[near]), normals[near])
        return out

    en = normal_error(surf)

    def worst(e: np.ndarray) -> float:
        return float(np.abs(e[check]).max()) if check.any() else 0.0

    gain, last = np.inf, worst(en)
    it = 0
    for it in range(1, max_iter + 1):
        bad = check & (np.abs(en) > tol)
        if not bad.any():
            it -= 1
            break
        if it > 1:
            us = _split_spans(surf.knots_u, uv[bad, 0], 2.0 * min_u)
            vs = _split_spans(surf.knots_v, uv[bad, 1], 2.0 * min_v)
            nu, nv = surf.shape
            us = us if nu + len(us) <= max_ctrl else us[:0]
            vs = vs if nv + len(vs) <= max_ctrl else vs[:0]
            if not len(us) and not len(vs) and gain < min_gain * tol:
                it -= 1
                break
            surf = insert_knots(surf, us, vs)
        nu, nv = surf.shape
        r = rational_basis(surf, uv)
        cols = np.unique(r[bad].indices)
        rc = r[:, cols]
        rows = np.diff(rc.indptr) > 0  # the points this pass can move
        a = (rc.T @ _scale_rows(rc, wts)).tocsc()
        mu = LOCAL_RIDGE * a.diagonal().mean()
        dv = spd_solve(a + mu * sp.identity(len(cols)),
                       np.asarray(rc.T @ ((wts * en)[:, None] * normals)))
        ctrl = surf.control.reshape(-1, 3).copy()
        ctrl[cols] += dv
        surf = surf.with_net(ctrl.reshape(nu, nv, 3))
        en = normal_error(surf, rows)
        # weights along the normal of the residual, vertices fixed; kept only if it helps
        # d P_i / d w_j = R_ij / w_j (V_j - P_i) along n_i, on the basis of this pass
        # (weights unchanged by dV); per stored entry of rc (CSR), component by component
        pn = np.zeros(len(uv))
        pn[rows] = np.einsum("ij,ij->i", surf.points(uv[rows]), normals[rows])
        cnt = np.diff(rc.indptr)
        vc = surf.control.reshape(-1, 3)[cols]
        col = rc.indices
        vn = -np.repeat(pn, cnt)
        for k in range(3):
            vn += vc[col, k] * np.repeat(normals[:, k], cnt)
        jac = sp.csr_matrix((rc.data / surf.weights.ravel()[cols][col] * vn, col, rc.indptr),
                            shape=rc.shape)
        a = (jac.T @ _scale_rows(jac, wts)).tocsc()
        mu = 1e-6 * max(a.diagonal().mean(), 1e-300)
        dw = spd_solve(a + mu * sp.identity(len(cols)), jac.T @ (wts * en))
        weights = surf.weights.ravel().copy()
        weights[cols] = np.clip(weights[cols] + np.clip(dw, -max_dw, max_dw), 0.2, 5.0)
        trial = surf.with_net(surf.control, weights.reshape(nu, nv))
        en_trial = normal_error(trial, rows)
        if np.sum(wts * en_trial**2) < np.sum(wts * en**2):
            surf, en = trial, en_trial
        err = worst(en)
        gain, last = last - err, err
    ref = insert_knots(start, _added_knots(start.knots_u, surf.knots_u),
                       _added_knots(start.knots_v, surf.knots_v))
    err = np.abs(en)
    info = {
        "iterations": it,
        "control_net": list(surf.shape),
        "max_dV_um": float(np.linalg.norm(surf.control - ref.control, axis=-1).max() * 1e3),
        "max_dw": float(np.abs(surf.weights - ref.weights).max()),
        "max_error_um": float(err[check].max() * 1e3) if check.any() else 0.0,
        "within_tolerance": bool(np.all(err[check] <= tol)),
    }
    return surf, info
