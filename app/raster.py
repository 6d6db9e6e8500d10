"""Fields on a regular raster for the report's maps: PNG encoding, smoothing and contours.

A field is a 2-D array (rows bottom to top, columns left to right) with NaN where nothing was
measured. Everything here is numpy and the standard library (zlib): no imaging library.
"""

from __future__ import annotations

import base64
import struct
import zlib

import numpy as np


def png_bytes(rgba: np.ndarray) -> bytes:
    """An 8-bit RGBA PNG of ``rgba`` (H, W, 4) uint8, row 0 at the top."""
    h, w, _ = rgba.shape
    raw = np.concatenate([np.zeros((h, 1), np.uint8), rgba.reshape(h, w * 4)], axis=1)

    def chunk(kind: bytes, data: bytes) -> bytes:
        body = kind + data
        return struct.pack(">I", len(data)) + body + struct.pack(">I", zlib.crc32(body))

    header = struct.pack(">IIBBBBB", w, h, 8, 6, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header)
            + chunk(b"IDAT", zlib.compress(raw.tobytes(), 6)) + chunk(b"IEND", b""))


def png_data_uri(rgba: np.ndarray) -> str:
    return "data:image/png;base64," + base64.b64encode(png_bytes(rgba)).decode("ascii")


def box_blur(field: np.ndarray, passes: int = 2) -> np.ndarray:
    """3 x 3 mean filter applied ``passes`` times (edges repeat; NaN counts as 0)."""
    out = np.nan_to_num(np.asarray(field, float))
    for _ in range(passes):
        pad = np.pad(out, 1, mode="edge")
        out = sum(pad[i:i + out.shape[0], j:j + out.shape[1]]
                  for i in range(3) for j in range(3)) / 9.0
    return out


# Marching squares: corners c0 (i, j), c1 (i, j+1), c2 (i+1, j+1), c3 (i+1, j); edges
# 0 bottom (c0-c1), 1 right (c1-c2), 2 top (c3-c2), 3 left (c0-c3); case = sum of 2^k over
# the corners at or above the level -> the edge pairs the contour crosses.
CASES: dict[int, tuple[tuple[int, int], ...]] = {
    1: ((3, 0),), 2: ((0, 1),), 3: ((3, 1),), 4: ((1, 2),), 5: ((3, 2), (0, 1)),
    6: ((0, 2),), 7: ((3, 2),), 8: ((2, 3),), 9: ((0, 2),), 10: ((0, 3), (1, 2)),
    11: ((1, 2),), 12: ((3, 1),), 13: ((0, 1),), 14: ((3, 0),),
}


def contour_segments(field: np.ndarray, level: float) -> np.ndarray:
    """Line segments (S, 2, 2) of the ``level`` contour of ``field`` in (column, row)
    coordinates (fractional: points interpolated linearly along the cell edges)."""
    f = np.nan_to_num(np.asarray(field, float), nan=-np.inf if level > 0 else np.inf)
    c = [f[:-1, :-1], f[:-1, 1:], f[1:, 1:], f[1:, :-1]]
    case = sum((c[k] >= level).astype(int) << k for k in range(4))
    rows, cols = np.indices(case.shape)
    corners = [(0, 0), (0, 1), (1, 1), (1, 0)]  # (row, column) offsets of c0..c3
    ends = [(0, 1), (1, 2), (3, 2), (0, 3)]  # corner pairs of edges 0..3

    def point(edge: int, sel: np.ndarray) -> np.ndarray:
        a, b = ends[edge]
        va, vb = c[a][sel], c[b][sel]
        with np.errstate(invalid="ignore", divide="ignore"):
            t = np.where(np.isfinite(va) & np.isfinite(vb) & (vb != va),
                         (level - va) / (vb - va), 0.5)
        t = np.clip(t, 0.0, 1.0)
        ra, ca = corners[a]
        rb, cb = corners[b]
        return np.column_stack([cols[sel] + ca + t * (cb - ca), rows[sel] + ra + t * (rb - ra)])

    segments = [np.stack([point(e0, case == k), point(e1, case == k)], axis=1)
                for k, pairs in CASES.items() for e0, e1 in pairs if (case == k).any()]
    return np.concatenate(segments) if segments else np.zeros((0, 2, 2))
