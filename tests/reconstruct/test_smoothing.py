"""Penalized B-spline smoothing with REML (docs/reconstruction.md §4.5): the criterion, edf and
standard errors against dense linear algebra; what the chosen smoothing recovers."""

from __future__ import annotations

import numpy as np
import pytest

from toothscan.reconstruct.nurbs import design_matrix
from toothscan.reconstruct.smoothing import (
    NULL_DIM,
    _Criterion,
    _design,
    _Normal,
    _Penalty,
    penalized_fit,
    second_differences,
    sharp_mask,
    uniform_knots,
)


def field(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """A smooth deviation field, mm: a 5 µm dent and a gentle wave."""
    return -5e-3 * np.exp(-((u - 0.4) ** 2 / 0.02 + (v - 0.6) ** 2 / 0.05)) \
        + 1e-3 * np.sin(3 * u + v)


def lines(n_lines: int = 17, m: int = 31, seed: int = 0) -> np.ndarray:
    """uv (n_lines * m, 2) of slanted scan lines: dense along u, sparse across (v)."""
    rng = np.random.default_rng(seed)
    u = np.tile(np.linspace(0, 1, m), n_lines)
    v = np.repeat(np.linspace(0, 1, n_lines), m) + 0.02 * (u - 0.5)
    return np.clip(np.column_stack([u, v + 1e-3 * rng.normal(size=len(u))]), 0, 1)


def dense_penalty(shape, theta, sharp=None):
    n_out, n_in = shape
    d_out = np.kron(second_differences(n_out).toarray(), np.eye(n_in))
    d_in = np.kron(np.eye(n_out), second_differences(n_in).toarray())
    w_out, w_in = np.ones(len(d_out)), np.ones(len(d_in))
    if sharp is not None:
        kappa = np.exp(theta[2])
        w_out[np.abs(d_out[:, sharp.ravel()]).sum(axis=1) > 0] = kappa
        w_in[np.abs(d_in[:, sharp.ravel()]).sum(axis=1) > 0] = kappa
    lam = np.exp(theta[:2])
    return lam[0] * d_out.T @ (w_out[:, None] * d_out) + lam[1] * d_in.T @ (w_in[:, None] * d_in)


def dense_reml(b, y, s):
    """(n - 4) log(yᵀy - βᵀBᵀy) + log|BᵀB + S| - log|S|₊ with dense matrices."""
    a = b.T @ b + s
    beta = np.linalg.solve(a, b.T @ y)
    e = np.linalg.eigvalsh(s)
    pdet = np.sum(np.log(e[NULL_DIM:]))
    return (len(y) - NULL_DIM) * np.log(y @ y - beta @ b.T @ y) + np.linalg.slogdet(a)[1] - pdet


@pytest.mark.parametrize("sharp", [False, True])
def test_reml_criterion_matches_dense_algebra(sharp):
    uv = lines(9, 15)
    y = field(uv[:, 0], uv[:, 1]) + np.random.default_rng(1).normal(0, 3e-4, len(uv))
    tu, tv = uniform_knots(12), uniform_knots(9)
    b = _design(uv, tu, tv, False)
    shape = (12, 9)
    eq = _Normal.build(b, y[:, None], shape)
    mask = None
    if sharp:
        mask = np.zeros(shape, dtype=bool)
        mask[4:7, 3:5] = True
    crit = _Criterion(eq, _Penalty(shape, mask))
    thetas = [np.array([-2.0, -1.0]), np.array([-4.0, 0.5]), np.array([1.0, -3.0])]
    if sharp:
        thetas = [np.r_[t, k] for t, k in zip(thetas, (-3.0, -0.5, -6.0), strict=True)]
    ours = np.array([crit(t) for t in thetas])
    dense = np.array([dense_reml(b.toarray(), y, dense_penalty(shape, t, mask)) for t in thetas])
    # the plain criterion is exact; with the corners pinned it is exact up to a constant
    if not sharp:
        assert np.allclose(ours, dense, rtol=0, atol=1e-6)
    assert np.allclose(np.diff(ours), np.diff(dense), rtol=0, atol=1e-6)


def test_edf_and_standard_errors_match_dense_algebra():
    uv = lines(9, 15)
    y = field(uv[:, 0], uv[:, 1]) + np.random.default_rng(2).normal(0, 3e-4, len(uv))
    tu, tv = uniform_knots(12), uniform_knots(9)
    fit = penalized_fit(uv, y, tu, tv, sharp_z=None)
    sm = fit.smoothing
    b = design_matrix(uv, tu, tv).toarray()
    theta = np.log([sm.lam_u, sm.lam_v])
    a_inv = np.linalg.inv(b.T @ b + dense_penalty((12, 9), theta))
    assert sm.edf == pytest.approx(np.trace(a_inv @ b.T @ b), rel=1e-9)
    hat = b @ a_inv @ b.T
    resid = y - hat @ y
    assert sm.scale == pytest.approx(np.sqrt(resid @ resid / (len(y) - sm.edf)), rel=1e-9)
    # the noise: residual degrees of freedom n - tr(2H - H²), tr(H²) estimated (Hutchinson)
    dof = len(y) - 2 * np.trace(hat) + np.sum(hat * hat)
    assert sm.sigma == pytest.approx(np.sqrt(resid @ resid / dof), rel=0.02)
    q = np.random.default_rng(3).uniform(0, 1, (20, 2))
    bq = design_matrix(q, tu, tv).toarray()
    se = sm.scale * np.sqrt(np.einsum("ki,ij,kj->k", bq, a_inv, bq))
    assert np.allclose(fit.standard_error(q), se, rtol=1e-8)
    assert np.allclose(fit.values(uv), b @ a_inv @ b.T @ y, atol=1e-12)


def test_reml_finds_the_minimum():
    uv = lines()
    y = field(uv[:, 0], uv[:, 1]) + np.random.default_rng(4).normal(0, 3e-4, len(uv))
    tu, tv = uniform_knots(34), uniform_knots(20)
    fit = penalized_fit(uv, y, tu, tv, sharp_z=None)
    eq = _Normal.build(_design(uv, tu, tv, False), y[:, None], (34, 20))
    crit = _Criterion(eq, _Penalty((34, 20)))
    best = np.log([fit.smoothing.lam_u, fit.smoothing.lam_v])
    v0 = crit(best)
    for step in ([0.7, 0], [-0.7, 0], [0, 0.7], [0, -0.7], [0.7, 0.7], [-0.7, -0.7]):
        assert crit(best + np.array(step)) > v0 - 0.05


@pytest.mark.parametrize("sigma", [1e-4, 3e-4, 1e-3])
def test_noise_and_band_are_recovered(sigma):
    """σ̂ within 8 % of the noise; the 95 % band covers the truth at 88-99 % of the surface
    (three scans)."""
    tu, tv = uniform_knots(34), uniform_knots(28)
    g = np.random.default_rng(9).uniform(0.02, 0.98, (4000, 2))
    covered = []
    for seed in range(3):
        uv = lines(seed=seed)
        rng = np.random.default_rng(100 + seed)
        y = field(uv[:, 0], uv[:, 1]) + rng.normal(0, sigma, len(uv))
        fit = penalized_fit(uv, y, tu, tv)
        assert fit.smoothing.sigma == pytest.approx(sigma, rel=0.08)
        assert 10 < fit.smoothing.edf < len(uv) / 2
        err = np.abs(fit.values(g) - field(g[:, 0], g[:, 1]))
        covered.append(np.mean(err <= 1.96 * fit.standard_error(g)))
    assert 0.88 <= np.mean(covered) <= 0.99


def test_anisotropic_smoothing_follows_the_data():
    """Structure along u only: the smoothing along v is much stiffer than along u."""
    uv = lines()
    rng = np.random.default_rng(5)
    y = 3e-3 * np.sin(9 * uv[:, 0]) + rng.normal(0, 3e-4, len(uv))
    fit = penalized_fit(uv, y, uniform_knots(34), uniform_knots(20), sharp_z=None)
    assert fit.smoothing.lam_v > 100 * fit.smoothing.lam_u


def test_extra_components_share_the_smoothing():
    uv = lines(9, 15)
    y = field(uv[:, 0], uv[:, 1]) + np.random.default_rng(6).normal(0, 3e-4, len(uv))
    extra = np.column_stack([2 * y, np.full(len(y), 0.25)])
    fit = penalized_fit(uv, y, uniform_knots(12), uniform_knots(9), extra=extra)
    assert np.allclose(fit.coef[..., 1], 2 * fit.coef[..., 0], atol=1e-12)
    assert np.allclose(fit.coef[..., 2], 0.25, atol=1e-9)  # constants are not penalized


def pit(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """A 15 µm pit about two lines wide across and four points along."""
    rho2 = ((u - 0.45) / 0.07) ** 2 + ((v - 0.5) / 0.09) ** 2
    return -15e-3 * np.clip(1 - rho2, 0, None) ** 2


def test_a_sharp_pit_gets_its_own_smoothing():
    uv = lines()
    rng = np.random.default_rng(7)
    noise = rng.normal(0, 3e-4, len(uv))
    tu, tv = uniform_knots(34), uniform_knots(28)
    smooth = penalized_fit(uv, field(uv[:, 0], uv[:, 1]) + noise, tu, tv)
    assert smooth.smoothing.sharp == 0 and smooth.smoothing.kappa == 1.0
    truth = field(uv[:, 0], uv[:, 1]) + pit(uv[:, 0], uv[:, 1])
    fit = penalized_fit(uv, truth + noise, tu, tv)
    one = penalized_fit(uv, truth + noise, tu, tv, sharp_z=None)
    sm = fit.smoothing
    assert sm.sharp > 0 and sm.kappa < 0.5
    assert fit.sharp_points[np.argmin(pit(uv[:, 0], uv[:, 1]))]
    # one smoothing for all lets the pit's roughness through everywhere else
    far = pit(uv[:, 0], uv[:, 1]) == 0
    err = lambda f: np.sqrt(np.mean((f.values(uv) - truth)[far] ** 2))  # noqa: E731
    assert err(fit) < err(one)
    assert sm.sigma == pytest.approx(3e-4, rel=0.15)


def test_sharp_mask_marks_the_stencil_of_an_outlying_difference():
    net = np.random.default_rng(8).normal(0, 1e-3, (12, 10))
    assert not sharp_mask(net, 8.0).any()
    net[6, 4] -= 0.05
    mask = sharp_mask(net, 8.0)
    assert mask[6, 4] and mask[5, 4] and mask[7, 4] and mask[6, 3] and mask[6, 5]
    assert mask.sum() <= 25
