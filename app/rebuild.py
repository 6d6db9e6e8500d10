"""Rebuild a stored run's digital real tooth surface: replay its documents through the same
live consumer that ran during the scan (``reconstruct.live``), offline.

Shared by ``toothscan reprocess``, ``toothscan report`` and the demo.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from toothscan.acquisition.store import RunStore
from toothscan.examples import designs
from toothscan.geometry.design import Design, load_design
from toothscan.geometry.errors import BadInput
from toothscan.geometry.flank import NominalFlank, nominal_flank

if TYPE_CHECKING:
    from toothscan.reconstruct.pipeline import Result


@dataclass
class Rebuilt:
    """A stored run rebuilt: the reconstruction result and what it was built from."""

    run_id: str
    info: dict[str, Any]
    tooth: int
    flank: str
    design: Design | None
    result: Result
    validation: set[int]


def find_design(design_hash: str) -> Design | None:
    """The shipped example design with this hash, if any (runs of the demo and of sim://)."""
    for path in designs():
        design = load_design(str(path))
        if design.hash == design_hash:
            return design
    return None


def run_design(info: dict[str, Any], design_path: str | Path | None) -> Design | None:
    """The run's design: the given file (which must be the run's) or a matching example."""
    if design_path is None:
        return find_design(info["design_hash"]) if info["design_hash"] else None
    design = load_design(design_path)
    if info["design_hash"] and design.hash != info["design_hash"]:
        raise BadInput(f"{design_path}: design {design.hash[:12]} is not the run's design "
                       f"{info['design_hash'][:12]}")
    return design


def validation_lines(info: dict[str, Any]) -> set[int]:
    """Line ids the plan marks as validation lines (measured, never used to build)."""
    plan = info.get("plan") or {}
    return {int(line["id"]) for line in plan.get("lines", []) if line.get("role") == "validation"}


def rebuild(store: RunStore, run: str, design_path: str | Path | None = None,
            tooth: int | None = None, flank: str | None = None,
            design: Design | None = None) -> Rebuilt:
    """Reconstruct one (tooth, flank) of a stored run exactly as the live consumer did."""
    from toothscan.live import reconstruct_documents

    run_id = store.resolve(run)
    info = store.run(run_id)
    combos = sorted({(li["tooth"], li["flank"]) for li in info["lines"]
                     if li["committed"] is not None
                     and tooth in (None, li["tooth"]) and flank in (None, li["flank"])})
    if len(combos) != 1:
        raise BadInput(f"run {run_id}: {'no' if not combos else 'several'} committed "
                       f"(tooth, flank) to rebuild {combos or ''}: choose one with --tooth "
                       "and --flank")
    (tooth, flank), = combos
    design = design or run_design(info, design_path)
    nominal: NominalFlank | None = None
    if design is not None:
        member = (info["plan"] or {}).get("member", "gear")
        nominal = nominal_flank(design, member=member, side=flank)
    keep = {li["line_id"] for li in info["lines"] if (li["tooth"], li["flank"]) == (tooth, flank)}
    stops = sum(session["exit_status"] is not None for session in info["sessions"])
    validation = validation_lines(info) & keep
    result = reconstruct_documents(_one_session(store.replay(run_id), keep, stops), nominal,
                                   validation=validation)
    return Rebuilt(run_id, info, tooth, flank, design, result, validation)


def _one_session(docs: Iterator[tuple[str, dict[str, Any]]], keep: set[int],
                 n_stops: int) -> Iterator[tuple[str, dict[str, Any]]]:
    """The documents of a run as one session (the first ``start``, the last ``stop``: a
    resumed run is rebuilt once, from all its lines) with the line documents of ``keep``."""
    starts = stops = 0
    for name, doc in docs:
        starts += name == "start"
        stops += name == "stop"
        if ((name == "start" and starts > 1) or (name == "stop" and stops < n_stops)
                or (name in ("line_start", "samples", "line_end") and doc["line_id"] not in keep)):
            continue
        yield name, doc
