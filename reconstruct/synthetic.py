"""Analytic flank patches with planted form error and wear, for tests and benchmarks.

The nominal patch is a doubly curved surface of gear-flank size with the NominalFlank API
(``project``, ``evaluate``); the true flank is the nominal displaced along its normal by
d(face, profile) (form terms, wear patches with d < 0, pits). ``scan`` probes it like a ball
probe: the reported centre is the true contact point plus r times the true normal, plus noise.
mm throughout.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from toothscan.geometry.flank import Projection
from toothscan.reconstruct.scan import Scan


@dataclass
class Patch:
    """Wear patch: ellipse centred (face, profile) with half-axes, depth mm, edge width."""

    face: float
    profile: float
    a: float
    b: float
    depth: float
    edge: float = 0.25

    def depth_at(self, f: np.ndarray, p: np.ndarray) -> np.ndarray:
        rho = np.sqrt(((f - self.face) / self.a) ** 2 + ((p - self.profile) / self.b) ** 2)
        x = np.clip((1.0 - rho) / self.edge, 0.0, 1.0)
        return self.depth * x * x * (3 - 2 * x)


@dataclass
class SyntheticFlank:
    """z = -(x^2 / 2Rx + y^2 / 2Ry) + twist x y over x = -half_face f, y = half_profile p.

    Oriented like a convex gear flank: (along profile) x (along face) points out of the
    material (+z)."""

    half_face: float = 20.0
    half_profile: float = 5.0
    rx: float = 150.0
    ry: float = 40.0
    twist: float = 2e-4
    form: dict[str, float] = field(default_factory=dict)
    patches: list[Patch] = field(default_factory=list)
    teeth: int = 37

    def _xyz(self, f: np.ndarray, p: np.ndarray) -> np.ndarray:
        x, y = -self.half_face * f, self.half_profile * p
        z = -(x * x / (2 * self.rx) + y * y / (2 * self.ry)) + self.twist * x * y
        return np.stack([x, y, z], axis=-1)

    def evaluate(self, face, profile, derivatives: bool = False):
        """Point and unit normal out of the material (+z side) at (face, profile)."""
        f, p = np.broadcast_arrays(np.asarray(face, float), np.asarray(profile, float))
        pt = self._xyz(f, p)
        x, y = pt[..., 0], pt[..., 1]
        zx = -x / self.rx + self.twist * y
        zy = -y / self.ry + self.twist * x
        n = np.stack([-zx, -zy, np.ones_like(zx)], axis=-1)
        n /= np.linalg.norm(n, axis=-1, keepdims=True)
        if not derivatives:
            return pt, n
        one, zero = np.ones_like(x), np.zeros_like(x)
        pf = -self.half_face * np.stack([one, zero, zx], axis=-1)
        pp = self.half_profile * np.stack([zero, one, zy], axis=-1)
        return pt, n, pf, pp

    def project(self, points: np.ndarray) -> Projection:
        """Closest nominal point: foot, normal, face, profile, signed distance (> 0 outside)."""
        q = np.atleast_2d(points)
        f = -q[:, 0] / self.half_face
        p = q[:, 1] / self.half_profile
        for _ in range(30):
            pt, n, pf, pp = self.evaluate(f, p, derivatives=True)
            r = pt - q
            g = np.stack([np.einsum("ij,ij->i", r, pf), np.einsum("ij,ij->i", r, pp)], 1)
            a = np.einsum("ij,ij->i", pf, pf)
            b = np.einsum("ij,ij->i", pf, pp)
            c = np.einsum("ij,ij->i", pp, pp)
            det = a * c - b * b
            df = (c * g[:, 0] - b * g[:, 1]) / det
            dp = (a * g[:, 1] - b * g[:, 0]) / det
            f, p = f - df, p - dp
            if max(np.abs(df).max(), np.abs(dp).max()) < 1e-14:
                break
        foot, n = self.evaluate(f, p)
        return Projection(foot, n, f, p, np.einsum("ij,ij->i", q - foot, n))

    def displacement(self, f: np.ndarray, p: np.ndarray) -> np.ndarray:
        """d(face, profile) mm: form terms (reconstruct.deviations.form_basis) minus wear."""
        fm = self.form
        d = (fm.get("offset", 0.0) + fm.get("pressure_angle", 0.0) * p
             + fm.get("spiral_angle", 0.0) * f
             + fm.get("profile_crowning", 0.0) * (1.0 / 3.0 - p * p)
             + fm.get("lengthwise_crowning", 0.0) * (1.0 / 3.0 - f * f)
             + fm.get("twist", 0.0) * f * p)
        for patch in self.patches:
            d = d - patch.depth_at(f, p)
        return d

    def wear_depth(self, f: np.ndarray, p: np.ndarray) -> np.ndarray:
        return sum((patch.depth_at(f, p) for patch in self.patches), np.zeros_like(f))

    def true_surface(self, f: np.ndarray, p: np.ndarray, h: float = 1e-6):
        """True flank point and unit normal at (face, profile)."""
        def t(ff, pp):
            pt, n = self.evaluate(ff, pp)
            return pt + self.displacement(ff, pp)[..., None] * n

        pt = t(f, p)
        tf = (t(f + h, p) - t(f - h, p)) / (2 * h)
        tp = (t(f, p + h) - t(f, p - h)) / (2 * h)
        n = np.cross(tp, tf)
        n /= np.linalg.norm(n, axis=-1, keepdims=True)
        return pt, n

    def true_distance(self, points: np.ndarray) -> np.ndarray:
        """Signed distance (mm) of points from the true flank (first order in d)."""
        proj = self.project(points)
        return proj.distance - self.displacement(proj.face, proj.profile)

    def lines(self, n_lines: int, m: int, slant: float = 0.3,
              face: tuple[float, float] = (-0.85, 0.85)) -> tuple[np.ndarray, np.ndarray]:
        """(face, profile) of n_lines x m targets: lines toe to heel, points root to tip,
        slanted like contact lines."""
        fk = np.linspace(face[0], face[1], n_lines)[:, None]
        pj = np.linspace(-0.9, 0.9, m)[None, :]
        return np.broadcast_to(fk + slant * pj * 0.1, (n_lines, m)), np.broadcast_to(
            pj, (n_lines, m))

    def scan(self, f: np.ndarray, p: np.ndarray, radius: float, sigma: float = 0.0,
             seed: int = 0, with_normals: bool = True) -> Scan:
        """Probe the true flank at targets (n_lines, m): ball centres plus noise."""
        rng = np.random.default_rng(seed)
        pt, n = self.true_surface(f, p)
        c = pt + radius * n + rng.normal(scale=sigma, size=pt.shape)
        n_lines, m = f.shape
        nominal = self.evaluate(f, p)[1].reshape(-1, 3) if with_normals else None
        return Scan.from_arrays(c.reshape(-1, 3), np.repeat(np.arange(n_lines), m),
                                np.tile(np.arange(m), n_lines), nominal, source="synthetic",
                                min_lines=1)
