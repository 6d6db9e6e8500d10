"""The points CSV of docs/csv-format.md: the one reader and writer of that format.

A table of probe centres, one row per sample: ``line,index,x,y,z`` (required), ``nx,ny,nz``
(nominal unit normals; all three or none) and ``seq,tooth,flank,role`` (optional), after
optional ``#`` lines that describe the whole file (:class:`PointsHeader`: the run, design
name and hash, member, probe radius, units). The reader checks every cell and names
``FILE:ROW:COLUMN`` (1-based lines of the file) for the first one it cannot use; grouping and
ordering rules are :meth:`Scan.validate`'s.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from toothscan.geometry.errors import BadInput
from toothscan.geometry.files import MAX_IMPORT_BYTES, atomic_write, check_input
from toothscan.geometry.limits import MAX_LINE_ID, MAX_LINE_TARGETS, MAX_TEETH

REQUIRED = ("line", "index", "x", "y", "z")
NORMALS = ("nx", "ny", "nz")
EXTRA = ("seq", "tooth", "flank", "role")
INTEGER = ("line", "index", "seq", "tooth")
RANGES = {"line": (0, MAX_LINE_ID), "index": (0, MAX_LINE_TARGETS - 1),
          "seq": (0, (1 << 63) - 1), "tooth": (0, MAX_TEETH - 1)}
FLANKS = ("concave", "convex", "")
ROLES = ("measure", "validation")
MEMBERS = ("gear", "pinion")
FORMAT = "toothscan points CSV 1"
MAX_PROBE_RADIUS = 100.0  # mm, as docs/plan-format.md
FORMULA = ("=", "+", "-", "@")  # a text cell starting so is a formula to a spreadsheet


@dataclass(frozen=True)
class PointsHeader:
    """What the ``#`` lines before the column header say of the whole file (every key
    optional): the run it was exported from, the design's name and hash, the member, the
    ball radius (mm), the length unit (mm only), and a tooth and flank for files without
    those columns."""

    format: str = ""
    run_id: str = ""
    design_name: str = ""
    design_hash: str = ""
    member: str = ""
    probe_radius: float | None = None
    units: str = "mm"
    tooth: int | None = None
    flank: str = ""

    def lines(self) -> list[list[str]]:
        """The header as CSV rows ``["# key", "value"]`` (keys with a value only)."""
        rows = []
        for f in fields(self):
            value = getattr(self, f.name)
            if value is None or value == "":
                continue
            text = repr(value) if isinstance(value, float) else str(value)
            rows.append([f"# {f.name}", " " + text if text.startswith(FORMULA) else text])
        return rows

@dataclass(frozen=True)
class PointsTable:
    """The rows of a points CSV as arrays: line ids and indices (N,) int64, probe centres
    ``xyz`` (N, 3) mm, and the optional columns (None where absent): ``normals`` (N, 3),
    ``seq`` and ``tooth`` (N,) int64, ``flank`` and ``role`` (N,) str. ``rows`` are the
    file rows (N,); ``header`` the file's ``#`` lines."""

    line: np.ndarray
    index: np.ndarray
    xyz: np.ndarray
    normals: np.ndarray | None = None
    seq: np.ndarray | None = None
    tooth: np.ndarray | None = None
    flank: np.ndarray | None = None
    rows: np.ndarray | None = None
    source: str = "points"
    role: np.ndarray | None = None
    header: PointsHeader = field(default_factory=PointsHeader)

    def __len__(self) -> int:
        return len(self.line)

    def subset(self, rows: np.ndarray) -> PointsTable:
        """The table of the given rows (indices or a mask), same header."""
        def pick(a: np.ndarray | None) -> np.ndarray | None:
            return None if a is None else a[rows]

        return PointsTable(self.line[rows], self.index[rows], self.xyz[rows],
                           pick(self.normals), pick(self.seq), pick(self.tooth),
                           pick(self.flank), pick(self.rows), self.source, pick(self.role),
                           self.header)

    def teeth(self) -> np.ndarray:
        """The tooth of every row: the column, else the header's, else 0."""
        if self.tooth is not None:
            return self.tooth
        return np.full(len(self), self.header.tooth or 0, dtype=np.int64)

    def flanks(self) -> np.ndarray:
        """The flank of every row: the column, else the header's ('' if neither)."""
        if self.flank is not None:
            return self.flank
        return np.full(len(self), self.header.flank, dtype=object)

    def roles(self) -> np.ndarray:
        """The role of every row: the column, else 'measure'."""
        if self.role is not None:
            return self.role
        return np.full(len(self), "measure", dtype=object)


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
            meta: dict[str, tuple[str, int]] = {}
            header = next(reader, None)
            while header is not None and header and header[0].lstrip().startswith("#"):
                _meta_row(header, reader.line_num, meta)
                header = next(reader, None)
            if header is None:
                raise BadInput(f"{name}:{reader.line_num + 1}:1: empty file, expected a "
                               f"header with {','.join(REQUIRED)}")
            head_row = reader.line_num
            col = _columns([h.strip().lower() for h in header], name, head_row)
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
        raise BadInput(f"{name}:{head_row + 1}:1: no data rows")
    table = _table(cells, np.asarray(rows), col, name)
    return replace(table, header=_header(meta, name))


