"""CSV export and import of a run's committed lines (columns in docs/csv-format.md).

Export writes a header and one row per sample of the committed attempt of each line, lines in
plan order (toe to heel), points by target index (root to tip):
``line,index,x,y,z`` (probe centres, mm), ``nx,ny,nz`` (nominal normals, when the run knows
them) and the extra columns ``seq,tooth,flank``. Import reads the same columns; only
``line,index,x,y,z`` are required, and columns it does not know are ignored.
"""

from __future__ import annotations

import csv
import math
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from toothscan.acquisition.documents import new_run_id
from toothscan.acquisition.store import LineInfo, RunStore
from toothscan.geometry.errors import BadInput

REQUIRED = ("line", "index", "x", "y", "z")
NORMALS = ("nx", "ny", "nz")
EXTRA = ("seq", "tooth", "flank")


def export_csv(store: RunStore, run_id: str, path: str | Path, tooth: int | None = None,
               flank: str | None = None) -> int:
    """Write the committed samples of a run (optionally one tooth, one flank); returns the
    number of rows."""
    lines = [(info, attempt, s) for info, attempt, s in store.committed_lines(run_id)
             if tooth in (None, info.tooth) and flank in (None, info.flank)]
    with_normals = bool(lines) and all(info.normals is not None for info, _, _ in lines)
    n = 0
    with Path(path).open("w", newline="", encoding="utf-8") as f:
        out = csv.writer(f, lineterminator="\n")
        out.writerow(REQUIRED + (NORMALS if with_normals else ()) + EXTRA)
        for info, _, s in lines:
            for k in range(len(s)):
                idx = int(s["idx"][k])
                row: list[Any] = [info.line_id, idx, repr(float(s["x"][k])),
                                  repr(float(s["y"][k])), repr(float(s["z"][k]))]
                if with_normals:
                    assert info.normals is not None
                    row += [repr(float(v)) for v in info.normals[idx]]
                out.writerow(row + [int(s["seq"][k]), info.tooth, info.flank])
                n += 1
    return n


def import_csv(store: RunStore, path: str | Path, probe_radius: float, operator: str = "",
               part: dict[str, Any] | None = None) -> str:
    """Store a CSV of probe centres as a new, complete run; returns its run id."""
    path = Path(path)
    lines = list(_read_lines(path))
    if not lines:
        raise BadInput(f"{path}:2: no data rows")
    run_id = new_run_id()
    now = time.time()
    identity = {"model": "imported CSV", "firmware": "", "protocol_version": "",
                "serial_number": path.name, "probe_radius": probe_radius}
    with store.deferred():
        store("start", {"run_id": run_id, "time": now, "plan": None, "design_hash": "",
                        "instrument": identity, "operator": operator, "part": part or {},
                        "probe_radius": probe_radius})
        store.declare_lines(run_id, [info for info, _ in lines])
        total = 0
        for info, arrays in lines:
            key = {"run_id": run_id, "line_id": info.line_id, "attempt": 1}
            store("line_start", {**key, "tooth": info.tooth, "flank": info.flank,
                                 "n_targets": info.n_targets, "time": now})
            store("samples", {**key, **arrays})
            store("line_end", {**key, "n_samples": info.n_targets, "time": now})
            total += info.n_targets
        store("stop", {"run_id": run_id, "exit_status": "success",
                       "reason": f"imported from {path.name}", "time": now,
                       "n_lines": len(lines), "n_samples": total})
    return run_id


def _read_lines(path: Path) -> Iterator[tuple[LineInfo, dict[str, np.ndarray]]]:
    """Group the rows by line; BadInput names file:line for any malformed row."""
    try:
        handle = path.open(newline="", encoding="utf-8")
    except OSError as exc:
        raise BadInput(f"{path}: cannot read ({exc.strerror})") from None
    with handle:
        reader = csv.reader(handle)
        try:
            header = [h.strip().lower() for h in next(reader, [])]
            missing = [c for c in REQUIRED if c not in header]
            if missing:
                raise BadInput(f"{path}:1: missing column {missing[0]!r} "
                               f"(need {','.join(REQUIRED)})")
            has_n = [c in header for c in NORMALS]
            if any(has_n) and not all(has_n):
                raise BadInput(f"{path}:1: nx, ny and nz go together")
            col = {c: header.index(c) for c in REQUIRED + NORMALS + EXTRA if c in header}
            rows: list[tuple[int, list[str]]] = []
            current: int | None = None
            seen: set[int] = set()
            for row in reader:
                lineno = reader.line_num
                if not any(cell.strip() for cell in row):
                    continue
                if len(row) < len(header):
                    raise BadInput(f"{path}:{lineno}: {len(row)} cells, the header has "
                                   f"{len(header)}")
                line_id = _int(row[col["line"]], path, lineno, "line")
                if line_id != current and rows:
                    yield _line(rows, col, path)
                    rows = []
                if line_id != current:
                    if line_id in seen:
                        raise BadInput(f"{path}:{lineno}: line {line_id} appears twice "
                                       "(rows of a line must be together)")
                    seen.add(line_id)
                    current = line_id
                rows.append((lineno, row))
            if rows:
                yield _line(rows, col, path)
        except UnicodeDecodeError:
            raise BadInput(f"{path}: not a UTF-8 text file") from None
        except csv.Error as exc:
            raise BadInput(f"{path}:{reader.line_num}: {exc}") from None


def _line(rows: list[tuple[int, list[str]]], col: dict[str, int],
          path: Path) -> tuple[LineInfo, dict[str, np.ndarray]]:
    first_no, first = rows[0]
    index = [_int(r[col["index"]], path, n, "index") for n, r in rows]
    for k in range(1, len(index)):
        if index[k] <= index[k - 1]:
            raise BadInput(f"{path}:{rows[k][0]}: index {index[k]} does not increase "
                           f"(points of a line run root to tip, each once)")
    xyz = np.array([[_float(r[col[c]], path, n, c) for c in "xyz"] for n, r in rows])
    normals = None
    if "nx" in col:
        normals = np.zeros((index[-1] + 1, 3))
        normals[index] = [[_float(r[col[c]], path, n, c) for c in NORMALS] for n, r in rows]
    if "seq" in col:
        seq = np.array([_int(r[col["seq"]], path, n, "seq") for n, r in rows], dtype=np.int64)
    else:
        seq = np.arange(len(rows), dtype=np.int64)
    tooth = _int(first[col["tooth"]], path, first_no, "tooth") if "tooth" in col else 0
    flank = first[col["flank"]].strip() if "flank" in col else ""
    info = LineInfo(_int(first[col["line"]], path, first_no, "line"), tooth, flank, len(rows),
                    normals)
    return info, {"seq": seq, "index": np.array(index, dtype=np.int32), "xyz": xyz}


def _int(cell: str, path: Path, lineno: int, column: str) -> int:
    try:
        return int(cell.strip())
    except ValueError:
        raise BadInput(f"{path}:{lineno}: {column} = {cell.strip()!r} is not an integer") from None


def _float(cell: str, path: Path, lineno: int, column: str) -> float:
    try:
        value = float(cell)
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        raise BadInput(f"{path}:{lineno}: {column} = {cell.strip()!r} is not a finite number")
    return value
