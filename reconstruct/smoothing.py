"""Penalized B-spline smoothing with the smoothing chosen by REML (docs/reconstruction.md §4.5).

A bicubic tensor-product B-spline f(u, v) = Σ β_ij B_i(u) B_j(v) on uniform clamped knots is
fitted to values y_k at (u_k, v_k) (the deviation of the measured points from the base
surface) by penalized least squares with an anisotropic second-difference penalty (a
P-spline):

    minimize ‖y − Bβ‖² + βᵀ S β,   S = λ_u D_uᵀ D_u + λ_v D_vᵀ D_v,

D_u, D_v the second differences of the net along u and along v. λ_u, λ_v maximize the
restricted likelihood (REML), σ² profiled out:

    V(λ) = (n − 4) log(‖y − Bβ̂‖² + β̂ᵀSβ̂) + log|BᵀB + S| − log|S|₊ ,

4 the dimension of the penalty's null space {1, u} x {1, v}; |S|₊ the product of the non-zero
eigenvalues λ_u e_i + λ_v f_j (e, f those of the one-dimensional DᵀD). With β̂ chosen and H
the hat matrix, the effective degrees of freedom are edf = tr(H) = tr((BᵀB + S)⁻¹ BᵀB), the
noise σ̂² = RSS / (n − tr(2H − H²)) (tr(H²) by Hutchinson's estimator), and the pointwise
standard error of f is s √(b(u, v)ᵀ (BᵀB + S)⁻¹ b(u, v)) with REML's scale s² = RSS /
(n − edf) (the Bayesian posterior standard deviation, whose band covers the true surface at
about its nominal rate on average over the surface).

Sharp features (pits) would pull the one smoothing of the whole surface down to theirs and
let the noise through everywhere. Where the fitted net's second differences stand out of the
others by more than ``SHARP_Z`` robust standard deviations, λ is chosen again without the
points touching those coefficients, and those coefficients' differences get the smoothing
κλ with κ ≤ 1 chosen by REML on all points; |S|₊ is then the determinant of S with the four
corner coefficients pinned (up to a constant: for S with null space spanned by N,
|S|₊ = |S_FF| |NᵀN| / |N_C|², C the pinned, F the free indices).

Everything works on the banded normal equations (bandwidth 3 n_inner + 3 for the C-order
coefficient index, n_inner the smaller net dimension): a banded Cholesky for every REML
evaluation and the Takahashi recurrence for the band of the inverse (edf and the standard
errors need no more). Time and memory are linear in the number of points (the design matrix)
plus p x bandwidth² for p coefficients; nothing dense of the data size.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from typing import Any

import numpy as np
import scipy.sparse as sp
from scipy.interpolate import NdBSpline
from scipy.linalg import cho_solve_banded

from toothscan.reconstruct.banded import (
    band_inverse,
    band_trace,
    cholesky,
    forward,
    log_det,
    lower_band,
    pinned,
    quadratic_forms,
    single_threaded_blas,
)
from toothscan.reconstruct.nurbs import DEGREE, design_matrix

NULL_DIM = 4  # penalty null space: {1, u} x {1, v}
LOG_RANGE = 15.0  # log λ searched within ± this of the data-scaled start; log κ in [-this, 0]
SHARP_Z = 7.0  # robust z of a net second difference that marks a sharp feature
TRACE_PROBES = 32  # Rademacher probes of the tr(H²) estimate in σ̂
BAND_LEVEL = 0.95
BAND_Z = 1.959963984540054  # two-sided 95 % normal quantile


def uniform_knots(n_ctrl: int, degree: int = DEGREE) -> np.ndarray:
    """Full clamped uniform knots on [0, 1] for ``n_ctrl`` control points."""
    inner = np.linspace(0.0, 1.0, n_ctrl - degree + 1)[1:-1]
    return np.r_[np.zeros(degree + 1), inner, np.ones(degree + 1)]


def second_differences(n: int) -> sp.csr_matrix:
    """D (n - 2, n): second differences of n coefficients."""
    return sp.diags([1.0, -2.0, 1.0], [0, 1, 2], shape=(n - 2, n), format="csr")


@dataclass(frozen=True)
class Smoothing:
    """The chosen smoothing: λ along u and along v (value² per coefficient²), κ the factor of
    the sharp features' smoothing (1 without), ``sharp`` coefficients in them, edf = tr(H),
    the noise σ̂ (value units; RSS / (n − tr(2H − H²))), the posterior scale of the band
    (RSS / (n − edf), the REML estimate), n points, p coefficients, and the REML evaluations
    of the search."""

    lam_u: float
    lam_v: float
    kappa: float
    sharp: int
    edf: float
    sigma: float
    scale: float
    n: int
    p: int
    evaluations: int

    def summary(self, unit: float) -> dict[str, Any]:
        """The summary.json block; ``unit`` converts value units to the reported ones."""
        return {"method": "REML", "lambda_u": self.lam_u, "lambda_v": self.lam_v,
                "kappa_sharp": self.kappa, "sharp_coefficients": self.sharp,
                "edf": self.edf, "coefficients": self.p, "points": self.n,
                "sigma_hat_um": self.sigma * unit, "scale_um": self.scale * unit,
                "evaluations": self.evaluations}


@dataclass(frozen=True)
class PenalizedFit:
    """A fitted P-spline: knots, coefficients (nu, nv, k) for each of k right-hand sides (the
    first is the fitted scalar), the smoothing, the band of (BᵀB + S)⁻¹ (coefficients in C
    order over (u, v), or over (v, u) when ``transposed``) and the fitted points (N,) bool
    touching a sharp feature."""

    knots_u: np.ndarray
    knots_v: np.ndarray
    coef: np.ndarray
    smoothing: Smoothing
    inverse_band: np.ndarray
    transposed: bool
    sharp_points: np.ndarray

    def values(self, uv: np.ndarray) -> np.ndarray:
        """f(u, v) of the first right-hand side at uv (N, 2)."""
        spl = NdBSpline((self.knots_u, self.knots_v), self.coef[..., 0], DEGREE)
        return spl(np.clip(uv, 0.0, 1.0))

    def standard_error(self, uv: np.ndarray, chunk: int = 20000) -> np.ndarray:
        """Pointwise standard error of f at uv (N, 2), value units."""
        out = np.empty(len(uv))
        for lo in range(0, len(uv), chunk):
            b = _design(uv[lo:lo + chunk], self.knots_u, self.knots_v, self.transposed)
            out[lo:lo + chunk] = quadratic_forms(b, self.inverse_band)
        return self.smoothing.scale * np.sqrt(np.maximum(out, 0.0))


def _design(uv: np.ndarray, knots_u: np.ndarray, knots_v: np.ndarray,
            transposed: bool) -> sp.csr_matrix:
    if transposed:
        return design_matrix(uv[:, ::-1], knots_v, knots_u)
    return design_matrix(uv, knots_u, knots_v)


@dataclass(frozen=True)
class _Normal:
    """Banded normal equations of a fit: design B (N, p) in storage order, BᵀB (lower band),
    BᵀY (p, k), yᵀy of the first column, n points, the net (n_out, n_in), bandwidth."""

    design: sp.csr_matrix
    m: sp.csr_matrix
    mb: np.ndarray
    rhs: np.ndarray
    yy: float
    n: int
    shape: tuple[int, int]
    bw: int

    @classmethod
    def build(cls, b: sp.csr_matrix, values: np.ndarray, shape: tuple[int, int]) -> _Normal:
        bw = DEGREE * shape[1] + DEGREE
        bt = b.T.tocsr()
        m = (bt @ b).tocsr()
        return cls(b, m, lower_band(m, bw), np.asarray(bt @ values),
                   float(values[:, 0] @ values[:, 0]), b.shape[0], shape, bw)

    def without(self, rows: np.ndarray, values: np.ndarray) -> _Normal:
        """The equations without the points ``rows`` (N,) bool."""
        br = self.design[rows]
        brt = br.T.tocsr()
        vr = values[rows]
        m = (self.m - brt @ br).tocsr()
        return _Normal(self.design, m, lower_band(m, self.bw), self.rhs - np.asarray(brt @ vr),
                       self.yy - float(vr[:, 0] @ vr[:, 0]), self.n - int(rows.sum()),
                       self.shape, self.bw)

    def touching(self, mask: np.ndarray) -> np.ndarray:
        """Points (N,) bool whose basis includes a coefficient of ``mask`` (storage order)."""
        cols = np.flatnonzero(mask.ravel())
        return np.diff(self.design[:, cols].tocsr().indptr) > 0


@cache
def _eigenvalues(n: int) -> np.ndarray:
    d = second_differences(n).toarray()
    e = np.linalg.eigvalsh(d.T @ d)
    e[:2] = 0.0  # the null space {1, t}
    e.flags.writeable = False
    return e


@cache
def _differences(shape: tuple[int, int]) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """Second differences of a net (n_out, n_in) along the outer and the inner index."""
    n_out, n_in = shape
    return (sp.kron(second_differences(n_out), sp.identity(n_in), format="csr"),
            sp.kron(sp.identity(n_out), second_differences(n_in), format="csr"))


@cache
def _penalty_bands(shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Lower bands (bandwidth 2 n_in) of D_outᵀ D_out and D_inᵀ D_in (read-only)."""
    bands = tuple(lower_band(d.T @ d, 2 * shape[1]) for d in _differences(shape))
    for b in bands:
        b.flags.writeable = False
    return bands


