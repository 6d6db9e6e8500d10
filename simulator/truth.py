"""The true (worn) flank and the ground truth that tests and benchmarks read.

The true flank of one side is the nominal flank displaced along its unit normal N by the
scenario's deviation d(face, profile), mm:  S = P + d·N  (gear frame of tooth 0). Its normal
comes from the exact tangents S_f = P_f + d_f·N + d·N_f (and likewise along profile), with the
nominal normal's derivatives N_f, N_p taken by central differences (step :data:`NORMAL_STEP` in
normalized coordinates; their error, times d of a few µm, is far below 1e-9 mm).

The nominal flank is any object with ``evaluate(face, profile, derivatives=False)``,
``project(points)`` and ``teeth`` as described in docs/interfaces.md. For a member cut with
other settings than the design's (``SimInstrument(..., cut=...)``) it is the flank those
settings generate, and the deviation holds only the wear and pits; the ground truth then
measures the form against the design's flank (:meth:`GroundTruth.form`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from toothscan.simulator.wear import Deviation

NORMAL_STEP = 1e-5
"""Central-difference step for the nominal normal's derivatives, normalized units."""


def rotation_z(angle: np.ndarray) -> np.ndarray:
    """Rotation matrices about z, shape (..., 3, 3), angle in rad."""
    c, s = np.cos(angle), np.sin(angle)
    z, o = np.zeros_like(c), np.ones_like(c)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)],
                    -2)


class TrueFlank:
    """One worn flank side of tooth 0: nominal flank + deviation along the nominal normal."""

    def __init__(self, nominal: Any, deviation: Deviation) -> None:
        self.nominal = nominal
        self.deviation = deviation

    def point(self, face: np.ndarray, profile: np.ndarray) -> np.ndarray:
        """True flank points (..., 3), mm, tooth-0 frame."""
        P, N = self.nominal.evaluate(face, profile)
        d = self.deviation.evaluate(face, profile)[0]
        return P + d[..., None] * N

    def evaluate(self, face: np.ndarray, profile: np.ndarray) -> tuple[np.ndarray, ...]:
        """``(S, n, S_f, S_p)``: true point, true unit normal (out of the material) and the
        tangents dS/dface, dS/dprofile, each (..., 3), mm, tooth-0 frame."""
        return self.evaluate_all(face, profile)[:4]

    def evaluate_all(self, face: np.ndarray, profile: np.ndarray) -> tuple[np.ndarray, ...]:
        """``(S, n, S_f, S_p, N_f, N_p)``: :meth:`evaluate` plus the nominal normal's
        derivatives along face and profile (per unit coordinate)."""
        f, p = np.broadcast_arrays(np.asarray(face, float), np.asarray(profile, float))
        P, N, Pf, Pp = self.nominal.evaluate(f, p, derivatives=True)
        h = NORMAL_STEP
        _, Nh = self.nominal.evaluate(np.stack([f + h, f - h, f, f]),
                                      np.stack([p, p, p + h, p - h]))
        Nf = (Nh[0] - Nh[1]) / (2.0 * h)
        Np = (Nh[2] - Nh[3]) / (2.0 * h)
        d, df, dp = self.deviation.evaluate(f, p)
        d, df, dp = d[..., None], df[..., None], dp[..., None]
        S = P + d * N
        Sf = Pf + df * N + d * Nf
        Sp = Pp + dp * N + d * Np
        n = np.cross(Sf, Sp)
        n *= np.sign(np.sum(n * N, axis=-1, keepdims=True)) / np.linalg.norm(n, axis=-1,
                                                                              keepdims=True)
        return S, n, Sf, Sp, Nf, Np


class GroundTruth:
    """Ground truth of the simulated member, for tests and benchmarks only (never a protocol).

    ``side`` is 'concave' or 'convex'; ``tooth`` k is tooth 0 rotated by 2πk/teeth about z.
    ``design`` (the design's nominal flanks) is given when the true flanks were cut with other
    settings: the form is then their displacement from the design's flanks.
    """

    def __init__(self, flanks: dict[str, TrueFlank], teeth: int,
                 design: dict[str, Any] | None = None) -> None:
        self.flanks = flanks
        self.teeth = teeth
        self.design = design

    def point(self, face: np.ndarray, profile: np.ndarray, side: str = "concave",
              tooth: int = 0) -> np.ndarray:
        """True flank point (..., 3), mm, gear frame."""
        q = self.flanks[side].point(face, profile)
        return q @ rotation_z(np.asarray(2.0 * np.pi * tooth / self.teeth)).T

    def deviation(self, face: np.ndarray, profile: np.ndarray, side: str = "concave"
                  ) -> np.ndarray:
        """Full normal deviation from nominal (form + wear + pits), mm."""
        if self.design is None:
            return self.flanks[side].deviation.evaluate(face, profile)[0]
        return self.form(face, profile, side) + self.depth(face, profile, side)

    def form(self, face: np.ndarray, profile: np.ndarray, side: str = "concave") -> np.ndarray:
        """Normal deviation of the unworn flank from the design's nominal flank, mm, at the
        design flank's (face, profile): the scenario's form error, or for a cut member the
        distance along the design normal to the flank the cut settings generate."""
        if self.design is None:
            return self.flanks[side].deviation.form.evaluate(face, profile)[0]
        f, p = np.broadcast_arrays(np.asarray(face, float), np.asarray(profile, float))
        points, _ = self.design[side].evaluate(f.ravel(), p.ravel())
        return -self.flanks[side].nominal.project(points).distance.reshape(f.shape)

    def depth(self, face: np.ndarray, profile: np.ndarray, side: str = "concave") -> np.ndarray:
        """Wear + pit displacement, mm (<= 0)."""
        return self.flanks[side].deviation.depth(face, profile)

    def label(self, face: np.ndarray, profile: np.ndarray, side: str = "concave") -> np.ndarray:
        """Worn (wear + pits deeper than 1 µm) at (face, profile)."""
        return self.flanks[side].deviation.label(face, profile)
