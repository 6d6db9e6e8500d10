"""Corrective machine settings: the settings change that best explains a measured form
deviation, by regularized least squares on the sensitivity matrix (docs/closed-loop.md).

Input: per measured flank the normal deviations d (mm) at flank coordinates (face, profile),
with a first guess of the worn points. The deviation is modelled as the flank motion that a
machine error delta (operator units: mm, degrees, ratio) makes, d ~ S delta
(:mod:`geometry.sensitivity`), fitted to the *unworn envelope*: wear only removes material,
so points more than :data:`ONE_SIDED` sigma below the fitted flank get weight 0.01 and are
refitted (as the form split of the reconstruction does). Then:

1. Columns are scaled by the resolution asked of each unit (:data:`RESOLUTION`, the smallest
   machine error worth correcting), so a column is the flank motion (mm) one resolution step
   makes.
2. Variables are taken in the order asked; one is kept when, with it, every kept variable is
   still resolved: its noise uncertainty is at most one resolution step. A variable that is
   not is *merged*: its effect is a near-combination of the kept ones (named, with how far
   their effects are apart), which carry it; one without effect on the measured points is
   dropped. So nearly collinear settings never get large opposite corrections.
3. The kept set is solved by truncated SVD (the singular values are reported), then refined
   by Gauss-Newton on the exact flanks: each step regenerates the flanks the estimated
   settings cut and takes their distance along the design normal at the measured points.
4. The correction is minus the estimated error; its uncertainty is sigma times the square
   root of the covariance diagonal, sigma the residual RMS of the unworn points.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from toothscan.geometry.design import Design, Member
from toothscan.geometry.errors import BadInput
from toothscan.geometry.flank import NominalFlank, nominal_flank
from toothscan.geometry.machine import Machine
from toothscan.geometry.sensitivity import flank_sensitivity
from toothscan.geometry.variables import check_variables, shared, variable

RESOLUTION = {"mm": 0.01, "deg": 0.005, "ratio": 1e-5}
"""The 1-sigma noise uncertainty a kept variable must reach, per unit: the small end of
realistic machine errors (the ratio of roll's is relative: times the ratio)."""
SIGMA_FLOOR = 1e-4
"""mm: the noise assumed at least when deciding what the measurement resolves."""
ONE_SIDED = 3.0
"""Points more than this many sigma below the fitted flank are taken as worn."""
WORN_WEIGHT = 0.01
WEAR_DEPTH = 1e-3
"""mm: a point is worn when it lies this far (and 3 sigma) below the fitted flank."""
WORN_FRACTION = 0.02
"""A run is worn when at least this fraction of its points is."""
DIAL = {"mm": 1e-5, "deg": 1e-6, "ratio": 1e-8}
"""Corrections are rounded to these steps (their flank effect is below 0.01 µm)."""
MIN_POINTS_PER_VARIABLE = 3
IRLS_STEPS = 10
NEWTON_STEPS = 4
NEWTON_TOL = 1e-5
"""mm: Gauss-Newton stops when its step moves the flank less than this."""
RCOND = 1e-10


@dataclass(frozen=True)
class FlankData:
    """The measured deviation of one flank: flank coordinates, normal deviation d (mm, > 0
    material beyond nominal) and a first guess of the worn points, each (N,)."""

    side: str
    face: np.ndarray
    profile: np.ndarray
    d: np.ndarray
    worn: np.ndarray


@dataclass(frozen=True)
class Unknown:
    """One unknown of the fit: a variable and the flanks whose setting it changes (both when
    the design's flanks share the setting and it is not freed)."""

    name: str
    sides: tuple[str, ...]
    unit: str
    resolution: float

    @property
    def label(self) -> str:
        return self.name if len(self.sides) > 1 else f"{self.sides[0]}.{self.name}"


@dataclass
class Estimate:
    """The answer for one unknown: the correction to dial (operator units) and its 1-sigma
    uncertainty, or why it was not solved for (``note``; ``merged_into`` the kept unknowns
    that carry its effect)."""

    unknown: Unknown
    kept: bool
    correction: float = 0.0
    uncertainty: float | None = None
    note: str = ""
    merged_into: list[str] = field(default_factory=list)


@dataclass
class Correction:
    """The fitted correction of one member: estimates in the order asked, the singular values
    of the kept (scaled) set and of all asked, µm RMS of flank motion per resolution step; the
    noise sigma (mm); per point (all flanks stacked) the side, deviation d, the flank motion
    the estimated error makes (``explained``), the weight (1 unworn, 0.01 worn); and the
    wear found below the fitted flank."""

    member: str
    sides: list[str]
    estimates: list[Estimate]
    singular_values_um: list[float]
    asked_singular_values_um: list[float]
    sigma: float
    side_of_point: np.ndarray
    face: np.ndarray
    profile: np.ndarray
    d: np.ndarray
    explained: np.ndarray
    weights: np.ndarray
    worn_fraction: float
    wear_depth: float
    iterations: int

    @property
    def kept(self) -> list[Estimate]:
        return [e for e in self.estimates if e.kept]

    @property
    def condition(self) -> float:
        s = self.singular_values_um
        return s[0] / s[-1] if s else float("inf")

    @property
    def residual(self) -> np.ndarray:
        """What the correction leaves: d minus the explained flank motion, mm."""
        return self.d - self.explained

    @property
    def worn(self) -> bool:
        return self.worn_fraction >= WORN_FRACTION

    def changes(self) -> dict[tuple[str, str], float]:
        """{(side, variable): correction} for every kept unknown and each flank it changes."""
        return {(side, e.unknown.name): e.correction for e in self.kept
                for side in e.unknown.sides if e.correction != 0.0}


def unknowns(member: Member, sides: Sequence[str], names: Sequence[str],
             free: Sequence[str] = ()) -> list[Unknown]:
    """The unknowns for these measured flanks: one per variable shared by both flanks of the
    design (unless freed), else one per measured flank."""
    names = check_variables(names, member)
    for name in free:
        variable(name)
        if name not in names:
            raise BadInput(f"--free {name}: not among the variables asked ({', '.join(names)})")
    out = []
    ratio = member.settings(sides[0]).ratio_of_roll
    for name in names:
        v = variable(name)
        resolution = RESOLUTION[v.unit] * (ratio if v.unit == "ratio" else 1.0)
        if shared(member, name) and name not in free:
            out.append(Unknown(name, ("concave", "convex"), v.unit, resolution))
        else:
            out += [Unknown(name, (side,), v.unit, resolution) for side in sides]
    return out


def _matrix(flanks: dict[str, NominalFlank], data: Sequence[FlankData],
            unknowns_: Sequence[Unknown]) -> np.ndarray:
    """Sensitivity (N, k) of all measured points (flanks stacked), mm per operator unit."""
    blocks = []
    for fd in data:
        names = [u.name for u in unknowns_]
        s = flank_sensitivity(flanks[fd.side], fd.face, fd.profile, names)
        acts = np.array([fd.side in u.sides for u in unknowns_])
        blocks.append(s * acts)
    return np.concatenate(blocks)


def _solve(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Weighted least squares by truncated SVD (singular values below RCOND of the largest
    are dropped)."""
    sw = np.sqrt(w)
    u, s, vt = np.linalg.svd(sw[:, None] * a, full_matrices=False)
    keep = s > RCOND * s[0]
    return vt[keep].T @ ((u[:, keep].T @ (sw * b)) / s[keep])


def _covariance(a: np.ndarray, w: np.ndarray) -> np.ndarray:
    """(A^T W A)^+ by truncated SVD."""
    _, s, vt = np.linalg.svd(np.sqrt(w)[:, None] * a, full_matrices=False)
    keep = s > RCOND * s[0]
    return (vt[keep].T / s[keep] ** 2) @ vt[keep]


def _uncertainty(a: np.ndarray, w: np.ndarray, sigma: float) -> np.ndarray:
    """Noise uncertainty of each column's coefficient (inf for a rank-deficient set)."""
    _, s, vt = np.linalg.svd(np.sqrt(w)[:, None] * a, full_matrices=False)
    if s[-1] <= RCOND * s[0]:
        return np.full(a.shape[1], np.inf)
    return sigma * np.sqrt(np.sum((vt / s[:, None]) ** 2, axis=0))


def _singular_um(a: np.ndarray, w: np.ndarray) -> list[float]:
    if a.shape[1] == 0:
        return []
    s = np.linalg.svd(np.sqrt(w / w.sum())[:, None] * a, compute_uv=False)
    return [float(x) * 1e3 for x in s]


def _select(a: np.ndarray, w: np.ndarray, sigma: float, unknowns_: Sequence[Unknown]
            ) -> tuple[list[int], list[Estimate]]:
    """Greedy selection in the order asked (module docstring, step 2)."""
    sw = np.sqrt(w)[:, None] * a
    norms = np.linalg.norm(sw, axis=0)
    keep: list[int] = []
    estimates = []
    for k, unk in enumerate(unknowns_):
        if norms[k] <= 1e-9 * norms.max():
            estimates.append(Estimate(unk, False, note="no effect on the measured flank"))
            continue
        trial = keep + [k]
        if np.all(_uncertainty(a[:, trial], w, sigma) <= 1.0):
            keep = trial
            estimates.append(Estimate(unk, True))
        elif not keep or sigma / norms[k] > 1.0:
            rms = norms[k] / np.sqrt(w.sum()) * 1e3
            estimates.append(Estimate(unk, False, note=(
                f"too small an effect to measure: a change of {unk.resolution:g} "
                f"{unk.unit} moves the flank by only {rms:.3g} µm RMS")))
        else:
            estimates.append(_merged(sw, keep, k, unknowns_))
    return keep, estimates


def _merged(sw: np.ndarray, keep: list[int], k: int, unknowns_: Sequence[Unknown]) -> Estimate:
    """A variable whose effect the kept ones nearly reproduce: name them and how alike."""
    coef, *_ = np.linalg.lstsq(sw[:, keep], sw[:, k], rcond=None)
    apart = np.linalg.norm(sw[:, k] - sw[:, keep] @ coef) / np.linalg.norm(sw[:, k])
    share = np.abs(coef) * np.linalg.norm(sw[:, keep], axis=0)
    into = [unknowns_[keep[j]].label for j in np.argsort(-share) if share[j] >= 0.3 * share.max()]
    note = (f"not separable from {', '.join(into)} (its effect differs from theirs by "
            f"{100 * apart:.2g} % of its size): merged, they carry its effect")
    return Estimate(unknowns_[k], False, note=note, merged_into=into)


def _exact_motion(design: Design, member: str, data: Sequence[FlankData],
                  unknowns_: Sequence[Unknown], delta: np.ndarray,
                  feet: dict[str, np.ndarray], linear: np.ndarray) -> np.ndarray:
    """Flank motion (N,) at the measured points of the flanks cut with the design's settings
    plus ``delta`` (operator units): their distance along the design normal, from flanks
    regenerated through the machine chain (the linear model where a point has none)."""
    m = design.member(member)
    out = []
    for fd in data:
        settings = m.settings(fd.side)
        for unk, x in zip(unknowns_, delta, strict=True):
            if fd.side in unk.sides and x != 0.0:
                v = variable(unk.name)
                new = getattr(settings, unk.name) + x * v.to_internal
                settings = dataclasses.replace(settings, **{unk.name: new})
        flank = NominalFlank(Machine(m.blank, settings, fd.side), name=f"{member}.{fd.side}")
        out.append(-flank.project(feet[fd.side]).distance)
    exact = np.concatenate(out)
    return np.where(np.isfinite(exact), exact, linear)


def _one_sided(residual: np.ndarray, sigma: float) -> np.ndarray:
    return np.where(residual < -ONE_SIDED * sigma, WORN_WEIGHT, 1.0)


def _upper_sigma(residual: np.ndarray, w: np.ndarray, default: float) -> float:
    """Noise sigma from the residuals above the fitted flank (wear only lies below it)."""
    above = residual[(w == 1.0) & (residual > 0.0)]
    if len(above) < 3:
        return default
    return max(float(np.sqrt(np.mean(above * above))), SIGMA_FLOOR)


def _envelope(a: np.ndarray, d: np.ndarray, w: np.ndarray, sigma: float
              ) -> tuple[np.ndarray, np.ndarray, float]:
    """The one-sided fit of the unworn envelope: coefficients, weights and noise sigma."""
    x = np.zeros(a.shape[1])
    for _ in range(IRLS_STEPS):
        x = _solve(a, d, w)
        residual = d - a @ x
        sigma = _upper_sigma(residual, w, sigma)
        w = _one_sided(residual, sigma)
    return x, w, sigma


def fit_correction(design: Design, member: str, data: Sequence[FlankData],
                   names: Sequence[str], free: Sequence[str] = (),
                   noise: float | None = None,
                   flanks: Mapping[str, NominalFlank] | None = None) -> Correction:
    """The correction of ``member`` that best explains the measured ``data`` (one entry per
    flank) with the variables ``names`` (priority order); ``noise`` is a first estimate of
    the measurement's noise sigma, mm (then taken from the residuals above the fit);
    ``flanks`` the design's nominal flanks of the member if already built."""
    m = design.member(member)
    sides = [fd.side for fd in data]
    unks = unknowns(m, sides, names, free)
    n_points = sum(len(fd.d) for fd in data)
    if n_points < MIN_POINTS_PER_VARIABLE * len(unks):
        raise BadInput(f"{n_points} measured points for {len(unks)} unknowns "
                       f"({', '.join(u.label for u in unks)}): need at least "
                       f"{MIN_POINTS_PER_VARIABLE * len(unks)}")
    flanks = {fd.side: (flanks or {}).get(fd.side) or nominal_flank(design, member, fd.side)
              for fd in data}
    feet = {fd.side: flanks[fd.side].evaluate(fd.face, fd.profile)[0] for fd in data}
    resolution = np.array([u.resolution for u in unks])
    a = _matrix(flanks, data, unks) * resolution
    d = np.concatenate([fd.d for fd in data])
    worn0 = np.concatenate([fd.worn for fd in data])
    w = np.where(worn0, WORN_WEIGHT, 1.0) if (~worn0).sum() >= 3 * len(unks) else np.ones(len(d))
    _, w, sigma = _envelope(a, d, w, max(noise or 0.0, SIGMA_FLOOR))
    keep, estimates = _select(a, w, sigma, unks)
    if not keep:
        raise BadInput("none of the variables asked has a measurable effect on the measured "
                       f"flank: {'; '.join(f'{e.unknown.label}: {e.note}' for e in estimates)}")
    ak = a[:, keep]
    x, w, sigma = _envelope(ak, d, w, sigma)
    steps = 0
    while True:
        delta = np.zeros(len(unks))
        delta[keep] = x * resolution[keep]
        explained = _exact_motion(design, member, data, unks, delta, feet, ak @ x)
        step = _solve(ak, d - explained, w)
        x, explained, steps = x + step, explained + ak @ step, steps + 1
        w = _one_sided(d - explained, sigma)
        if steps == NEWTON_STEPS or np.max(np.abs(ak @ step)) < NEWTON_TOL:
            break
    return _finish(member, sides, data, unks, estimates, keep, a, x, d, explained, w, steps)


def _finish(member: str, sides: list[str], data: Sequence[FlankData], unks: list[Unknown],
            estimates: list[Estimate], keep: list[int], a: np.ndarray, x: np.ndarray,
            d: np.ndarray, explained: np.ndarray, w: np.ndarray, steps: int) -> Correction:
    resid = d - explained
    used = w == 1.0
    dof = max(int(used.sum()) - len(keep), 1)
    sigma = float(np.sqrt(np.sum(resid[used] ** 2) / dof))
    cov = _covariance(a[:, keep], w)
    std = sigma * np.sqrt(np.diag(cov))
    by_index = {k: j for j, k in enumerate(keep)}
    for k, est in enumerate(estimates):
        if k in by_index:
            j = by_index[k]
            step = DIAL[unks[k].unit]
            est.correction = float(np.round(-x[j] * unks[k].resolution / step) * step) + 0.0
            est.uncertainty = float(std[j] * unks[k].resolution)
    worn = resid < -max(WEAR_DEPTH, 3.0 * sigma)
    side_of_point = np.concatenate([np.full(len(fd.d), fd.side) for fd in data])
    return Correction(
        member=member, sides=sides, estimates=estimates,
        singular_values_um=_singular_um(a[:, keep], w),
        asked_singular_values_um=_singular_um(a, w), sigma=sigma,
        side_of_point=side_of_point,
        face=np.concatenate([fd.face for fd in data]),
        profile=np.concatenate([fd.profile for fd in data]), d=d, explained=explained,
        weights=w, worn_fraction=float(worn.mean()),
        wear_depth=float(-resid[worn].min()) if worn.any() else 0.0, iterations=steps)
