"""Measured scan lines: probe centres grouped by line, read from arrays or a CSV file.

Coordinates are mm in the gear (member) frame. Lines are ordered toe to heel, the points of
each line root to tip. The CSV format is documented in ``docs/csv-format.md``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from toothscan.geometry.errors import BadInput
from toothscan.reconstruct.points_csv import PointsTable, read_points_table

MIN_LINES = 4
MIN_POINTS = 4
DUPLICATE_TOL = 1e-6  # mm: two probe centres closer than this are the same point


@dataclass
class Scan:
    """Probe centres of n lines: ``centres`` (N, 3) mm, line k is rows offsets[k]:offsets[k+1].

    ``normals`` (N, 3) are nominal unit normals out of the material, or None. ``rows`` and
    ``source`` locate each point in its input for error messages.
    """

    centres: np.ndarray
    offsets: np.ndarray
    line_ids: np.ndarray
    index: np.ndarray
    normals: np.ndarray | None = None
    rows: np.ndarray | None = None
    source: str = "points"

    @property
    def n_lines(self) -> int:
        return len(self.offsets) - 1

    @property
    def counts(self) -> np.ndarray:
        return np.diff(self.offsets)

    @property
    def is_grid(self) -> bool:
        """True when every line has the same number of points."""
        return bool(np.all(self.counts == self.counts[0]))

    def line_of_point(self) -> np.ndarray:
        """Line position (0 .. n-1) of every point."""
        return np.repeat(np.arange(self.n_lines), self.counts)

    def where(self, point: int, column: int = 1) -> str:
        """``source:row:column`` of a point (row 1-based including the header)."""
        row = int(self.rows[point]) if self.rows is not None else point
        return f"{self.source}:{row}:{column}"

    @classmethod
    def from_arrays(
        cls,
        centres: np.ndarray,
        line: np.ndarray,
        index: np.ndarray | None = None,
        normals: np.ndarray | None = None,
        rows: np.ndarray | None = None,
        source: str = "points",
        min_lines: int = MIN_LINES,
    ) -> Scan:
        """Group points by line (rows in order, lines toe to heel) and validate them
        (validation lines may be fewer than a model needs: ``min_lines``)."""
        centres = np.asarray(centres, dtype=float).reshape(-1, 3)
        line = np.asarray(line).reshape(-1)
        n = len(centres)
        if index is None:
            index = _running_index(line)
        index = np.asarray(index).reshape(-1)
        if rows is None:
            rows = np.arange(n)
        if normals is not None:
            normals = np.asarray(normals, dtype=float).reshape(-1, 3)
        if len(line) != n or len(index) != n or (normals is not None and len(normals) != n):
            raise BadInput(f"{source}: columns have different lengths")
        if n == 0:
            raise BadInput(f"{source}: no points")
        starts = np.flatnonzero(np.r_[True, line[1:] != line[:-1]])
        offsets = np.r_[starts, n].astype(np.int64)
        scan = cls(centres, offsets, line[starts], index, normals, np.asarray(rows), source)
        scan.validate(min_lines)
        return scan

    def validate(self, min_lines: int = MIN_LINES) -> None:
        """Raise BadInput (one line, naming what and where) for data toothscan cannot use."""
        c = self.centres
        bad = ~np.isfinite(c)
        if bad.any():
            p, k = np.argwhere(bad)[0]
            raise BadInput(f"{self.where(p, 3 + k)}: {'xyz'[k]} is not a finite number")
        if self.normals is not None:
            bad = ~np.isfinite(self.normals)
            if bad.any():
                p, k = np.argwhere(bad)[0]
                raise BadInput(f"{self.where(p, 6 + k)}: n{'xyz'[k]} is not a finite number")
            norm = np.linalg.norm(self.normals, axis=1)
            if np.any(np.abs(norm - 1) > 1e-3):
                p = int(np.argmax(np.abs(norm - 1)))
                raise BadInput(
                    f"{self.where(p, 6)}: normal is not a unit vector (|n| = {norm[p]:g})")
        lid = self.line_ids
        seen = np.diff(lid.astype(np.int64)) <= 0
        if seen.any():
            k = int(np.argmax(seen)) + 1
            raise BadInput(
                f"{self.where(int(self.offsets[k]))}: line {lid[k]} out of order "
                f"(after line {lid[k - 1]}; lines must be listed toe to heel, once each)"
            )
        if self.n_lines < min_lines:
            raise BadInput(f"{self.source}: {self.n_lines} lines, at least {min_lines} needed")
        short = self.counts < MIN_POINTS
        if short.any():
            k = int(np.argmax(short))
            raise BadInput(
                f"{self.where(int(self.offsets[k]))}: line {lid[k]} has {self.counts[k]} points, "
                f"at least {MIN_POINTS} needed"
            )
        line_pos = self.line_of_point()
        step = np.diff(self.index.astype(np.int64))
        same_line = line_pos[1:] == line_pos[:-1]
        bad = same_line & (step <= 0)
        if bad.any():
            p = int(np.argmax(bad)) + 1
            raise BadInput(
                f"{self.where(p, 2)}: index {self.index[p]} out of order in line "
                f"{lid[line_pos[p]]} (points must run root to tip)"
            )
        pairs = cKDTree(c).query_pairs(DUPLICATE_TOL, output_type="ndarray")
        if len(pairs):
            a, b = np.sort(pairs[np.argmin(pairs.max(axis=1))])
            raise BadInput(f"{self.where(b, 3)}: duplicated point (same as {self.where(a, 3)})")
        self._check_line_order()

    def _check_line_order(self) -> None:
        """Lines must progress monotonically toe to heel (checked on line centroids)."""
        cent = np.add.reduceat(self.centres, self.offsets[:-1], axis=0) / self.counts[:, None]
        axis = cent[-1] - cent[0]
        s = (cent - cent[0]) @ axis
        bad = np.diff(s) <= 0
        if bad.any():
            k = int(np.argmax(bad)) + 1
            raise BadInput(
                f"{self.where(int(self.offsets[k]))}: line {self.line_ids[k]} out of order "
                "(its points lie outside the run of its neighbours toe to heel)"
            )


def _running_index(line: np.ndarray) -> np.ndarray:
    n = len(line)
    starts = np.flatnonzero(np.r_[True, line[1:] != line[:-1]])
    return np.arange(n) - np.repeat(starts, np.diff(np.r_[starts, n]))


def read_points_csv(path: str | Path, min_lines: int = MIN_LINES) -> Scan:
    """Read a points CSV (docs/csv-format.md) into a validated Scan."""
    return scan_of_table(read_points_table(path), min_lines)


def scan_of_table(table: PointsTable, min_lines: int = MIN_LINES) -> Scan:
    """The validated Scan of a points table (its rows in file order)."""
    return Scan.from_arrays(table.xyz, table.line, table.index, table.normals, table.rows,
                            table.source, min_lines)
