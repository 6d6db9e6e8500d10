"""Raster helpers of the report's maps: PNG encoding (read back by matplotlib's PNG reader),
smoothing and marching-squares contours."""

from __future__ import annotations

import io

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from toothscan.raster import box_blur, contour_segments, png_bytes


def test_png_reads_back_pixel_for_pixel():
    import matplotlib.image

    rng = np.random.default_rng(3)
    rgba = rng.integers(0, 256, (7, 11, 4), dtype=np.uint8)
    back = matplotlib.image.imread(io.BytesIO(png_bytes(rgba)), format="png")
    assert back.shape == (7, 11, 4)
    assert np.array_equal(np.rint(back * 255).astype(np.uint8), rgba)


@settings(max_examples=25, deadline=None)
@given(st.floats(3.0, 12.0), st.floats(-2.0, 2.0), st.floats(-2.0, 2.0))
def test_contour_points_lie_on_the_level_set(radius, cx, cy):
    """The contour of a cone at a level is a circle; every segment end lies on it to within
    the linear interpolation's error, and the segments go all the way round."""
    y, x = np.mgrid[0:40, 0:40].astype(float)
    field = np.hypot(x - 20 - cx, y - 20 - cy)
    segs = contour_segments(field, radius)
    r = np.hypot(segs[..., 0] - 20 - cx, segs[..., 1] - 20 - cy)
    assert np.abs(r - radius).max() < 0.1
    angles = np.arctan2(segs[..., 1] - 20 - cy, segs[..., 0] - 20 - cx).ravel()
    assert np.histogram(angles, bins=8, range=(-np.pi, np.pi))[0].min() > 0
    # each cell the circle crosses gives one segment: the length adds up to the perimeter
    length = np.linalg.norm(segs[:, 1] - segs[:, 0], axis=1).sum()
    assert abs(length - 2 * np.pi * radius) < 0.05 * 2 * np.pi * radius


def test_nan_is_outside_and_blur_keeps_constants():
    field = np.full((5, 5), 1.0)
    field[:, :2] = np.nan
    assert len(contour_segments(field, 0.5)) == 4  # along the edge of the measured part
    assert np.allclose(box_blur(np.full((6, 4), 2.5), passes=3), 2.5)
    spike = np.zeros((9, 9))
    spike[4, 4] = 9.0
    assert box_blur(spike, passes=1).sum() == np.float64(9.0)
