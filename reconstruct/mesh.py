"""Triangulation between adjacent scan lines, inertia vertex normals, closest points on a mesh.

All coordinates in mm. Triangles are oriented so that their normal is (along profile) x
(along face), i.e. u x v of the model; callers flip the orientation to match the nominal
normal where it is known.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

BAND = 5  # half-width of the dynamic-programming band around the index diagonal
TIE = 1e-2  # rad: paths whose angle sums are closer than this are equal; A first is kept


def _min_angle(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Smallest interior angle (rad) of triangles (a, b, c), arrays (..., 3).

    The smallest angle faces the shortest side: law of cosines on the squared side lengths.
    """
    def sq(u: np.ndarray, v: np.ndarray) -> np.ndarray:
        d = u - v
        return d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2]

    return _min_angle_sq(sq(b, c), sq(c, a), sq(a, b))


def _min_angle_sq(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Smallest interior angle (rad) of triangles with squared side lengths x, y, z."""
    lo = np.minimum(np.minimum(x, y), z)
    hi = np.maximum(np.maximum(x, y), z)
    mid = x + y + z - lo - hi
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = (mid + hi - lo) / (2.0 * np.sqrt(mid * hi))
    return np.nan_to_num(np.arccos(np.clip(cos, -1.0, 1.0)), nan=0.0)


def triangulate_lines(
    points: np.ndarray, offsets: np.ndarray, band: int = BAND, tie: float = TIE
) -> np.ndarray:
    """Stitch every pair of adjacent lines into a strip of triangles (F, 3) int64.

    Line k is ``points[offsets[k]:offsets[k+1]]`` ordered root to tip. Each strip starts with
    the two first points and ends with the two last; each step advances one line by one
    point. The path is chosen by dynamic programming to maximize the sum over the strip of
    each triangle's smallest interior angle (3D): the max-min angle criterion applied to
    every step at once (a bottleneck objective alone leaves all but the worst triangle free,
    and slanted dense lines then get slivers). The path stays in a band around the index
    diagonal, widened by ``band`` steps plus the largest index shift between a point and its
    nearest neighbour on the next line (slanted lines). Near-ties (within ``tie`` rad) keep
    the same diagonal direction, so a regular grid gets a regular triangulation whose vertex
    fans are centrally symmetric (which makes the inertia normals second-order accurate).
    Every point is a vertex; a strip of m and n points has m + n - 2 triangles. All strips
    are solved at once (vectorized).
    """
    offsets = np.asarray(offsets, dtype=np.int64)
    m = np.diff(offsets)[:-1]
    n = np.diff(offsets)[1:]
    oa, ob = offsets[:-2], offsets[1:-1]
    n_strips = len(m)
    steps = m + n - 2
    kmax = int(steps.max())
    shift = _alignment_shift(points, offsets)
    w = 2 * (band + int(np.abs(shift).max())) + 1 + int(np.abs(m - n).max())
    ks = np.arange(kmax + 1)
    kk = np.minimum(ks[None, :], steps[:, None])
    lo = np.rint(kk * (m - 1)[:, None] / steps[:, None]).astype(np.int64) - w // 2
    wi = np.arange(w)
    neg = -np.inf
    val = np.full((n_strips, w), neg)
    i0 = lo[:, 0:1] + wi
    val[i0 == 0] = 0.0
    choice = np.zeros((n_strips, kmax + 1, w), dtype=bool)
    rows = np.arange(n_strips)[:, None]
    mc, nc, oac, obc = m[:, None, None], n[:, None, None], oa[:, None, None], ob[:, None, None]
    xyz = [np.ascontiguousarray(points[:, q]) for q in range(3)]

    def sq(p: np.ndarray, q: np.ndarray) -> np.ndarray:  # squared distances of points p, q
        d0, d1, d2 = (c[p] - c[q] for c in xyz)
        return d0 * d0 + d1 * d1 + d2 * d2

    # squared length of the segment ending at each point along its line (garbage at a line's
    # first point, which no step uses)
    seg = sq(np.maximum(np.arange(len(points)) - 1, 0), np.arange(len(points)))
    block = max(1, 250_000 // max(n_strips * w, 1))
    for k0 in range(1, kmax + 1, block):
        # The step triangles' smallest angles for a block of steps at once (the recurrence
        # itself is sequential in k). Cell (i, j) of step k, D(i, j) = |A[i] - B[j]|^2:
        # A step from (i-1, j), triangle (A[i-1], A[i], B[j]), sides D(i, j), D(i-1, j) and
        # |A[i-1] A[i]|^2; B step from (i, j-1), triangle (A[i], B[j], B[j-1]), sides
        # |B[j-1] B[j]|^2, D(i, j-1) and D(i, j). D(i-1, j) and D(i, j-1) are cells of step
        # k-1, read at the same window slots as the recurrence reads its values.
        kb = np.arange(k0, min(k0 + block, kmax + 1))
        kp = np.r_[k0 - 1, kb]
        ip = lo[:, kp][:, :, None] + wi                      # (strips, block + 1, w)
        jp = kp[None, :, None] - ip
        ia_all = oac + np.clip(ip, 0, mc - 1)
        jb_all = obc + np.clip(jp, 0, nc - 1)
        dd = sq(ia_all, jb_all)
        ib, jbk = ip[:, 1:], jp[:, 1:]
        ia, jb = ia_all[:, 1:], jb_all[:, 1:]
        d_cur, d_prev = dd[:, 1:], dd[:, :-1]
        base = lo[:, kb - 1][:, :, None]
        wa = ib - 1 - base
        wb = ib - base
        ma = (wa >= 0) & (wa < w) & (ib >= 1)
        mb = (wb >= 0) & (wb < w) & (jbk >= 1)
        wa = np.clip(wa, 0, w - 1)
        wb = np.clip(wb, 0, w - 1)
        ang_ab = _min_angle_sq(d_cur, np.take_along_axis(d_prev, wa, axis=2), seg[ia])
        ang_bb = _min_angle_sq(seg[jb], np.take_along_axis(d_prev, wb, axis=2), d_cur)
        ok_b = (ib >= 0) & (ib < mc) & (jbk >= 0) & (jbk < nc)
        act_b = kb[None, :] <= steps[:, None]
        fa = rows[:, :, None] * w + wa                       # flat slots of val
        fb = rows[:, :, None] * w + wb
        for c, k in enumerate(kb):
            flat = val.ravel()
            va = np.where(ma[:, c], flat[fa[:, c]], neg)
            vb = np.where(mb[:, c], flat[fb[:, c]], neg)
            ca = va + ang_ab[:, c]
            cb = vb + ang_bb[:, c]
            by_a = ca >= cb - tie
            choice[:, k] = by_a
            val = np.where(act_b[:, c:c + 1], np.where(ok_b[:, c], np.where(by_a, ca, cb), neg),
                           val)
    # backtrack every strip from its end (m-1, n-1)
    tri = np.zeros((n_strips, kmax, 3), dtype=np.int64)
    i = m - 1
    for k in range(kmax, 0, -1):
        act = k <= steps
        j = k - i
        wcur = np.clip(i - lo[:, k], 0, w - 1)
        by_a = choice[np.arange(n_strips), k, wcur]
        ia, jb = oa + i, ob + j
        t_a = np.stack([ia - 1, ia, jb], axis=1)
        t_b = np.stack([ia, jb, jb - 1], axis=1)
        tri[act, k - 1] = np.where(by_a[:, None], t_a, t_b)[act]
        i = np.where(act & by_a, i - 1, i)
    keep = np.arange(kmax)[None, :] < steps[:, None]
    # both step triangles, (A[i-1], A[i], B[j]) and (A[i], B[j], B[j-1]), are oriented u x v
    faces = tri[keep]
    return faces


def _alignment_shift(points: np.ndarray, offsets: np.ndarray, samples: int = 16) -> np.ndarray:
    """Per strip, the median index shift from points of a line to their nearest neighbours on
    the next line, relative to the index diagonal (0 for aligned lines)."""
    out = np.zeros(len(offsets) - 2, dtype=np.int64)
    for s in range(len(out)):
        a = points[offsets[s]:offsets[s + 1]]
        b = points[offsets[s + 1]:offsets[s + 2]]
        i = np.unique(np.linspace(0, len(a) - 1, samples).astype(int))
        _, j = cKDTree(b).query(a[i])
        out[s] = int(np.median(j - i * (len(b) - 1) / (len(a) - 1)))
    return out


def face_geometry(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, ...]:
    """Unit face normals (F, 3), areas (F,) mm^2 and centroids (F, 3) mm."""
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    cr = np.cross(b - a, c - a)
    dbl = np.linalg.norm(cr, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        normals = np.where(dbl[:, None] > 0, cr / dbl[:, None], 0.0)
    return normals, 0.5 * dbl, (a + b + c) / 3.0


def inertia_normals(
    vertices: np.ndarray,
    faces: np.ndarray,
    orient: np.ndarray | None = None,
    exact: bool = False,
) -> np.ndarray:
    """Vertex normals by the moment of inertia (docs/reconstruction.md §4.3), unit (N, 3).

    M = sum_i S_i (C_i - p)(C_i - p)^T over the triangles incident to p; the normal is the
    eigenvector of the smallest eigenvalue. ``exact`` uses each triangle's exact second
    moment about p instead of a point mass at its centroid. Oriented like ``orient`` (N, 3)
    when given, else like the area-weighted face normal.
    """
    nrm, area, cen = face_geometry(vertices, faces)
    nv = len(vertices)
    m = np.zeros((nv, 6))
    iu = ([0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2])
    corners = vertices[faces]
    # coordinates (3, F) of each corner, contiguous per component
    comp = [np.ascontiguousarray(corners[:, k].T) for k in range(3)]
    for corner in range(3):
        p = corners[:, corner]
        if exact:
            # rel = corners - p vanishes at the corner itself: the sums over the three
            # vertices are the sums over the other two (in vertex order)
            lo, hi = (k for k in range(3) if k != corner)
            r1, r2 = comp[lo] - comp[corner], comp[hi] - comp[corner]
            s = r1 + r2
            flat = [(r1[a] * r1[b] + r2[a] * r2[b]) + s[a] * s[b]
                    for a, b in zip(*iu, strict=True)]
            mass = area / 12.0
        else:
            d = cen - p
            flat = [d[:, a] * d[:, b] for a, b in zip(*iu, strict=True)]
            mass = area
        for q in range(6):
            m[:, q] += np.bincount(faces[:, corner], weights=flat[q] * mass, minlength=nv)
    # scale each matrix by its trace so the eigen-solve is well conditioned for any mesh size
    m /= np.maximum(m[:, 0] + m[:, 3] + m[:, 5], 1e-300)[:, None]
    normals = _smallest_eigenvector(m)
    if orient is None:
        orient = np.zeros((nv, 3))
        for corner in range(3):
            for q in range(3):
                orient[:, q] += np.bincount(faces[:, corner], weights=nrm[:, q] * area,
                                            minlength=nv)
    sign = np.where(np.einsum("ij,ij->i", normals, orient) < 0, -1.0, 1.0)
    return normals * sign[:, None]


def _smallest_eigenvector(m: np.ndarray) -> np.ndarray:
    """Unit eigenvectors of the smallest eigenvalue of symmetric 3 x 3 matrices given by
    their upper triangles m (N, 6) = (xx, xy, xz, yy, yz, zz), in closed form: the
    trigonometric eigenvalue formula, then the largest cross product of two rows of
    M - lambda I. Falls back to ``numpy.linalg.eigh`` where that cross product vanishes
    (a repeated smallest eigenvalue)."""
    a00, a01, a02, a11, a12, a22 = m.T
    q = (a00 + a11 + a22) / 3.0
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    p2 = (a00 - q) ** 2 + (a11 - q) ** 2 + (a22 - q) ** 2 + 2.0 * p1
    p = np.sqrt(np.maximum(p2, 0.0) / 6.0)
    ps = np.where(p > 0, p, 1.0)
    b00, b11, b22 = (a00 - q) / ps, (a11 - q) / ps, (a22 - q) / ps
    b01, b02, b12 = a01 / ps, a02 / ps, a12 / ps
    det = (b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02)
           + b02 * (b01 * b12 - b11 * b02))
    phi = np.arccos(np.clip(det / 2.0, -1.0, 1.0)) / 3.0
    lam = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    r0 = np.stack([a00 - lam, a01, a02], axis=1)
    r1 = np.stack([a01, a11 - lam, a12], axis=1)
    r2 = np.stack([a02, a12, a22 - lam], axis=1)
    cands = np.stack([np.cross(r0, r1), np.cross(r0, r2), np.cross(r1, r2)], axis=1)
    norm = np.linalg.norm(cands, axis=2)
    best = np.argmax(norm, axis=1)
    rows = np.arange(len(m))
    vec = cands[rows, best]
    size = norm[rows, best]
    bad = size < 1e-12
    if bad.any():
        full = m[bad][:, [0, 1, 2, 1, 3, 4, 2, 4, 5]].reshape(-1, 3, 3)
        vec[bad] = np.linalg.eigh(full)[1][:, :, 0]
        size[bad] = 1.0
    return vec / size[:, None]


def write_ply(path: str | Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    """The mesh as binary little-endian PLY: vertices as doubles (mm, every digit kept),
    faces as lists of three int32 indices; trimesh, MeshLab and others read it."""
    v = np.ascontiguousarray(vertices, dtype="<f8")
    f = np.empty(len(faces), dtype=[("n", "u1"), ("i", "<i4", 3)])
    f["n"], f["i"] = 3, faces
    header = ("ply\nformat binary_little_endian 1.0\ncomment toothscan mesh, mm\n"
              f"element vertex {len(v)}\nproperty double x\nproperty double y\n"
              f"property double z\nelement face {len(f)}\n"
              "property list uchar int vertex_indices\nend_header\n")
    with open(path, "wb") as out:
        out.write(header.encode("ascii"))
        out.write(v.tobytes())
        out.write(f.tobytes())


def face_neighbours(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """Edge-adjacent faces (F, 3): slot k holds the face across edge k (vertices k, k + 1),
    -1 where that edge is on the boundary."""
    e = np.sort(faces[:, [[0, 1], [1, 2], [2, 0]]], axis=2).reshape(-1, 2).astype(np.int64)
    key = e[:, 0] * max(int(n_vertices), 1) + e[:, 1]
    order = np.argsort(key, kind="stable")
    shared = key[order[1:]] == key[order[:-1]]
    a, b = order[:-1][shared], order[1:][shared]
    nb = np.full((len(faces), 3), -1, dtype=np.int64)
    nb[a // 3, a % 3] = b // 3
    nb[b // 3, b % 3] = a // 3
    return nb


def _closest_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray):
    """Closest points on triangles (a, b, c) to p, with barycentric weights (vectorized)."""
    ab, ac, ap = b - a, c - a, p - a
    d1 = np.einsum("ij,ij->i", ab, ap)
    d2 = np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3 = np.einsum("ij,ij->i", ab, bp)
    d4 = np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5 = np.einsum("ij,ij->i", ab, cp)
    d6 = np.einsum("ij,ij->i", ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    with np.errstate(invalid="ignore", divide="ignore"):
        den = va + vb + vc
        v = vb / den
        w = vc / den
        bary = np.stack([1 - v - w, v, w], axis=1)
        t_ab = np.clip(d1 / (d1 - d3), 0, 1)
        t_ac = np.clip(d2 / (d2 - d6), 0, 1)
        t_bc = np.clip((d4 - d3) / ((d4 - d3) + (d5 - d6)), 0, 1)
    cases = [
        ((d1 <= 0) & (d2 <= 0), [1, 0, 0]),
        ((d3 >= 0) & (d4 <= d3), [0, 1, 0]),
        ((d6 >= 0) & (d5 <= d6), [0, 0, 1]),
    ]
    edge_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    edge_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    edge_bc = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
    bary = np.where(edge_bc[:, None], np.stack([0 * t_bc, 1 - t_bc, t_bc], 1), bary)
    bary = np.where(edge_ac[:, None], np.stack([1 - t_ac, 0 * t_ac, t_ac], 1), bary)
    bary = np.where(edge_ab[:, None], np.stack([1 - t_ab, t_ab, 0 * t_ab], 1), bary)
    for mask, val in reversed(cases):
        bary = np.where(mask[:, None], np.asarray(val, dtype=float), bary)
    bary = np.nan_to_num(bary, nan=1.0 / 3.0)
    q = bary[:, :1] * a + bary[:, 1:2] * b + bary[:, 2:3] * c
    return q, bary


def closest_points_on_mesh(
    vertices: np.ndarray, faces: np.ndarray, query: np.ndarray, k: int = 24
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Closest points (Q, 3) on the mesh to ``query``, distances, face index, barycentrics.

    Candidates are the faces owning the ``k`` nearest of thirteen samples per face
    (vertices, centroid, edge midpoints and quarter points), so long slivers between lines of
    unequal length are found too. This is the area-weighted (barycentric)
    interpolation of the baseline.
    """
    query = np.atleast_2d(query)
    w = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1], [1, 1, 0], [0, 1, 1], [1, 0, 1],
                  [3, 1, 0], [0, 3, 1], [1, 0, 3], [1, 3, 0], [0, 1, 3], [3, 0, 1]], float)
    w /= w.sum(axis=1, keepdims=True)
    samples = np.einsum("sk,fkd->fsd", w, vertices[faces]).reshape(-1, 3)
    owner = np.repeat(np.arange(len(faces)), len(w))
    _, near = cKDTree(samples).query(query, k=min(k, len(samples)))
    cand = np.sort(owner[near.reshape(len(query), -1)], axis=1)
    qi = np.repeat(np.arange(len(query)), cand.shape[1])
    ci = cand.reshape(-1)
    keep = np.r_[True, (ci[1:] != ci[:-1]) | (qi[1:] != qi[:-1])]
    qi, ci = qi[keep], ci[keep]
    tri = faces[ci]
    q, bary = _closest_on_triangles(query[qi], vertices[tri[:, 0]], vertices[tri[:, 1]],
                                    vertices[tri[:, 2]])
    d = np.linalg.norm(q - query[qi], axis=1)
    order = np.lexsort((d, qi))
    first = order[np.r_[True, qi[order][1:] != qi[order][:-1]]]
    return q[first], d[first], ci[first], bary[first]


