"""Banded matrices of the penalized fits: the band of the inverse, traces, quadratic forms and
pinned determinants against dense linear algebra (docs/reconstruction.md §4.5)."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st

from toothscan.reconstruct.banded import (
    band_inverse,
    band_trace,
    cholesky,
    log_det,
    lower_band,
    pinned,
    quadratic_forms,
)


def banded_spd(p: int, bw: int, seed: int) -> np.ndarray:
    """A random symmetric positive definite p x p matrix of bandwidth bw."""
    rng = np.random.default_rng(seed)
    g = rng.normal(size=(p, p)) * (np.abs(np.subtract.outer(np.arange(p), np.arange(p)))
                                   <= bw // 2)
    a = g @ g.T
    return a + np.diag(rng.uniform(0.1, 1.0, p))


def from_band(z: np.ndarray, p: int) -> dict[tuple[int, int], float]:
    return {(i, i + d): z[d, i] for d in range(z.shape[0]) for i in range(p - d)}


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 40), st.integers(0, 9), st.integers(0, 10_000))
def test_band_inverse_equals_the_dense_inverse(p, bw, seed):
    a = banded_spd(p, bw, seed)
    factor = cholesky(lower_band(sp.csr_matrix(a), bw))
    inv = np.linalg.inv(a)
    for (i, j), value in from_band(band_inverse(factor), p).items():
        assert abs(value - inv[i, j]) <= 1e-9 * np.abs(inv).max()
    assert abs(log_det(factor) - np.linalg.slogdet(a)[1]) < 1e-9 * max(1.0, p)


@settings(max_examples=20, deadline=None)
@given(st.integers(2, 30), st.integers(1, 6), st.integers(0, 10_000))
def test_trace_and_quadratic_forms(p, bw, seed):
    a = banded_spd(p, bw, seed)
    m = banded_spd(p, bw, seed + 1)
    z = band_inverse(cholesky(lower_band(sp.csr_matrix(a), bw)))
    inv = np.linalg.inv(a)
    assert abs(band_trace(z, lower_band(sp.csr_matrix(m), bw)) - np.trace(inv @ m)) \
        < 1e-9 * abs(np.trace(inv @ m)) + 1e-12
    rng = np.random.default_rng(seed)
    rows = np.zeros((5, p))
    for k in range(5):  # entries within one bandwidth of each other, as a basis row has
        lo = int(rng.integers(0, max(p - bw, 1)))
        rows[k, lo:lo + bw + 1] = rng.normal(size=len(rows[k, lo:lo + bw + 1]))
    dense = np.einsum("ki,ij,kj->k", rows, inv, rows)
    assert np.allclose(quadratic_forms(sp.csr_matrix(rows), z), dense, rtol=1e-9, atol=1e-14)


def test_cholesky_refuses_an_indefinite_matrix():
    a = np.diag([1.0, -1.0, 2.0])
    assert cholesky(lower_band(sp.csr_matrix(a), 1)) is None


def test_pinned_determinant_is_that_of_the_rest():
    a = banded_spd(12, 4, 3)
    keep = np.setdiff1d(np.arange(12), [0, 5, 11])
    ab = pinned(lower_band(sp.csr_matrix(a), 4), np.array([0, 5, 11]))
    assert abs(log_det(cholesky(ab)) - np.linalg.slogdet(a[np.ix_(keep, keep)])[1]) < 1e-10
