"""Live reconstruction: a consumer of the acquisition document stream (docs/interfaces.md).

After every ``line_end`` it updates the mesh and (from four lines on) the segmentation of the
lines measured so far; at ``stop`` it builds the final model with :func:`reconstruct`.
Offline reprocessing replays the stored documents through the same consumer
(:func:`reconstruct_documents`), so live and offline give the same model. Only the samples of
the latest attempt of each line are used. mm inside.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from toothscan.geometry.errors import BadInput
from toothscan.reconstruct.deviations import Flank, against_best_fit, against_nominal
from toothscan.reconstruct.pipeline import (
    Compensated,
    Options,
    Result,
    compensate,
    parameters,
    reconstruct,
    segment_surface,
)
from toothscan.reconstruct.scan import MIN_LINES, Scan
from toothscan.reconstruct.segment import Segmentation, noise_sigma


@dataclass
class _Line:
    attempt: int
    index: list[np.ndarray] = field(default_factory=list)
    xyz: list[np.ndarray] = field(default_factory=list)
    done: bool = False


class LiveReconstruction:
    """Feed it ``(name, doc)`` pairs; read ``mesh``, ``segmentation`` and ``result``.

    ``flank`` is the nominal flank (optional); ``validation`` line ids are kept out of the
    model and used for the error table; ``on_update(self)`` is called after each update.
    A plan may hold several teeth and flank sides: the model is built from the lines of
    ``tooth`` and ``side`` (default: those of the first line scanned).
    """

    def __init__(self, flank: Flank | None = None, opts: Options | None = None,
                 validation: Iterable[int] = (),
                 on_update: Callable[[LiveReconstruction], None] | None = None,
                 tooth: int | None = None, side: str | None = None) -> None:
        self.flank = flank
        self.tooth, self.side = tooth, side
        self.group: dict[int, tuple[Any, Any]] = {}
        self.opts = opts or Options()
        self.validation = set(validation)
        self.on_update = on_update
        self.lines: dict[int, _Line] = {}
        self.order: list[int] = []
        self.normals: dict[int, np.ndarray] = {}
        self.probe_radius: float | None = None
        self.mesh: Compensated | None = None
        self.segmentation: Segmentation | None = None
        self.result: Result | None = None
        self.exit_status: str | None = None

    def __call__(self, name: str, doc: dict[str, Any]) -> None:
        handler = getattr(self, f"_on_{name}", None)
        if handler is not None:
            handler(doc)

    def _on_start(self, doc: dict[str, Any]) -> None:
        self.probe_radius = float(doc["probe_radius"])
        plan = doc.get("plan") or {}
        for line in plan.get("lines", []):
            lid = int(line["id"])
            self.group[lid] = (line.get("tooth"), line.get("flank"))
            self.order.append(lid)
            normals = [t["normal"] for t in line.get("targets", [])] or line.get("normals")
            if normals:
                self.normals[lid] = np.asarray(normals, float)

    def _on_line_start(self, doc: dict[str, Any]) -> None:
        lid = int(doc["line_id"])
        tooth, side = self.group.get(lid, (None, None))
        if self.tooth is None:
            self.tooth = tooth
        if self.side is None:
            self.side = side
        if (tooth, side) != (self.tooth, self.side):
            return
        self.lines[lid] = _Line(int(doc.get("attempt", 1)))
        if lid not in self.order:
            self.order.append(lid)

    def _on_samples(self, doc: dict[str, Any]) -> None:
        line = self.lines.get(int(doc["line_id"]))
        if line is None or int(doc.get("attempt", line.attempt)) != line.attempt:
            return
        line.index.append(np.asarray(doc["index"], dtype=np.int64).reshape(-1))
        line.xyz.append(np.asarray(doc["xyz"], dtype=float).reshape(-1, 3))

    def _on_line_end(self, doc: dict[str, Any]) -> None:
        line = self.lines.get(int(doc["line_id"]))
        if line is None or int(doc.get("attempt", line.attempt)) != line.attempt:
            return
        line.done = True
        self._update()

    def _on_stop(self, doc: dict[str, Any]) -> None:
        self.exit_status = doc.get("exit_status")
        build = self.scan(validation=False)
        if build is None:
            return
        val = self.scan(validation=True) if self.validation else None
        if val is not None and val.n_lines < 1:
            val = None
        self.result = reconstruct(build, self._radius(), self.flank, val, opts=self.opts)
        if self.on_update:
            self.on_update(self)

    def _radius(self) -> float:
        if self.probe_radius is None:
            raise BadInput("document stream: no 'start' document with the probe radius")
        return self.probe_radius

    def scan(self, validation: bool = False) -> Scan | None:
        """The finished lines (latest attempts) in plan order as a Scan, or None if too few."""
        ids = [lid for lid in self.order if lid in self.lines and self.lines[lid].done
               and (lid in self.validation) == validation]
        if not ids or (not validation and len(ids) < MIN_LINES):
            return None
        cen, line, index, nrm = [], [], [], []
        for lid in ids:
            ln = self.lines[lid]
            idx = np.concatenate(ln.index) if ln.index else np.zeros(0, np.int64)
            order = np.argsort(idx, kind="stable")
            idx = idx[order]
            cen.append(np.concatenate(ln.xyz)[order] if ln.xyz else np.zeros((0, 3)))
            line.append(np.full(len(idx), lid))
            index.append(idx)
            nrm.append(self.normals[lid][idx] if lid in self.normals else None)
        normals = np.concatenate(nrm) if all(n is not None for n in nrm) else None
        return Scan.from_arrays(np.concatenate(cen), np.concatenate(line),
                                np.concatenate(index), normals, source="run",
                                min_lines=1 if validation else MIN_LINES)

    def _update(self) -> None:
        build = self.scan(validation=False)
        if build is None:
            return
        normals = build.normals
        if normals is None and self.flank is not None:
            normals = np.asarray(self.flank.project(build.centres)[1], float)
        self.mesh = compensate(build, self._radius(), normals, self.flank, self.opts.flip)
        if self.flank is not None:
            dev = against_nominal(self.mesh.points, self.flank)
        else:
            uv = parameters(build, self.mesh.points)
            dev = against_best_fit(self.mesh.points, uv, self.mesh.normals)
        sigma = max(noise_sigma(dev.d, build.offsets), 1e-5)
        self.segmentation = segment_surface(self.mesh, dev, self.opts, sigma)
        if self.on_update:
            self.on_update(self)


def reconstruct_documents(docs: Iterable[tuple[str, dict[str, Any]]],
                          flank: Flank | None = None, opts: Options | None = None,
                          validation: Iterable[int] = ()) -> Result:
    """Offline path: replay a stored run's documents through the live consumer."""
    live = LiveReconstruction(flank, opts, validation)
    for name, doc in docs:
        live(name, doc)
    if live.result is None:
        raise BadInput("document stream: no 'stop' document or fewer than "
                       f"{MIN_LINES} finished lines")
    return live.result