class _Penalty:
    """S(θ) = λ_out (P_out + (κ − 1) P_out,sharp) + λ_in (P_in + (κ − 1) P_in,sharp), θ =
    (log λ_out, log λ_in[, log κ]), in lower band storage of its own bandwidth 2 n_in, with
    its log |S|₊ (plain: from the eigenvalues; with sharp features: the corners pinned, up to
    a constant)."""

    def __init__(self, shape: tuple[int, int], sharp: np.ndarray | None = None):
        n_out, n_in = shape
        bw = 2 * n_in
        d_out, d_in = _differences(shape)
        self.sharp = sharp
        self.full = _penalty_bands(shape)
        if sharp is None:
            e_out, e_in = _eigenvalues(n_out), _eigenvalues(n_in)
            self.e_out, self.e_in = e_out[:, None], e_in[None, :]
            self.null = (self.e_out == 0.0) & (self.e_in == 0.0)
            return
        self.part = []
        for axis, d in enumerate((d_out, d_in)):
            n = shape[axis]
            near = (np.take(sharp, range(n - 2), axis) | np.take(sharp, range(1, n - 1), axis)
                    | np.take(sharp, range(2, n), axis)).ravel()
            ds = d[np.flatnonzero(near)]
            self.part.append(lower_band(ds.T @ ds, bw))
        p = n_out * n_in
        self.corners = np.array([0, n_in - 1, p - n_in, p - 1])

    def band(self, theta: np.ndarray) -> np.ndarray:
        lam = np.exp(theta[:2])
        if self.sharp is None:
            return lam[0] * self.full[0] + lam[1] * self.full[1]
        k1 = np.exp(theta[2]) - 1.0
        return sum(lam[a] * (self.full[a] + k1 * self.part[a]) for a in (0, 1))

    def log_pdet(self, theta: np.ndarray, band: np.ndarray) -> float | None:
        if self.sharp is None:
            lam = np.exp(theta[:2])
            s = lam[0] * self.e_out + lam[1] * self.e_in
            return float(np.sum(np.log(s[~self.null])))
        factor = cholesky(pinned(band, self.corners))
        return None if factor is None else log_det(factor)


