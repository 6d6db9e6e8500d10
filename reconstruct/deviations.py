"""Signed normal deviations against the nominal flank and their split into form terms.

Deviations are mm inside the code (material beyond nominal > 0); reports convert to µm.
Face and profile are the normalized flank coordinates (toe -1 .. heel +1, root -1 .. tip +1).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import scipy.sparse as sp

from toothscan.geometry.flank import Projection
from toothscan.reconstruct.nurbs import NurbsSurface, averaged_knots, fit_scattered

FORM_TERMS = ("offset", "pressure_angle", "spiral_angle", "profile_crowning",
              "lengthwise_crowning", "twist")


class Flank(Protocol):
    """The nominal flank seam (geometry.flank.NominalFlank, docs/interfaces.md)."""

    def project(self, points: np.ndarray) -> Projection: ...

    def evaluate(self, face: Any, profile: Any) -> tuple[np.ndarray, ...]: ...


@dataclass
class DeviationSurface:
    """Deviation d (N,) mm of each surface point from the reference along its normal, with
    the reference foot normals (N, 3), face/profile (N,), and plane coordinates st (N, 2) mm."""

    d: np.ndarray
    normals: np.ndarray
    face: np.ndarray
    profile: np.ndarray
    st: np.ndarray
    reference: str


def plane_coordinates(points: np.ndarray) -> np.ndarray:
    """Coordinates (N, 2) mm in the best-fit plane of the points (principal axes)."""
    c = points - points.mean(axis=0)
    _, _, vt = np.linalg.svd(c[:: max(1, len(c) // 20000)], full_matrices=False)
    return c @ vt[:2].T


def flank_coordinates(points: np.ndarray, face: np.ndarray, profile: np.ndarray
                      ) -> np.ndarray:
    """(face, profile) scaled to mm (N, 2): the scales are the column norms of the linear
    least-squares map (1, face, profile) -> point, so that the form terms (quadratic in face
    and profile) stay quadratic in these coordinates."""
    a = np.stack([np.ones_like(face), face, profile], axis=1)
    coef, *_ = np.linalg.lstsq(a, points, rcond=None)
    scale = np.linalg.norm(coef[1:], axis=1)
    return np.stack([face, profile], axis=1) * scale


def against_nominal(points: np.ndarray, flank: Flank) -> DeviationSurface:
    """Signed normal distance of each point from the nominal flank (> 0 outside material);
    plane coordinates are the flank coordinates scaled to mm."""
    proj = flank.project(points)
    face, profile = np.asarray(proj.face, float), np.asarray(proj.profile, float)
    return DeviationSurface(np.asarray(proj.distance, float), np.asarray(proj.normal, float),
                            face, profile, flank_coordinates(points, face, profile), "nominal")


def robust_fit(points: np.ndarray, uv: np.ndarray, n_ctrl: int = 6,
               iterations: int = 4) -> NurbsSurface:
    """Robust best-fit smooth surface: bicubic least squares with ``n_ctrl`` x ``n_ctrl``
    control points, refitted with Tukey biweights so that local wear barely pulls it."""
    tu = averaged_knots(np.quantile(uv[:, 0], np.linspace(0, 1, 4 * n_ctrl)), n_ctrl)
    tv = averaged_knots(np.quantile(uv[:, 1], np.linspace(0, 1, 4 * n_ctrl)), n_ctrl)
    w = np.ones(len(points))
    for _ in range(iterations):
        surf = fit_scattered(uv, points, tu, tv, w, ridge=1e-8)
        n = surf.normals(uv)
        d = np.einsum("ij,ij->i", points - surf.points(uv), n)
        s = 1.4826 * np.median(np.abs(d - np.median(d))) + 1e-12
        r = d / (4.685 * s)
        w = np.where(np.abs(r) < 1, (1 - r * r) ** 2, 0.0) + 1e-6
    return surf


def against_best_fit(points: np.ndarray, uv: np.ndarray, orient: np.ndarray,
                     surf: NurbsSurface | None = None) -> DeviationSurface:
    """Deviation from the robust best-fit surface (used when no nominal is known);
    face/profile are 2v - 1 and 2u - 1."""
    surf = surf or robust_fit(points, uv)
    n = surf.normals(uv)
    n *= np.where(np.einsum("ij,ij->i", n, orient) < 0, -1.0, 1.0)[:, None]
    d = np.einsum("ij,ij->i", points - surf.points(uv), n)
    return DeviationSurface(d, n, 2 * uv[:, 1] - 1, 2 * uv[:, 0] - 1,
                            plane_coordinates(points), "best-fit")


def form_basis(face: np.ndarray, profile: np.ndarray) -> np.ndarray:
    """Columns (each coefficient is mm at the flank edge): offset, pressure angle (p),
    spiral angle (f), profile crowning (1/3 - p^2, centre minus edge), lengthwise crowning
    (1/3 - f^2), twist (f p). The simulator's form error (simulator/wear.py) is the same
    polynomial in the same coordinates; docs/reconstruction.md §4.9 says where each term is
    read on the flank and its sign."""
    f, p = face, profile
    return np.stack([np.ones_like(f), p, f, 1.0 / 3.0 - p * p, 1.0 / 3.0 - f * f, f * p],
                    axis=1)


def split_form(face: np.ndarray, profile: np.ndarray, d: np.ndarray,
               use: np.ndarray | None = None, sigma: float | None = None,
               iterations: int = 10) -> tuple[dict[str, float], np.ndarray]:
    """Least-squares form terms (coefficients in mm) and the form part of d at every point.

    The fit starts on the ``use`` points (the unworn ones; all by default). With ``sigma``
    it is then refitted one-sidedly: wear only removes material, so points more than
    2 sigma below the current form surface get weight 0.01 and all others weight 1. This
    finds the unworn envelope even when the wear regions split the unworn flank or cover
    most of it (a fit on the unworn points alone then extrapolates its crowning terms).
    """
    a = form_basis(face, profile)
    w = np.ones(len(d)) if use is None or use.sum() < 12 else np.where(use, 1.0, 1e-3)
    for _ in range(1 + (iterations if sigma is not None else 0)):
        aw = a * w[:, None]
        coef = np.linalg.solve(aw.T @ a + 1e-15 * np.eye(a.shape[1]), aw.T @ d)
        if sigma is not None:
            w = np.where(d - a @ coef < -2.0 * sigma, 0.01, 1.0)
    return dict(zip(FORM_TERMS, map(float, coef), strict=True)), a @ coef


UNWORN_K = 3.0
"""Noise sigmas of the smoothed residual below which a point counts as worn in
:func:`unworn_form`."""
MIN_UNWORN = 24
"""Fewest points :func:`unworn_form` fits the six form terms on."""


@dataclass
class FormFit:
    """The form terms of the unworn flank: coefficients (mm at the flank edge), the form
    part of d at every point (mm), the points the final fit used, and how it got there."""

    terms: dict[str, float]
    form: np.ndarray
    unworn: np.ndarray
    iterations: int
    method: str


def smoothing_operator(faces: np.ndarray, n: int) -> tuple[sp.csr_matrix, np.ndarray]:
    """Mean over each vertex and its mesh neighbours (a sparse (n, n) matrix), and the factor
    by which it shrinks independent noise (1 / sqrt(neighbourhood size))."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.concatenate([e, e[:, ::-1], np.repeat(np.arange(n), 2).reshape(-1, 2)])
    a = sp.csr_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    a.data[:] = 1.0  # duplicate edges (two triangles share one) summed: count once
    size = np.asarray(a.sum(axis=1)).ravel()
    return sp.diags(1.0 / size) @ a, 1.0 / np.sqrt(size)