def _meta_row(row: list[str], lineno: int, meta: dict[str, tuple[str, int]]) -> None:
    """One ``#`` line: ``# key,value`` (or ``# key: value`` in one cell); a line without a
    key (a comment) is skipped."""
    first = row[0].lstrip()[1:].strip()
    if len(row) > 1:
        key, value = first, row[1]
    else:
        key, _, value = first.partition(":")
    key = key.strip().lower().replace(" ", "_")
    if key:
        meta[key] = (value.strip(), lineno)


def _header(meta: dict[str, tuple[str, int]], name: str) -> PointsHeader:
    """The checked header of the ``#`` lines (unknown keys are ignored)."""
    values: dict[str, Any] = {}
    for key, (text, lineno) in meta.items():
        where = f"{name}:{lineno}:2: # {key}"
        if key in ("format", "run_id", "design_name"):
            values[key] = text[:200]
        elif key == "design_hash":
            if not (len(text) <= 64 and all(c in "0123456789abcdef" for c in text)):
                raise BadInput(f"{where} {text[:40]!r} is not a design hash (hex digits)")
            values[key] = text
        elif key == "member":
            if text not in MEMBERS:
                raise BadInput(f"{where} {text[:40]!r} is not gear or pinion")
            values[key] = text
        elif key == "flank":
            if text not in FLANKS:
                raise BadInput(f"{where} {text[:40]!r} is not concave or convex")
            values[key] = text
        elif key == "units":
            if text.lower() != "mm":
                raise BadInput(f"{where} {text[:40]!r}: toothscan reads lengths in mm only")
            values[key] = "mm"
        elif key == "probe_radius":
            values[key] = _header_number(text, where, 0.0, MAX_PROBE_RADIUS, False)
        elif key == "tooth":
            values[key] = int(_header_number(text, where, 0, MAX_TEETH - 1, True))
    return PointsHeader(**values)


def _header_number(text: str, where: str, lo: float, hi: float, integer: bool) -> float:
    try:
        value = int(text) if integer else float(text)
    except ValueError:
        raise BadInput(f"{where} is not {'an integer' if integer else 'a number'} "
                       f"({text[:40]!r})") from None
    if not (math.isfinite(value) and (lo < value <= hi if not integer else lo <= value <= hi)):
        raise BadInput(f"{where} {text[:40]!r} is outside {'' if integer else '('}{lo:g}.."
                       f"{hi:g}{'' if integer else ']'}")
    return value


