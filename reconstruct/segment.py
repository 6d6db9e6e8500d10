"""Segmentation of the measured mesh by region growing (docs/reconstruction.md §4.4).

Two variants:

- ``"papers"``: the T-value start triangle and neighbour-to-neighbour growth on the measured
  mesh. Growth that accepts a neighbour whose normal is within the threshold of the triangle
  it is reached from yields, whatever the visiting order, the connected components of the
  triangle graph whose edges pass the threshold; they are computed at once and numbered in
  the order of their start triangles (smallest T first).
- ``"improved"``: growth on the deviation surface (points (s, t, d): plane coordinates in mm
  and the normal deviation d in mm from a reference: the nominal flank, or a robust best-fit
  surface), comparing every candidate with its region's reference (a quadratic in (s, t)
  refitted after every ring) in normal angle and in distance, so a region cannot drift down
  a gentle wear slope; thresholds sit just above the estimated noise. Regions that agree with
  the largest region's reference are smooth.

Triangles outside the smooth regions are the wear regions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from toothscan.reconstruct.mesh import face_geometry, face_neighbours


@dataclass
class Segmentation:
    """Labels per triangle (-1 = wear, else smooth region id), wear mask and area ratio;
    ``note`` says why a scan was not segmented (then nothing is labelled wear)."""

    labels: np.ndarray
    wear: np.ndarray
    area_ratio: float
    method: str
    thresholds: dict[str, float]
    note: str = ""

    @property
    def determined(self) -> bool:
        return not self.note

    def wear_vertices(self, faces: np.ndarray, n_vertices: int) -> np.ndarray:
        """Vertices of wear triangles (bool mask)."""
        mask = np.zeros(n_vertices, dtype=bool)
        mask[faces[self.wear].ravel()] = True
        return mask


def _angles(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.arccos(np.clip(np.einsum("ij,ij->i", a, b), -1.0, 1.0))


def t_values(normals: np.ndarray, neighbours: np.ndarray) -> np.ndarray:
    """T = max - min of |delta_i - delta_j| over the three neighbours (inf on the boundary)."""
    interior = np.all(neighbours >= 0, axis=1)
    nb = np.where(neighbours >= 0, neighbours, 0)
    d = np.stack([_angles(normals, normals[nb[:, k]]) for k in range(3)], axis=1)
    pair = np.abs(d[:, [0, 1, 0]] - d[:, [1, 2, 2]])
    t = pair.max(axis=1) - pair.min(axis=1)
    return np.where(interior, t, np.inf)


def segment_papers(
    vertices: np.ndarray,
    faces: np.ndarray,
    angle: float | None = None,
    min_region: float = 0.05,
) -> Segmentation:
    """The source paper's variant on the measured mesh; regions with fewer than
    ``min_region`` of the triangles are not smooth. ``angle`` (rad) defaults to 3x the
    median neighbour angle."""
    nrm, area, _ = face_geometry(vertices, faces)
    nb = face_neighbours(faces, len(vertices))
    f, k = np.nonzero(nb >= 0)
    g = nb[f, k]
    ang = _angles(nrm[f], nrm[g])
    if angle is None:
        angle = 3.0 * float(np.median(ang))
    keep = ang <= angle
    graph = sp.coo_matrix((np.ones(keep.sum()), (f[keep], g[keep])), shape=(len(faces),) * 2)
    _, comp = connected_components(graph, directed=False)
    t = t_values(nrm, nb)
    seed_t = np.full(comp.max() + 1, np.inf)
    np.minimum.at(seed_t, comp, t)
    order = np.argsort(seed_t, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    comp = rank[comp]
    size = np.bincount(comp, minlength=len(order))
    smooth = size >= max(min_region * len(faces), 3)
    labels = np.where(smooth[comp], comp, -1)
    return _finish(labels, area, "papers", {"angle_rad": angle})


def _finish(labels: np.ndarray, area: np.ndarray, method: str, thr: dict) -> Segmentation:
    wear = labels < 0
    return Segmentation(labels, wear, float(area[wear].sum() / area.sum()), method, thr)


def noise_sigma(d: np.ndarray, offsets: np.ndarray) -> float:
    """Robust noise estimate (mm) from second differences of d along the lines."""
    line = np.repeat(np.arange(len(offsets) - 1), np.diff(offsets))
    dd = d[2:] - 2 * d[1:-1] + d[:-2]
    same = (line[2:] == line[:-2])
    dd = dd[same]
    mad = np.median(np.abs(dd - np.median(dd)))
    return float(1.4826 * mad / np.sqrt(6.0))


def _basis(st: np.ndarray, quadratic: bool) -> np.ndarray:
    """Columns 1, s, t (and s^2, s t, t^2), C-contiguous (N, 3 or 6)."""
    s, t = st[:, 0], st[:, 1]
    out = np.empty((len(s), 6 if quadratic else 3))
    out[:, 0] = 1.0
    out[:, 1] = s
    out[:, 2] = t
    if quadratic:
        np.multiply(s, s, out=out[:, 3])
        np.multiply(s, t, out=out[:, 4])
        np.multiply(t, t, out=out[:, 5])
    return out


class _Reference:
    """Least-squares quadratic d = g(s, t) over a growing vertex set (accumulated sums;
    re-solved whenever the set has grown by 5 %)."""

    def __init__(self, centre: np.ndarray, scale: float, quadratic: bool = True):
        self.centre, self.scale = centre, scale
        self.terms = 6 if quadratic else 3
        self.ata = np.zeros((6, 6))
        self.atb = np.zeros(6)
        self.btb = 0.0
        self.n = 0
        self.n_solved = 0
        self.coef = np.zeros(6)

    def _x(self, st: np.ndarray) -> np.ndarray:
        return (st - self.centre) / self.scale

    def add(self, st: np.ndarray, d: np.ndarray) -> None:
        self.add_basis(_basis(self._x(st), True), d)

    def add_basis(self, a: np.ndarray, d: np.ndarray) -> None:
        """Add points given by their quadratic basis rows ``a`` (_basis of _x) and d."""
        self.ata += a.T @ a
        self.atb += a.T @ d
        self.btb += float(d @ d)
        self.n += len(d)
        if self.n >= 1.05 * self.n_solved or self.n < 24:
            self.coef = self._solve(self.ata, self.atb, self.n, self.terms)
            self.n_solved = self.n

    @staticmethod
    def _solve(ata: np.ndarray, atb: np.ndarray, n: int, terms: int) -> np.ndarray:
        k = terms if n >= 12 else 3
        reg = 1e-9 * np.trace(ata[:k, :k]) * np.eye(k)
        coef = np.zeros(6)
        coef[:k] = np.linalg.solve(ata[:k, :k] + reg, atb[:k])
        return coef

    def rms(self, coef: np.ndarray) -> float:
        """RMS residual of this vertex set about the quadratic ``coef``."""
        ss = self.btb - 2 * coef @ self.atb + coef @ self.ata @ coef
        return float(np.sqrt(max(ss, 0.0) / max(self.n, 1)))

    def merge(self, other: _Reference, dist: float) -> bool:
        """Absorb ``other`` if both lie within ``dist`` (RMS) of their joint quadratic."""
        ata, atb = self.ata + other.ata, self.atb + other.atb
        coef = self._solve(ata, atb, self.n + other.n, self.terms)
        if self.rms(coef) > dist or other.rms(coef) > dist:
            return False
        self.ata, self.atb, self.btb = ata, atb, self.btb + other.btb
        self.n += other.n
        self.n_solved = self.n
        self.coef = coef
        return True

    def value(self, st: np.ndarray) -> np.ndarray:
        return _basis(self._x(st), True) @ self.coef

    def normal(self, st: np.ndarray) -> np.ndarray:
        return self.normal_x(self._x(st))

    def normal_x(self, x: np.ndarray) -> np.ndarray:
        """Unit normals of the reference at scaled coordinates x = _x(st)."""
        c = self.coef
        gs = (c[1] + 2 * c[3] * x[:, 0] + c[4] * x[:, 1]) / self.scale
        gt = (c[2] + c[4] * x[:, 0] + 2 * c[5] * x[:, 1]) / self.scale
        n = np.empty((len(gs), 3))
        np.negative(gs, out=n[:, 0])
        np.negative(gt, out=n[:, 1])
        n[:, 2] = 1.0
        return n / np.linalg.norm(n, axis=1, keepdims=True)


def segment_improved(
    st: np.ndarray,
    d: np.ndarray,
    faces: np.ndarray,
    sigma: float,
    k_dist: float = 4.0,
    k_angle: float = 3.0,
    min_region: int = 6,
    min_wear: int = 4,
    vertices: np.ndarray | None = None,
    max_seeds: int = 1000,
    quadratic: bool = True,
) -> Segmentation:
    """Region growing on the deviation surface (st (N, 2) mm, d (N,) mm).

    A candidate joins a region when its normal is within ``angle`` of the region
    reference's normal and its vertices within ``dist`` of the reference (on average), with
    dist = k_dist * sigma and angle = k_angle * (median angle between neighbouring
    triangles), the noise level of the triangle normals. At most ``max_seeds`` start
    triangles are tried (the leftovers of a noisy wear region are wear). ``quadratic``
    False makes the reference a plane (for deviations whose form is already removed, which
    leaves the region less room to bend down a gentle wear slope). The area ratio is
    measured on ``vertices`` (the measured surface, N x 3) when given, else on the deviation
    surface.
    """
    v3 = np.column_stack([st, d])
    nrm, area, _ = face_geometry(v3, faces)
    nrm = np.where(nrm[:, 2:] < 0, -nrm, nrm)
    nb = face_neighbours(faces, len(st))
    tval = t_values(nrm, nb)
    nbc = np.where(nb >= 0, nb, 0)
    delta = np.stack([_angles(nrm, nrm[nbc[:, k]]) for k in range(3)], axis=1)
    has = nb >= 0
    dist = k_dist * sigma
    angle = k_angle * float(np.median(delta[has]))
    max_delta = np.max(np.where(has, delta, 0.0), axis=1)
    seeds = np.flatnonzero(max_delta <= angle)
    seeds = seeds[np.argsort(tval[seeds], kind="stable")]
    labels = np.full(len(faces), -1, dtype=np.int64)
    tried = np.zeros(len(faces), dtype=bool)
    refs: list[_Reference] = []
    centre, scale = st.mean(axis=0), float(np.ptp(st, axis=0).max()) or 1.0
    fcen = st[faces].mean(axis=1)
    # every reference shares centre and scale: the scaled coordinates of the vertices and
    # triangle centres and the vertices' basis rows are computed once
    xv = (st - centre) / scale
    bv = _basis(xv, True)
    xf = (fcen - centre) / scale
    n_tried = 0
    for seed in seeds:
        if labels[seed] >= 0 or tried[seed]:
            continue
        n_tried += 1
        if n_tried > max_seeds:
            break
        region = len(refs)
        ref = _Reference(centre, scale, quadratic)
        in_v = np.zeros(len(st), dtype=bool)
        members = [np.array([seed])]
        labels[seed] = region
        vs = faces[seed]
        in_v[vs] = True
        ref.add_basis(bv[vs], d[vs])
        frontier = np.array([seed])
        while len(frontier):
            cand = nb[frontier].ravel()
            cand = cand[cand >= 0]
            cand = cand[labels[cand] < 0]
            if not len(cand):
                break
            cand = np.unique(cand)
            ok = _angles(nrm[cand], ref.normal_x(xf[cand])) <= angle
            fv = faces[cand]
            res = np.abs(d[fv] - (bv[fv.ravel()] @ ref.coef).reshape(-1, 3))
            ok &= (res[:, 0] + res[:, 1] + res[:, 2]) / 3 <= dist
            frontier = cand[ok]
            if not len(frontier):
                break
            labels[frontier] = region
            members.append(frontier)
            new_v = faces[frontier].ravel()
            new_v = new_v[~in_v[new_v]]
            if len(new_v):
                new_v = np.unique(new_v)
                in_v[new_v] = True
                ref.add_basis(bv[new_v], d[new_v])
        tris = np.concatenate(members)
        if len(tris) < min_region:
            labels[tris] = -1
            tried[tris] = True
            continue
        refs.append(ref)
    labels = _smooth_regions(labels, refs, st, d, faces, dist, sigma, not quadratic)
    labels = _drop_specks(labels, nb, min_wear)
    if vertices is not None:
        area = face_geometry(vertices, faces)[1]
    return _finish(labels, area, "improved",
                   {"dist_mm": dist, "angle_rad": angle, "sigma_mm": sigma})


def _drop_specks(labels: np.ndarray, nb: np.ndarray, min_wear: int) -> np.ndarray:
    """Wear components of fewer than ``min_wear`` triangles are noise: give each the label of
    a smooth neighbour."""
    wear = labels < 0
    f, k = np.nonzero((nb >= 0) & wear[:, None])
    g = nb[f, k]
    inner = wear[g]
    graph = sp.coo_matrix((np.ones(inner.sum()), (f[inner], g[inner])), shape=(len(labels),) * 2)
    _, comp = connected_components(graph, directed=False)
    size = np.bincount(comp[wear], minlength=comp.max() + 1)
    speck = wear & (size[comp] < min_wear)
    out = labels.copy()
    edge = speck[f] & ~inner
    out[f[edge]] = labels[g[edge]]
    return out


def _smooth_regions(labels: np.ndarray, refs: list, st: np.ndarray, d: np.ndarray,
                    faces: np.ndarray, dist: float, sigma: float, zero: bool) -> np.ndarray:
    """The smooth surface: the largest region (with ``zero``, d being the deviation from the
    unworn envelope: the region of at least 5 % of the triangles nearest to d = 0, since the
    flat bottom of a wide wear band can be the largest), joined (largest first) by every
    region that
    lies with it on one quadratic (RMS within ``dist`` for both; a wear band can split the
    unworn flank in parts that no growth connects). The rest is wear, except triangles that
    are only tilted (on average within one sigma of the joint reference)."""
    if not refs:
        return labels
    size = np.bincount(labels[labels >= 0], minlength=len(refs))
    order = np.argsort(-size, kind="stable")
    main = int(order[0])
    if zero:
        member = labels >= 0
        level = np.abs(np.bincount(labels[member], weights=d[faces[member]].mean(axis=1),
                                   minlength=len(refs)) / np.maximum(size, 1))
        big = np.flatnonzero(size >= 0.05 * len(labels))
        if len(big):
            main = int(big[np.argmin(level[big])])
        order = np.r_[main, order[order != main]]
    ref = refs[main]
    smooth = np.zeros(len(refs), dtype=bool)
    smooth[main] = True
    for r in order[1:]:
        if size[r]:
            smooth[r] = ref.merge(refs[r], dist)
    res = np.abs(d[faces] - ref.value(st[faces].reshape(-1, 2)).reshape(-1, 3)).mean(axis=1)
    out = np.where(labels >= 0, labels, -1)
    out[(labels >= 0) & ~smooth[np.maximum(labels, 0)]] = -1
    out[(out < 0) & (res <= sigma)] = main
    return out