def unworn_form(face: np.ndarray, profile: np.ndarray, d: np.ndarray, faces: np.ndarray,
                sigma: float, k: float = UNWORN_K, iterations: int = 30) -> FormFit:
    """Form terms of the unworn flank, fitted on the points that no wear reaches.

    Wear only removes material, and it fades out smoothly at the edges of a wear region:
    points there lie below the unworn form by less than the noise, one by one, but not on
    average. Starting from the one-sided envelope (:func:`split_form`), a point counts as worn
    when the mean residual over it and its mesh neighbours lies more than ``k`` times that
    mean's noise (sigma / sqrt(neighbourhood size)) below the form; the form is refitted by
    least squares on the other points, until the set stops changing. A fit on every point
    not flagged by single-point residuals (the one-sided envelope) takes in the faint edges
    of a wide wear band and reads them as less crowning (1.5 µm cut, 0.3-0.7 µm found).
    With fewer than :data:`MIN_UNWORN` points left, the one-sided envelope is kept.
    """
    a = form_basis(face, profile)
    terms, form = split_form(face, profile, d, None, sigma)
    if len(d) < MIN_UNWORN:
        return FormFit(terms, form, np.ones(len(d), dtype=bool), 0, "one-sided envelope")
    smooth, gain = smoothing_operator(faces, len(d))
    worn = np.zeros(len(d), dtype=bool)
    seen: set[bytes] = set()
    steps = 0
    while steps < iterations:
        flagged = smooth @ (d - form) < -k * sigma * gain
        key = np.packbits(flagged).tobytes()
        if np.array_equal(flagged, worn) or key in seen or (~flagged).sum() < MIN_UNWORN:
            break
        seen.add(key)
        worn, steps = flagged, steps + 1
        form = a @ np.linalg.lstsq(a[~worn], d[~worn], rcond=None)[0]
    coef = np.linalg.lstsq(a[~worn], d[~worn], rcond=None)[0]
    return FormFit(dict(zip(FORM_TERMS, map(float, coef), strict=True)), a @ coef, ~worn,
                   steps, "least squares on the unworn points")