def _plus(mb: np.ndarray, band: np.ndarray) -> np.ndarray:
    """M + S for bands of the same matrix size, S of the smaller bandwidth."""
    out = mb.copy()
    out[:band.shape[0]] += band
    return out


class _Criterion:
    """V(θ) of the REML (module docstring) for equations and a penalty; counts evaluations."""

    def __init__(self, eq: _Normal, pen: _Penalty, evaluations: int = 0):
        self.eq, self.pen, self.evaluations = eq, pen, evaluations

    def __call__(self, theta: np.ndarray) -> float:
        self.evaluations += 1
        s = self.pen.band(theta)
        cb = cholesky(_plus(self.eq.mb, s))
        lp = None if cb is None else self.pen.log_pdet(theta, s)
        if lp is None:
            return np.inf
        w = forward(cb, self.eq.rhs[:, 0])
        dp = max(self.eq.yy - float(w @ w), 1e-300)  # yᵀy − cᵀA⁻¹c
        return (self.eq.n - NULL_DIM) * np.log(dp) + log_det(cb) - lp


def _search_lambda(crit: _Criterion, start: np.ndarray) -> np.ndarray:
    """log λ minimizing V within ± LOG_RANGE of ``start``: the diagonal (both λ scaled
    together) walked in steps of 3 from ``start`` while V falls, then a Newton step on a
    quadratic model of V fitted to six points around the best (spacing 1; a second one,
    spacing 0.3, where the first moved more than 0.5)."""
    lo, hi = start - LOG_RANGE, start + LOG_RANGE

    def v(rho: np.ndarray) -> float:
        return crit(np.clip(rho, lo, hi))

    best, f_best = start, v(start)
    for sign in (1.0, -1.0):
        x = best + sign * 3.0
        while np.all(np.abs(x - start) <= LOG_RANGE) and (fx := v(x)) < f_best:
            best, f_best = x, fx
            x = x + sign * 3.0
    moved, f_best = _newton_step(v, best, f_best, 1.0)
    if np.max(np.abs(moved - best)) > 0.5:  # far from where it started: once more, finer
        moved, f_best = _newton_step(v, moved, f_best, 0.3)
    return np.clip(moved, lo, hi)


