"""Stored runs to and from the points CSV of docs/csv-format.md.

Export writes the committed attempt of each line, lines in plan order (toe to heel), points
by target index (root to tip), with the nominal normals when the run knows them and the
columns ``seq,tooth,flank``. Import reads the same file with the same reader and rules as
``toothscan reconstruct`` (:mod:`toothscan.reconstruct.points_csv`, :meth:`Scan.validate` per
tooth and flank) and stores it as a new, complete run.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from toothscan.acquisition.documents import new_run_id
from toothscan.acquisition.store import RunStore, StoredLine
from toothscan.reconstruct.points_csv import PointsTable, read_points_table, write_points_csv
from toothscan.reconstruct.scan import scan_of_table


def export_csv(store: RunStore, run_id: str, path: str | Path, tooth: int | None = None,
               flank: str | None = None) -> int:
    """Write the committed samples of a run (optionally one tooth, one flank); returns the
    number of rows."""
    lines = [(line, s) for line, _, s in store.committed_lines(run_id)
             if tooth in (None, line.tooth) and flank in (None, line.flank)]
    with_normals = bool(lines) and all(line.normals is not None for line, _ in lines)
    counts = [len(s) for _, s in lines]
    samples = np.concatenate([s for _, s in lines]) if lines else np.zeros(0, "i4, i8, 3f8")

    def per_line(values: list[Any]) -> np.ndarray:
        return np.repeat(np.array(values), counts)

    table = PointsTable(
        line=per_line([line.line_id for line, _ in lines]).astype(np.int64),
        index=samples["idx"].astype(np.int64) if lines else np.zeros(0, np.int64),
        xyz=np.column_stack([samples[c] for c in "xyz"]) if lines else np.zeros((0, 3)),
        normals=np.concatenate([line.normals[s["idx"]] for line, s in lines])
        if with_normals else None,
        seq=samples["seq"].astype(np.int64) if lines else np.zeros(0, np.int64),
        tooth=per_line([line.tooth for line, _ in lines]).astype(np.int64),
        flank=per_line([line.flank for line, _ in lines]).astype(object))
    return write_points_csv(path, table)


def import_csv(store: RunStore, path: str | Path, probe_radius: float, operator: str = "",
               part: dict[str, Any] | None = None) -> str:
    """Store a CSV of probe centres as a new, complete run; returns its run id."""
    table = read_points_table(path)
    lines = _lines(table)
    run_id = new_run_id()
    now = time.time()
    identity = {"model": "imported CSV", "firmware": "", "protocol_version": "",
                "serial_number": Path(path).name, "probe_radius": probe_radius}
    with store.deferred():
        store("start", {"run_id": run_id, "time": now, "plan": None, "design_hash": "",
                        "instrument": identity, "operator": operator, "part": part or {},
                        "probe_radius": probe_radius})
        store.declare_lines(run_id, [line for line, _ in lines])
        for line, rows in lines:
            key = {"run_id": run_id, "line_id": line.line_id, "attempt": 1}
            store("line_start", {**key, "tooth": line.tooth, "flank": line.flank,
                                 "n_targets": line.n_targets, "time": now})
            store("samples", {**key, "seq": table.seq[rows] if table.seq is not None else
                              np.arange(len(rows), dtype=np.int64),
                              "index": table.index[rows].astype(np.int32),
                              "xyz": table.xyz[rows]})
            store("line_end", {**key, "n_samples": len(rows), "time": now})
        store("stop", {"run_id": run_id, "exit_status": "success",
                       "reason": f"imported from {Path(path).name}", "time": now,
                       "n_lines": len(lines), "n_samples": len(table)})
    return run_id


def _lines(table: PointsTable) -> list[tuple[StoredLine, np.ndarray]]:
    """The lines of the table with their rows, each (tooth, flank) group validated as a scan
    (lines toe to heel, points root to tip, no duplicates)."""
    n = len(table)
    tooth = table.tooth if table.tooth is not None else np.zeros(n, np.int64)
    flank = table.flank if table.flank is not None else np.full(n, "", dtype=object)
    starts = np.flatnonzero(np.r_[True, table.line[1:] != table.line[:-1]])
    bounds = np.r_[starts, n]
    groups: dict[tuple[int, str], list[int]] = {}
    for k in range(len(starts)):
        groups.setdefault((int(tooth[starts[k]]), str(flank[starts[k]])), []).append(k)
    lines = []
    for (tooth_k, flank_k), ks in groups.items():
        rows = np.concatenate([np.arange(bounds[k], bounds[k + 1]) for k in ks])
        scan_of_table(_subset(table, rows), min_lines=1)
        for k in ks:
            r = np.arange(bounds[k], bounds[k + 1])
            n_targets = int(table.index[r].max()) + 1  # targets 0..max; unmeasured ones too
            normals = None
            if table.normals is not None:
                normals = np.zeros((n_targets, 3))
                normals[table.index[r]] = table.normals[r]
            lines.append((StoredLine(int(table.line[r[0]]), tooth_k, flank_k, n_targets,
                                     normals), r))
    lines.sort(key=lambda item: item[1][0])
    return lines


def _subset(table: PointsTable, rows: np.ndarray) -> PointsTable:
    def pick(a: np.ndarray | None) -> np.ndarray | None:
        return None if a is None else a[rows]

    return PointsTable(table.line[rows], table.index[rows], table.xyz[rows],
                       pick(table.normals), pick(table.seq), pick(table.tooth),
                       pick(table.flank), pick(table.rows), table.source)