def boundary_edges(faces: np.ndarray) -> np.ndarray:
    """Edges (E, 2) of the mesh boundary (used by one triangle only), vertex pairs sorted."""
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    edges, count = np.unique(e, axis=0, return_counts=True)
    return edges[count == 1]


def beyond_boundary(vertices: np.ndarray, faces: np.ndarray, query: np.ndarray,
                    foot: np.ndarray, face: np.ndarray, bary: np.ndarray,
                    eps: float = 1e-9) -> np.ndarray:
    """How far (mm) each query point lies beyond the mesh boundary, in the tangent plane.

    ``foot``, ``face``, ``bary`` are its closest mesh point, triangle and barycentrics
    (:func:`closest_points_on_mesh`). A point whose closest mesh point lies inside a triangle
    or on an inner edge or vertex is over the mesh (0); where the closest point lies on a
    boundary edge or vertex (barycentric coordinates within ``eps`` of 0 opposite it), the
    distance is the part of query - foot in the plane of that triangle.
    """
    n_v = len(vertices)
    bnd = boundary_edges(faces)
    on_bnd_vertex = np.zeros(n_v, dtype=bool)
    on_bnd_vertex[bnd.ravel()] = True
    tri = faces[face]
    zero = bary <= eps
    n_zero = zero.sum(axis=1)
    # one zero: the closest point is on the edge opposite the zero corner
    k = np.argmax(zero, axis=1)
    rows = np.arange(len(tri))
    a, b = tri[rows, (k + 1) % 3], tri[rows, (k + 2) % 3]
    key = np.minimum(a, b).astype(np.int64) * n_v + np.maximum(a, b)
    on_edge = (n_zero == 1) & np.isin(key, bnd[:, 0].astype(np.int64) * n_v + bnd[:, 1])
    # two zeros: the closest point is the corner with the largest coordinate
    corner = tri[rows, np.argmax(bary, axis=1)]
    on_vertex = (n_zero >= 2) & on_bnd_vertex[corner]
    nrm, _, _ = face_geometry(vertices, tri)
    d = query - foot
    tangential = d - np.einsum("ij,ij->i", d, nrm)[:, None] * nrm
    return np.where(on_edge | on_vertex, np.linalg.norm(tangential, axis=1), 0.0)