def _newton_step(v, x0: np.ndarray, f0: float, h: float) -> tuple[np.ndarray, float]:
    """One Newton step on the quadratic through V at x0, x0 ± h e_k and x0 + h (e_1 + e_2),
    at most 3 h long (down the gradient where the model is not convex); the better of x0 and
    the step's end."""
    e1, e2 = np.array([h, 0.0]), np.array([0.0, h])
    f = {k: v(x0 + d) for k, d in (("+1", e1), ("-1", -e1), ("+2", e2), ("-2", -e2),
                                   ("12", e1 + e2))}
    g = np.array([f["+1"] - f["-1"], f["+2"] - f["-2"]]) / (2 * h)
    h11 = (f["+1"] - 2 * f0 + f["-1"]) / h**2
    h22 = (f["+2"] - 2 * f0 + f["-2"]) / h**2
    h12 = (f["12"] - f["+1"] - f["+2"] + f0) / h**2
    hess = np.array([[h11, h12], [h12, h22]])
    if np.all(np.isfinite(hess)) and h11 > 0 and np.linalg.det(hess) > 0:
        step = -np.linalg.solve(hess, g)
    else:
        step = -g / max(float(np.linalg.norm(g)), 1e-300) * h
    norm = float(np.linalg.norm(step))
    if not np.isfinite(norm):
        return x0, f0
    step *= min(1.0, 3 * h / max(norm, 1e-300))
    candidates = [(f0, x0), (v(x0 + step), x0 + step)] + [
        (val, x0 + d) for val, d in ((f["+1"], e1), (f["-1"], -e1), (f["+2"], e2),
                                      (f["-2"], -e2), (f["12"], e1 + e2))]
    f_new, x_new = min(candidates, key=lambda c: c[0])
    return x_new, f_new


def _line_search(f, x0: float, lo: float, hi: float, step: float = 1.5) -> float:
    """x in [lo, hi] minimizing f(x): walk from x0 in steps of ``step`` down the slope, then
    the vertex of the parabola through the best point and its two neighbours."""
    x0 = float(np.clip(x0, lo, hi))
    pts = {x0: f(x0)}

    def at(x: float) -> float:
        x = float(np.clip(x, lo, hi))
        if x not in pts:
            pts[x] = f(x)
        return pts[x]

    sign = 1.0 if at(x0 + step) < pts[x0] else -1.0
    best = x0
    while lo < best + sign * step < hi and at(best + sign * step) < pts[best]:
        best += sign * step
    left, right = at(best - step), at(best + step)
    curv = left - 2 * pts[best] + right
    if curv > 0:
        vertex = best + 0.5 * step * (left - right) / curv
        at(vertex)
    return min(pts, key=pts.get)


def _search_scale(crit: _Criterion, rho: np.ndarray) -> np.ndarray:
    """``rho`` shifted along the diagonal (the ratio λ_out / λ_in kept) to minimize V."""
    return rho + _line_search(lambda t: crit(rho + t), 0.0, -LOG_RANGE, LOG_RANGE)


def _search_kappa(crit: _Criterion, rho: np.ndarray) -> float:
    """log κ in [-LOG_RANGE, 0] minimizing V at log λ = ``rho``."""
    return _line_search(lambda t: crit(np.r_[rho, t]), -3.0, -LOG_RANGE, 0.0)


def sharp_mask(net: np.ndarray, z: float) -> np.ndarray:
    """Coefficients (same shape as ``net``) bool in the stencil of a second difference, along
    either axis, that stands out of the others by more than ``z`` robust standard deviations
    (1.4826 x the median absolute second difference)."""
    mask = np.zeros(net.shape, dtype=bool)
    for axis in (0, 1):
        d = np.diff(net, n=2, axis=axis)
        out = np.abs(d) > z * max(1.4826 * float(np.median(np.abs(d))), 1e-300)
        n = out.shape[axis]
        for k in range(3):
            idx = [slice(None), slice(None)]
            idx[axis] = slice(k, k + n)
            mask[tuple(idx)] |= out
    return mask


def penalized_fit(uv: np.ndarray, y: np.ndarray, knots_u: np.ndarray, knots_v: np.ndarray,
                  extra: np.ndarray | None = None, sharp_z: float | None = SHARP_Z
                  ) -> PenalizedFit:
    """P-spline fit of y (N,) at uv (N, 2) in [0, 1]², smoothing by REML (module docstring);
    ``extra`` (N, k) are further right-hand sides fitted with the same smoothing (the
    components of a vector field); ``sharp_z`` None fits one smoothing everywhere.

    BLAS runs on one thread meanwhile (``banded.single_threaded_blas``)."""
    with single_threaded_blas():
        return _penalized_fit(uv, y, knots_u, knots_v, extra, sharp_z)


