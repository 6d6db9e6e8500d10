"""The points CSV of docs/csv-format.md: the one reader and writer of that format.

A table of probe centres, one row per sample: ``line,index,x,y,z`` (required), ``nx,ny,nz``
(nominal unit normals; all three or none) and ``seq,tooth,flank`` (optional). The reader
checks every cell and names ``FILE:ROW:COLUMN`` (1-based, row 1 the header) for the first one
it cannot use; grouping and ordering rules are :meth:`Scan.validate`'s.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from toothscan.geometry.errors import BadInput
from toothscan.geometry.files import MAX_IMPORT_BYTES, atomic_write, check_input
from toothscan.geometry.limits import MAX_LINE_ID, MAX_LINE_TARGETS, MAX_TEETH

REQUIRED = ("line", "index", "x", "y", "z")
NORMALS = ("nx", "ny", "nz")
EXTRA = ("seq", "tooth", "flank")
INTEGER = ("line", "index", "seq", "tooth")
RANGES = {"line": (0, MAX_LINE_ID), "index": (0, MAX_LINE_TARGETS - 1),
          "seq": (0, (1 << 63) - 1), "tooth": (0, MAX_TEETH - 1)}
FLANKS = ("concave", "convex", "")


@dataclass(frozen=True)
class PointsTable:
    """The rows of a points CSV as arrays: line ids and indices (N,) int64, probe centres
    ``xyz`` (N, 3) mm, and the optional columns (None where absent): ``normals`` (N, 3),
    ``seq`` and ``tooth`` (N,) int64, ``flank`` (N,) str. ``rows`` are the file rows (N,)."""

    line: np.ndarray
    index: np.ndarray
    xyz: np.ndarray
    normals: np.ndarray | None = None
    seq: np.ndarray | None = None
    tooth: np.ndarray | None = None
    flank: np.ndarray | None = None
    rows: np.ndarray | None = None
    source: str = "points"

    def __len__(self) -> int:
        return len(self.line)


def read_points_table(path: str | Path) -> PointsTable:
    """Read and check every cell of a points CSV; BadInput ``FILE:ROW:COLUMN: what``."""
    name = str(path)
    _check_text(check_input(path, "points CSV", MAX_IMPORT_BYTES), name)
    try:
        handle = Path(path).open(newline="", encoding="utf-8-sig")  # a BOM is allowed
    except OSError as exc:
        raise BadInput(f"{name}: cannot read ({exc.strerror})") from None
    with handle:
        reader = csv.reader(handle)
        try:
            header = next(reader, None)
            if header is None:
                raise BadInput(f"{name}:1:1: empty file, expected a header with "
                               f"{','.join(REQUIRED)}")
            col = _columns([h.strip().lower() for h in header], name)
            cells: list[list[str]] = []
            rows: list[int] = []
            for row in reader:
                if not any(cell.strip() for cell in row):
                    continue
                if len(row) < len(header):
                    raise BadInput(f"{name}:{reader.line_num}:{len(row) + 1}: row has "
                                   f"{len(row)} cells, the header has {len(header)}")
                cells.append(row)
                rows.append(reader.line_num)
        except UnicodeDecodeError:
            raise BadInput(f"{name}: not a UTF-8 text file") from None
        except csv.Error as exc:
            raise BadInput(f"{name}:{reader.line_num}: {exc}") from None
    if not cells:
        raise BadInput(f"{name}:2:1: no data rows")
    return _table(cells, np.asarray(rows), col, name)


def _check_text(path: Path, name: str) -> None:
    """BadInput for a file that is UTF-16/32 or binary (a clearer line than a decode error)."""
    with path.open("rb") as fh:
        head = fh.read(4096)
    if head.startswith((b"\xff\xfe", b"\xfe\xff")):
        raise BadInput(f"{name}: is UTF-16 text; save it as UTF-8 (comma-separated)")
    if b"\x00" in head:
        raise BadInput(f"{name}: is not a text file (it holds NUL bytes)")


def _columns(header: list[str], name: str) -> dict[str, int]:
    if len(header) == 1 and ";" in header[0] and "line" in header[0]:
        raise BadInput(f"{name}:1:1: columns are separated by ';': expected ',' "
                       f"(header {','.join(REQUIRED)},...)")
    if len(header) == 1 and "\t" in header[0]:
        raise BadInput(f"{name}:1:1: columns are separated by tabs: expected ','")
    missing = [c for c in REQUIRED if c not in header]
    if missing:
        raise BadInput(f"{name}:1:1: missing column {missing[0]!r} (need {','.join(REQUIRED)})")
    have_n = [c in header for c in NORMALS]
    if any(have_n) and not all(have_n):
        lacking = NORMALS[have_n.index(False)]
        raise BadInput(f"{name}:1:1: missing column {lacking!r} (nx,ny,nz go together)")
    return {c: header.index(c) for c in REQUIRED + NORMALS + EXTRA if c in header}


def _table(cells: list[list[str]], rows: np.ndarray, col: dict[str, int],
           name: str) -> PointsTable:
    def numbers(c: str) -> np.ndarray:
        return np.array([_number(r[col[c]], name, int(n), col[c] + 1, c, c in INTEGER)
                         for r, n in zip(cells, rows, strict=True)])

    flank = None
    if "flank" in col:
        flank = np.array([r[col["flank"]].strip() for r in cells], dtype=object)
        bad = ~np.isin(flank, FLANKS)
        if bad.any():
            k = int(np.argmax(bad))
            raise BadInput(f"{name}:{rows[k]}:{col['flank'] + 1}: flank {flank[k]!r} is not "
                           "concave or convex")
    return PointsTable(
        line=numbers("line").astype(np.int64), index=numbers("index").astype(np.int64),
        xyz=np.column_stack([numbers(c) for c in "xyz"]),
        normals=np.column_stack([numbers(c) for c in NORMALS]) if "nx" in col else None,
        seq=numbers("seq").astype(np.int64) if "seq" in col else None,
        tooth=numbers("tooth").astype(np.int64) if "tooth" in col else None,
        flank=flank, rows=rows, source=name)


def _number(cell: str, name: str, row: int, column: int, what: str, integer: bool) -> float:
    """A float cell, or an integer cell (also written as an integral float, e.g. ``3.0``) in
    the range of its column."""
    text = cell.strip()
    where = f"{name}:{row}:{column}: {what}"
    if integer:
        try:
            value = int(text)
        except ValueError:
            pass
        else:
            lo, hi = RANGES[what]
            if not lo <= value <= hi:
                raise BadInput(f"{where} {text[:30]!r} is outside {lo}..{hi}")
            return value
    try:
        value = float(text)
    except ValueError:
        raise BadInput(f"{where} is not {'an integer' if integer else 'a number'} "
                       f"({text!r})") from None
    if not math.isfinite(value):
        raise BadInput(f"{where} is not a finite number ({text!r})")
    if integer and not value.is_integer():
        raise BadInput(f"{where} must be an integer ({text!r})")
    if integer:
        lo, hi = RANGES[what]
        if not lo <= value <= hi or abs(value) >= 2**53:
            raise BadInput(f"{where} {text[:30]!r} is outside {lo}..{hi} (or not exact)")
        return int(value)
    return value


def write_points_csv(path: str | Path, table: PointsTable) -> int:
    """Write ``table`` (floats as ``repr``: bit-exact on reading back); returns the rows."""
    columns = list(REQUIRED)
    cols: list[list[str]] = [table.line.astype(str).tolist(), table.index.astype(str).tolist()]
    cols += [[repr(v) for v in table.xyz[:, k].tolist()] for k in range(3)]
    if table.normals is not None:
        columns += NORMALS
        cols += [[repr(v) for v in table.normals[:, k].tolist()] for k in range(3)]
    for key in EXTRA:
        value = getattr(table, key)
        if value is not None:
            columns.append(key)
            cols.append([str(v) for v in value.tolist()])
    if table.flank is not None:  # the one text column: never a formula for a spreadsheet
        bad = ~np.isin(table.flank, FLANKS)
        if bad.any():
            raise BadInput(f"flank {str(table.flank[np.argmax(bad)])[:40]!r} is not concave or "
                           "convex: not written")
    with atomic_write(path, "points CSV", newline="") as fh:
        out = csv.writer(fh, lineterminator="\n")
        out.writerow(columns)
        out.writerows(zip(*cols, strict=True))
    return len(table)
