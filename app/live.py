"""Live reconstruction on the document stream, and the same path offline for a stored run.

:class:`LiveReconstruction` is a subscriber of a run (``live(name, doc)``) that feeds the
run's lines to :class:`~toothscan.reconstruct.live.LiveModel`; :func:`reconstruct_documents`
replays recorded documents through it, so live and offline give the same model.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np

from toothscan.acquisition.documents import DocumentRouter
from toothscan.geometry.errors import BadInput
from toothscan.reconstruct.deviations import Flank
from toothscan.reconstruct.live import LiveModel, PlannedLine
from toothscan.reconstruct.pipeline import Options, Result
from toothscan.reconstruct.scan import MIN_LINES


class LiveReconstruction(LiveModel, DocumentRouter):
    """A :class:`LiveModel` fed by the documents of a run (see docs/interfaces.md)."""

    def on_start(self, doc: dict[str, Any]) -> None:
        self.begin(float(doc["probe_radius"]), planned_lines(doc.get("plan")))

    def on_line_start(self, doc: dict[str, Any]) -> None:
        self.start_line(int(doc["line_id"]), int(doc.get("attempt", 1)))

    def on_samples(self, doc: dict[str, Any]) -> None:
        self.add_samples(int(doc["line_id"]), int(doc.get("attempt", 1)), doc["index"],
                         doc["xyz"])

    def on_line_end(self, doc: dict[str, Any]) -> None:
        self.end_line(int(doc["line_id"]), int(doc.get("attempt", 1)))

    def on_stop(self, doc: dict[str, Any]) -> None:
        self.finish(doc.get("exit_status"))


def planned_lines(plan: dict[str, Any] | None) -> list[PlannedLine]:
    """The lines of a plan dict (docs/plan-format.md) with their targets' nominal normals."""
    lines = []
    for line in (plan or {}).get("lines", []):
        normals = [t["normal"] for t in line.get("targets", [])] or line.get("normals")
        lines.append(PlannedLine(int(line["id"]), line.get("tooth"), line.get("flank"),
                                 np.asarray(normals, float) if normals else None))
    return lines


def reconstruct_documents(docs: Iterable[tuple[str, dict[str, Any]]],
                          flank: Flank | None = None, opts: Options | None = None,
                          validation: Iterable[int] = ()) -> Result:
    """Offline path: replay a stored run's documents through the live consumer (the final
    model only: the updates after each line do not change it)."""
    live = LiveReconstruction(flank, opts, validation, updates=False)
    for name, doc in docs:
        live(name, doc)
    if live.result is None:
        raise BadInput("document stream: no 'stop' document or fewer than "
                       f"{MIN_LINES} finished lines")
    return live.result
