"""Segmentation by region growing against planted wear (docs/reconstruction.md §4.4)."""

from __future__ import annotations

import numpy as np
import pytest

from toothscan.reconstruct.deviations import against_nominal
from toothscan.reconstruct.mesh import face_geometry, face_neighbours
from toothscan.reconstruct.pipeline import compensate
from toothscan.reconstruct.segment import noise_sigma, segment_improved, segment_papers, t_values


def _setup(flank, seed):
    f, p = flank.lines(17, 31)
    scan = flank.scan(f, p, 1.0, sigma=3e-4, seed=seed)
    comp = compensate(scan, 1.0, scan.normals, flank)
    dev = against_nominal(comp.points, flank)
    sigma = noise_sigma(dev.d, scan.offsets)
    # ground truth per triangle: mean planted wear depth of its vertices deeper than 1 µm
    depth = flank.wear_depth(f.reshape(-1), p.reshape(-1))[comp.faces].mean(axis=1)
    return comp, dev, sigma, depth > 1e-3


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_improved_finds_planted_wear(worn, seed):
    comp, dev, sigma, truth = _setup(worn, seed)
    assert 0.2e-3 < sigma < 0.45e-3  # noise sigma 0.3 µm recovered
    seg = segment_improved(dev.st, dev.d, comp.faces, sigma, vertices=comp.points)
    assert _iou(seg.wear, truth) >= 0.8
    area = face_geometry(comp.points, comp.faces)[1]
    assert seg.area_ratio == pytest.approx(area[seg.wear].sum() / area.sum())


def test_improved_on_unworn_flank_finds_no_wear(unworn):
    comp, dev, sigma, _ = _setup(unworn, 4)
    seg = segment_improved(dev.st, dev.d, comp.faces, sigma)
    assert seg.area_ratio < 0.05  # noise alone: a few per cent of false wear at most


def test_improved_is_deterministic(worn):
    comp, dev, sigma, _ = _setup(worn, 1)
    a = segment_improved(dev.st, dev.d, comp.faces, sigma)
    b = segment_improved(dev.st, dev.d, comp.faces, sigma)
    assert np.array_equal(a.labels, b.labels)


def test_papers_variant_runs_and_is_worse(worn):
    comp, dev, sigma, truth = _setup(worn, 1)
    papers = segment_papers(comp.points, comp.faces)
    improved = segment_improved(dev.st, dev.d, comp.faces, sigma)
    assert papers.method == "papers" and papers.labels.shape == (len(comp.faces),)
    assert _iou(papers.wear, truth) < _iou(improved.wear, truth)


def test_papers_regions_are_angle_components():
    # two planes meeting at a 10 degree crease: two regions, none left over
    x, y = np.meshgrid(np.linspace(-5, 5, 21), np.linspace(0, 8, 9))
    z = np.where(x > 0, np.tan(np.radians(10)) * x, 0.0)
    pts = np.c_[x.ravel(), y.ravel(), z.ravel()]
    from toothscan.reconstruct.mesh import triangulate_lines

    faces = triangulate_lines(pts, np.arange(10) * 21)
    seg = segment_papers(pts, faces, angle=np.radians(2), min_region=0.1)
    labels = set(seg.labels.tolist())
    assert labels == {0, 1}
    nrm = face_geometry(pts, faces)[0]
    nb = face_neighbours(faces, len(pts))
    t = t_values(nrm, nb)
    assert np.isinf(t[(nb < 0).any(axis=1)]).all()


@pytest.mark.parametrize("seed", [1, 2])
def test_pipeline_segmentation_on_the_unworn_envelope(worn, unworn, seed):
    """The pipeline grows on the deviation from the one-sided form fit (plane reference)."""
    from toothscan.reconstruct.pipeline import build_surface

    f, p = worn.lines(17, 31)
    res = build_surface(worn.scan(f, p, 1.0, sigma=3e-4, seed=seed), 1.0, worn)
    depth = worn.wear_depth(f.reshape(-1), p.reshape(-1))[res.comp.faces].mean(axis=1)
    assert _iou(res.segmentation.wear, depth > 1e-3) >= 0.85
    clean = build_surface(unworn.scan(f, p, 1.0, sigma=3e-4, seed=seed), 1.0, unworn)
    assert clean.segmentation.area_ratio < 0.05
