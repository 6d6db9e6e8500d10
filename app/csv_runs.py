"""Stored runs to and from the points CSV of docs/csv-format.md.

Export writes what a reconstruction of the run needs: ``#`` lines with the run id, the
design's name and hash, the member, the ball radius and the unit, then the committed attempt
of each line, lines in plan order (toe to heel), points by target index (root to tip), with
the nominal normals when the run knows them and the columns ``seq,tooth,flank,role``. Import
reads the same file with the same reader and rules as ``toothscan reconstruct``
(:mod:`toothscan.reconstruct.points_csv`, :meth:`Scan.validate` per tooth and flank) and
stores it as a new, complete run with that design hash, member and line roles, so the run
rebuilds exactly as the one it was exported from.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from toothscan.acquisition.documents import new_run_id
from toothscan.acquisition.store import RunStore, StoredLine
from toothscan.geometry.errors import BadInput
from toothscan.rebuild import find_design, run_member
from toothscan.reconstruct.points_csv import (
    FORMAT,
    PointsHeader,
    PointsTable,
    read_points_table,
    write_points_csv,
)
from toothscan.reconstruct.scan import scan_of_table


def export_csv(store: RunStore, run_id: str, path: str | Path, tooth: int | None = None,
               flank: str | None = None, design_name: str | None = None) -> int:
    """Write the committed samples of a run (optionally one tooth, one flank); returns the
    number of rows. ``design_name``: the name of the run's design (default: the shipped
    example with its hash, if any)."""
    info = store.run(run_id)
    if design_name is None and info["design_hash"]:
        design = find_design(info["design_hash"])
        design_name = design.name if design is not None else ""
    header = PointsHeader(FORMAT, run_id, design_name or "", info["design_hash"],
                          run_member(info), info["probe_radius"], "mm")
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
        flank=per_line([line.flank for line, _ in lines]).astype(object),
        role=per_line([line.role for line, _ in lines]).astype(object), header=header)
    return write_points_csv(path, table)


def file_probe_radius(table: PointsTable, given: float | None, option: str = "--probe-radius"
                      ) -> float:
    """The ball radius, mm: the file's ``# probe_radius`` and/or the option (they must agree);
    BadInput without either."""
    from_file = table.header.probe_radius
    if given is not None and from_file is not None and abs(given - from_file) > 1e-12:
        raise BadInput(f"{table.source}: {option} {given:g} mm is not the file's probe "
                       f"radius {from_file:g} mm (# probe_radius)")
    radius = given if given is not None else from_file
    if radius is None:
        raise BadInput(f"{table.source}: no # probe_radius line: give {option} (mm)")
    return radius


def import_csv(store: RunStore, path: str | Path, probe_radius: float | None = None,
               operator: str = "", part: dict[str, Any] | None = None) -> str:
    """Store a CSV of probe centres as a new, complete run; returns its run id. The ball
    radius is the file's (``# probe_radius``) unless given (they must agree)."""
    table = read_points_table(path)
    probe_radius = file_probe_radius(table, probe_radius)
    lines = _lines(table)
    run_id = new_run_id()
    now = time.time()
    head = table.header
    identity = {"model": "imported CSV", "firmware": "", "protocol_version": "",
                "serial_number": Path(path).name, "probe_radius": probe_radius}
    source = f" (exported from run {head.run_id})" if head.run_id else ""
    with store.deferred():
        store("start", {"run_id": run_id, "time": now, "plan": None,
                        "design_hash": head.design_hash, "member": head.member,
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
                       "reason": f"imported from {Path(path).name}{source}", "time": now,
                       "n_lines": len(lines), "n_samples": len(table)})
    return run_id


def _lines(table: PointsTable) -> list[tuple[StoredLine, np.ndarray]]:
    """The lines of the table with their rows, each (tooth, flank) group validated as a scan
    (lines toe to heel, points root to tip, no duplicates)."""
    n = len(table)
    tooth, flank, role = table.teeth(), table.flanks(), table.roles()
    starts = np.flatnonzero(np.r_[True, table.line[1:] != table.line[:-1]])
    bounds = np.r_[starts, n]
    groups: dict[tuple[int, str], list[int]] = {}
    for k in range(len(starts)):
        groups.setdefault((int(tooth[starts[k]]), str(flank[starts[k]])), []).append(k)
    lines = []
    for (tooth_k, flank_k), ks in groups.items():
        for want in ("measure", "validation"):  # each a scan in its own right
            rows = np.concatenate([np.arange(bounds[k], bounds[k + 1]) for k in ks])
            rows = rows[role[rows] == want]
            if len(rows):
                scan_of_table(table.subset(rows), min_lines=1)
        for k in ks:
            r = np.arange(bounds[k], bounds[k + 1])
            roles = set(role[r].tolist())
            if len(roles) > 1:
                row = table.rows[r[0]] if table.rows is not None else r[0]
                raise BadInput(f"{table.source}:{row}:1: line {table.line[r[0]]} has rows of "
                               "both roles (measure and validation)")
            n_targets = int(table.index[r].max()) + 1  # targets 0..max; unmeasured ones too
            normals = None
            if table.normals is not None:
                normals = np.zeros((n_targets, 3))
                normals[table.index[r]] = table.normals[r]
            lines.append((StoredLine(int(table.line[r[0]]), tooth_k, flank_k, n_targets,
                                     normals, roles.pop()), r))
    lines.sort(key=lambda item: item[1][0])
    return lines