def _check_text(path: Path, name: str) -> None:
    """BadInput for a file that is UTF-16/32 or binary (a clearer line than a decode error)."""
    with path.open("rb") as fh:
        head = fh.read(4096)
    if head.startswith((b"\xff\xfe", b"\xfe\xff")):
        raise BadInput(f"{name}: is UTF-16 text; save it as UTF-8 (comma-separated)")
    if b"\x00" in head:
        raise BadInput(f"{name}: is not a text file (it holds NUL bytes)")


def _columns(header: list[str], name: str, row: int = 1) -> dict[str, int]:
    where = f"{name}:{row}:1"
    if len(header) == 1 and ";" in header[0] and "line" in header[0]:
        raise BadInput(f"{where}: columns are separated by ';': expected ',' "
                       f"(header {','.join(REQUIRED)},...)")
    if len(header) == 1 and "\t" in header[0]:
        raise BadInput(f"{where}: columns are separated by tabs: expected ','")
    missing = [c for c in REQUIRED if c not in header]
    if missing:
        raise BadInput(f"{where}: missing column {missing[0]!r} (need {','.join(REQUIRED)})")
    have_n = [c in header for c in NORMALS]
    if any(have_n) and not all(have_n):
        lacking = NORMALS[have_n.index(False)]
        raise BadInput(f"{where}: missing column {lacking!r} (nx,ny,nz go together)")
    return {c: header.index(c) for c in REQUIRED + NORMALS + EXTRA if c in header}


def _table(cells: list[list[str]], rows: np.ndarray, col: dict[str, int],
           name: str) -> PointsTable:
    def numbers(c: str) -> np.ndarray:
        return np.array([_number(r[col[c]], name, int(n), col[c] + 1, c, c in INTEGER)
                         for r, n in zip(cells, rows, strict=True)])

    flank = _words(cells, rows, col, "flank", FLANKS, name)
    role = _words(cells, rows, col, "role", ROLES, name)
    if role is not None:
        role[role == ""] = "measure"
    return PointsTable(
        line=numbers("line").astype(np.int64), index=numbers("index").astype(np.int64),
        xyz=np.column_stack([numbers(c) for c in "xyz"]),
        normals=np.column_stack([numbers(c) for c in NORMALS]) if "nx" in col else None,
        seq=numbers("seq").astype(np.int64) if "seq" in col else None,
        tooth=numbers("tooth").astype(np.int64) if "tooth" in col else None,
        flank=flank, rows=rows, source=name, role=role)


def _words(cells: list[list[str]], rows: np.ndarray, col: dict[str, int], key: str,
           allowed: tuple[str, ...], name: str) -> np.ndarray | None:
    """A text column whose cells are one of ``allowed`` (or empty), None if absent."""
    if key not in col:
        return None
    words = np.array([r[col[key]].strip() for r in cells], dtype=object)
    bad = ~np.isin(words, (*allowed, ""))
    if bad.any():
        k = int(np.argmax(bad))
        raise BadInput(f"{name}:{rows[k]}:{col[key] + 1}: {key} {words[k]!r} is not "
                       f"{' or '.join(w for w in allowed if w)}")
    return words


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
    """Write ``table``, its header as ``#`` lines first (floats as ``repr``: bit-exact on
    reading back); returns the rows."""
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
    for key, allowed in (("flank", FLANKS), ("role", ROLES)):  # never a spreadsheet formula
        words = getattr(table, key)
        bad = None if words is None else ~np.isin(words, allowed)
        if bad is not None and bad.any():
            raise BadInput(f"{key} {str(words[np.argmax(bad)])[:40]!r} is not "
                           f"{' or '.join(w for w in allowed if w)}: not written")
    with atomic_write(path, "points CSV", newline="") as fh:
        out = csv.writer(fh, lineterminator="\n")
        out.writerows(table.header.lines())
        out.writerow(columns)
        out.writerows(zip(*cols, strict=True))
    return len(table)