def _penalized_fit(uv: np.ndarray, y: np.ndarray, knots_u: np.ndarray, knots_v: np.ndarray,
                   extra: np.ndarray | None, sharp_z: float | None) -> PenalizedFit:
    nu, nv = len(knots_u) - DEGREE - 1, len(knots_v) - DEGREE - 1
    transposed = nu < nv  # the smaller dimension inner: bandwidth 3 n_inner + 3
    shape = (nv, nu) if transposed else (nu, nv)
    values = y[:, None] if extra is None else np.column_stack([y, extra])
    eq = _Normal.build(_design(uv, knots_u, knots_v, transposed), values, shape)
    pen = _Penalty(shape)
    crit = _Criterion(eq, pen)
    theta = _search_lambda(crit, np.log(max(eq.mb[0].mean(), 1e-300)
                                        / np.array([f[0].mean() for f in pen.full])))
    evaluations, sharp = crit.evaluations, np.zeros(len(y), dtype=bool)
    if sharp_z is not None:
        mask = sharp_mask(_solve(eq, pen, theta)[:, 0].reshape(shape), sharp_z)
        rows = eq.touching(mask)
        if mask.any() and rows.sum() < 0.5 * eq.n:
            smooth = _Criterion(eq.without(rows, values), pen, evaluations)
            rho = _search_scale(smooth, theta)
            pen = _Penalty(shape, mask)
            relaxed = _Criterion(eq, pen, smooth.evaluations)
            theta = np.r_[rho, _search_kappa(relaxed, rho)]
            evaluations, sharp = relaxed.evaluations, rows
    return _finish(eq, pen, theta, values, (knots_u, knots_v), transposed, evaluations, sharp)


def _solve(eq: _Normal, pen: _Penalty, theta: np.ndarray) -> np.ndarray:
    cb = cholesky(_plus(eq.mb, pen.band(theta)))
    return cho_solve_banded((cb, True), eq.rhs, check_finite=False)


def _trace_h2(m: sp.csr_matrix, factor: np.ndarray, probes: int = TRACE_PROBES) -> float:
    """tr(H²) = tr((A⁻¹M)²) by Hutchinson's estimator E[zᵀ A⁻¹M A⁻¹M z] over ``probes``
    Rademacher vectors of a fixed seed (the same scan gives the same figure): two banded
    solves and two products per probe, where the exact trace needs A⁻¹ dense."""
    z = np.random.default_rng(0).choice([-1.0, 1.0], size=(m.shape[0], probes))
    uv = cho_solve_banded((factor, True), np.hstack([z, m @ z]), check_finite=False)
    return float(np.mean(np.sum(uv[:, :probes] * (m @ uv[:, probes:]), axis=0)))


def _finish(eq: _Normal, pen: _Penalty, theta: np.ndarray, values: np.ndarray,
            knots: tuple[np.ndarray, np.ndarray], transposed: bool, evaluations: int,
            sharp: np.ndarray) -> PenalizedFit:
    """The fit at θ: coefficients, the band of the inverse, edf and σ̂."""
    cb = cholesky(_plus(eq.mb, pen.band(theta)))
    coef = cho_solve_banded((cb, True), eq.rhs, check_finite=False)
    z = band_inverse(cb)
    edf = band_trace(z, eq.mb)
    resid = values[:, 0] - eq.design @ coef[:, 0]
    rss = float(resid @ resid)
    scale = float(np.sqrt(rss / max(eq.n - edf, 1.0)))
    dof = eq.n - 2.0 * edf + _trace_h2(eq.m, cb)
    sigma = float(np.sqrt(rss / max(dof, 1.0)))
    lam = np.exp(theta[:2])
    lam_u, lam_v = (lam[1], lam[0]) if transposed else (lam[0], lam[1])
    kappa = float(np.exp(theta[2])) if len(theta) > 2 else 1.0
    n_sharp = 0 if pen.sharp is None else int(pen.sharp.sum())
    smoothing = Smoothing(float(lam_u), float(lam_v), kappa, n_sharp, edf, sigma, scale, eq.n,
                          eq.mb.shape[1], evaluations)
    net = coef.reshape(*eq.shape, -1)
    if transposed:
        net = np.swapaxes(net, 0, 1)
    return PenalizedFit(*knots, np.ascontiguousarray(net), smoothing, z, transposed, sharp)
