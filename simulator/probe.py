"""Ball probe: where a ball of radius r, moved along an approach direction, touches a surface.

Probing a target moves the ball centre from the probe-centre target c0 along −a (a: the
approach normal, unit, out of the material) until the ball touches the true flank. At contact
the centre is c = q + r·n(q), q on the true flank and n its unit normal, and c = c0 − t·a, t the
travel (mm; t > 0: the surface lies below the target). The contact solves, per target,

    F(face, profile, t) = S(face, profile) + r·n(face, profile) − c0 + t·a = 0

by vectorized Newton over all targets at once, warm-started from the projection of c0 on the
nominal flank (or a given start). The Jacobian columns along face and profile are first
S_f + r·N_f and S_p + r·N_p (the true normal's derivatives approximated by the nominal
normal's, an error of the order of r times the deviation's curvature), the one along t is a;
after :data:`ANALYTIC_STEPS` iterations Broyden updates refine it, which restores fast
convergence on pits. The residual itself is exact: converged contacts satisfy
|F| <= :data:`TOLERANCE`, so the noise-free centre is at distance r from the true flank along
its normal to that precision.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from toothscan.simulator.truth import TrueFlank

TOLERANCE = 1e-9
"""Newton residual bound |F|, mm (the nominal flank's own solve is good to about 1e-10 mm)."""
MAX_ITER = 30
ANALYTIC_STEPS = 2
"""Newton iterations with the analytic Jacobian estimate before Broyden updates take over."""
MAX_STEP = 0.25
"""Largest Newton step in face or profile per iteration, normalized units."""


@dataclass
class Contact:
    """Ball contacts of m targets: centre c and contact point q (m, 3) mm, true normal n (m, 3),
    flank coordinates (m,), travel t (m,) mm along −a, ``ok`` False where Newton failed."""

    centre: np.ndarray
    point: np.ndarray
    normal: np.ndarray
    face: np.ndarray
    profile: np.ndarray
    travel: np.ndarray
    ok: np.ndarray


def touch(
    flank: TrueFlank,
    targets: np.ndarray,
    approach: np.ndarray,
    radius: float,
    start: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> Contact:
    """Exact ball contacts for probe-centre targets (m, 3) and approach normals (m, 3), mm.

    ``start``: optional warm start (face, profile, travel); by default the projection of the
    targets on the nominal flank.
    """
    c0 = np.asarray(targets, dtype=float).reshape(-1, 3)
    a = np.asarray(approach, dtype=float).reshape(-1, 3)
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    if start is None:
        _, _, f, p, dist = flank.nominal.project(c0)
        d = flank.deviation.evaluate(f, p)[0]
        t = np.asarray(dist, float) - radius - d
    else:
        f, p, t = (np.array(x, dtype=float).reshape(-1) for x in start)
    f, p, t = np.array(f, float), np.array(p, float), np.array(t, float)
    m = len(c0)
    S, n = np.full((m, 3), np.nan), np.full((m, 3), np.nan)
    ok = np.zeros(m, dtype=bool)
    todo = np.arange(m)
    J = F_old = dx = np.empty(0)
    for it in range(MAX_ITER):
        Si, ni, Sf, Sp, Nf, Np = flank.evaluate_all(f[todo], p[todo])
        S[todo], n[todo] = Si, ni
        F = Si + radius * ni - c0[todo] + t[todo, None] * a[todo]
        if it < ANALYTIC_STEPS:
            J = np.stack([Sf + radius * Nf, Sp + radius * Np, a[todo]], axis=-1)
        else:  # Broyden update of the Jacobian from the last step
            y = F - F_old - np.einsum("mij,mj->mi", J, dx)
            dd = np.maximum(np.einsum("mi,mi->m", dx, dx), 1e-300)
            J = J + y[:, :, None] * dx[:, None, :] / dd[:, None, None]
        done = np.linalg.norm(F, axis=1) <= TOLERANCE
        ok[todo] = done
        todo, F, J = todo[~done], F[~done], J[~done]
        if not todo.size:
            break
        with np.errstate(all="ignore"):
            dx = np.linalg.solve(J, -F[..., None])[..., 0]
        dx = np.where(np.isfinite(dx), dx, 0.0)
        dx *= np.minimum(1.0, MAX_STEP / np.maximum(np.abs(dx[:, :2]).max(axis=1), 1e-300))[:, None]
        F_old = F
        f[todo] += dx[:, 0]
        p[todo] += dx[:, 1]
        t[todo] += dx[:, 2]
    else:
        S[todo], n[todo] = flank.evaluate(f[todo], p[todo])[:2]
    return Contact(centre=S + radius * n, point=S, normal=n, face=f, profile=p, travel=t, ok=ok)
