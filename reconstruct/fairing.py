"""Capped Farin fairing of a NURBS surface (docs/reconstruction.md §4.6): noisy control
points are moved by knot removal and reinsertion, at most ``cap`` mm, so real wear is kept."""

from __future__ import annotations

from typing import Any

import numpy as np

from toothscan.reconstruct.nurbs import NurbsSurface, greville


def farin_fair_curve(ctrl: np.ndarray, knots: np.ndarray, index: np.ndarray) -> np.ndarray:
    """Faired positions of cubic control points ``index`` (2 <= u <= n-3) by knot removal and
    reinsertion (Farin; docs/reconstruction.md §4.6). ``ctrl`` is (n, ...) with the curve
    axis first."""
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
    info = {"applied": True, "faired_vertices": int(flagged.sum()),
            "max_move_um": float(np.linalg.norm(move, axis=-1).max() * 1e3)}
    return surf.with_net(ctrl + move), info
