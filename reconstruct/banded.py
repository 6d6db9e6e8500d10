"""Symmetric banded matrices for the penalized fits (docs/reconstruction.md §4.5): storage,
LAPACK banded Cholesky, the band of the inverse (Takahashi) and the quadratic forms it gives.

Lower band storage of a symmetric p x p matrix with bandwidth b: ``ab`` (b + 1, p) with
ab[d, j] = A[j + d, j] (``scipy.linalg.cholesky_banded(lower=True)``'s layout). The band of
an inverse is stored by rows: z[d, i] = (A⁻¹)[i, i + d], the same index pairs.
"""

from __future__ import annotations

from functools import cache

import numpy as np
import scipy.sparse as sp
from scipy.linalg import LinAlgError, cholesky_banded, solve_triangular
from scipy.linalg.lapack import dtbtrs
from threadpoolctl import ThreadpoolController


@cache
def _blas() -> ThreadpoolController:
    return ThreadpoolController()


def single_threaded_blas():
    """A context in which BLAS runs on one thread. The fit's dense and banded operations are
    small (bandwidths and blocks of tens to hundreds): OpenBLAS's threads cost
    more than they bring there (LAPACK's banded Cholesky of a 48 x 48 net took nine times
    longer with them, and worse on a loaded machine)."""
    return _blas().limit(limits=1, user_api="blas")


def lower_band(m: sp.spmatrix, bandwidth: int) -> np.ndarray:
    """Lower band storage (bandwidth + 1, p) of a symmetric sparse m."""
    c = sp.tril(m).tocoo()
    c.sum_duplicates()
    ab = np.zeros((bandwidth + 1, m.shape[0]))
    ab[c.row - c.col, c.col] = c.data
    return ab


def cholesky(ab: np.ndarray) -> np.ndarray | None:
    """Lower banded Cholesky factor of ``ab`` (same storage), None if not positive definite.
    LAPACK leaves the storage beyond the matrix (ab[d, j], j + d >= p) as it was: zero for
    the bands made here."""
    try:
        return cholesky_banded(ab, lower=True, check_finite=False)
    except LinAlgError:
        return None


def forward(factor: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """L⁻¹ rhs for the banded Cholesky factor L (one triangular solve: rhsᵀ A⁻¹ rhs is the
    squared norm of the result)."""
    x, info = dtbtrs(factor, rhs.reshape(len(rhs), -1), uplo="L")
    if info:
        raise LinAlgError(f"banded triangular solve: LAPACK info {info}")
    return x.reshape(rhs.shape)


def log_det(factor: np.ndarray) -> float:
    """log |A| from its banded Cholesky factor."""
    return 2.0 * float(np.sum(np.log(factor[0])))


def pinned(ab: np.ndarray, index: np.ndarray) -> np.ndarray:
    """A copy of ``ab`` with the rows and columns ``index`` replaced by those of the identity
    (its determinant is that of A without them)."""
    out = ab.copy()
    d = np.arange(1, ab.shape[0])
    for i in np.asarray(index):
        out[:, i] = 0.0  # column i below the diagonal
        keep = i - d >= 0
        out[d[keep], i - d[keep]] = 0.0  # row i left of the diagonal
        out[0, i] = 1.0
    return out


def _panel(factor: np.ndarray, i0: int, i1: int, end: int) -> np.ndarray:
    """L[i0:end, i0:i1] as a dense block, from the lower band storage of L."""
    bw = factor.shape[0] - 1
    panel = np.zeros((end - i0, i1 - i0))
    d, j = np.indices((bw + 1, i1 - i0))
    rows = j + d
    keep = rows < end - i0
    panel[rows[keep], j[keep]] = factor[:, i0:i1][keep]
    return panel


def band_inverse(factor: np.ndarray) -> np.ndarray:
    """The band of A⁻¹ from the banded Cholesky factor L of A (A = L Lᵀ):
    z[d, i] = (A⁻¹)[i, i + d], by the block Takahashi recurrence. From Lᵀ Z = L⁻¹, for a block
    B of rows and the bandwidth C of rows after it (L_CB its only coupling), with
    Y = L_CB L_BB⁻¹:

        Z_BC = −Yᵀ Z_CC,   Z_BB = L_BB⁻ᵀ L_BB⁻¹ + Yᵀ Z_CC Y,

    blocks of the bandwidth from the last rows to the first, every block dense and exact."""
    bw, p = factor.shape[0] - 1, factor.shape[1]
    d, j = np.indices(factor.shape)
    factor = np.where(j + d >= p, 0.0, factor)
    z = np.zeros((bw + 1, p))
    k = max(bw, 1)
    win = np.zeros((0, 0))  # Z[i1 : i1 + bw, i1 : i1 + bw] (fewer rows at the end)
    for i1 in range(p, 0, -k):
        i0, end = max(i1 - k, 0), min(i1 + bw, p)
        nb = i1 - i0
        panel = _panel(factor, i0, i1, end)
        linv = solve_triangular(panel[:nb], np.eye(nb), lower=True, check_finite=False)
        y = panel[nb:] @ linv
        zcc = win[:end - i1, :end - i1]
        zbc = -(y.T @ zcc)
        zbb = linv.T @ linv - zbc @ y
        zbb = 0.5 * (zbb + zbb.T)
        full = np.hstack([zbb, zbc])  # Z[B, i0 : end]
        a, off = np.arange(nb)[:, None], np.arange(bw + 1)[None, :]
        cols = a + off
        z[:, i0:i1] = np.where(cols < full.shape[1],
                               full[a, np.minimum(cols, full.shape[1] - 1)], 0.0).T
        rest = min(bw, p - i0) - nb
        win = np.block([[zbb, zbc[:, :rest]], [zbc[:, :rest].T, zcc[:rest, :rest]]])
    return z


def band_trace(z: np.ndarray, mb: np.ndarray) -> float:
    """tr(Z M) of two symmetric matrices given by their bands (z by rows, mb lower storage)."""
    return float(np.sum(z[0] * mb[0]) + 2.0 * np.sum(z[1:] * mb[1:]))


def quadratic_forms(rows: sp.csr_matrix, z: np.ndarray) -> np.ndarray:
    """b_kᵀ Z b_k for every row b_k of ``rows`` (N, p), each row's entries within the band
    of Z (given by rows, :func:`band_inverse`)."""
    counts = np.diff(rows.indptr)
    k = int(counts.max()) if len(counts) else 0
    n = rows.shape[0]
    idx = np.zeros((n, k), dtype=np.int64)
    val = np.zeros((n, k))
    pos = np.arange(len(rows.indices)) - np.repeat(rows.indptr[:-1], counts)
    row = np.repeat(np.arange(n), counts)
    idx[row, pos], val[row, pos] = rows.indices, rows.data
    lo = np.minimum(idx[:, :, None], idx[:, None, :])
    d = np.abs(idx[:, :, None] - idx[:, None, :])
    return np.einsum("ni,nj,nij->n", val, val, z[d, lo])
