"""Live reconstruction: the model of a scan updated line by line as its samples arrive.

:class:`LiveModel` takes a run's lines as arrays: after every finished line it updates the
mesh and (from four lines on) the segmentation of the lines measured so far; at the end it
builds the final model with :func:`~toothscan.reconstruct.pipeline.reconstruct`. The
application shell feeds it from the acquisition document stream (live during a scan, and by
replaying a stored run offline), so live and offline give the same model. Only the samples
of the latest attempt of each line are used. mm inside.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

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


@dataclass(frozen=True)
class PlannedLine:
    """A line of the plan: id, tooth and flank side (None where unknown), and the nominal unit
    normals of its targets (m, 3) or None."""

    line_id: int
    tooth: int | None = None
    flank: str | None = None
    normals: np.ndarray | None = None


@dataclass
class _Line:
    attempt: int
    index: list[np.ndarray] = field(default_factory=list)
    xyz: list[np.ndarray] = field(default_factory=list)
    done: bool = False


class LiveModel:
    """Feed it a run's lines; read ``mesh``, ``segmentation`` and ``result``.

    ``flank`` is the nominal flank (optional); ``validation`` line ids are kept out of the
    model and used for the error table; ``on_update(self)`` is called after each update.
    A plan may hold several teeth and flank sides: the model is built from the lines of
    ``tooth`` and ``side`` (default: those of the first line scanned). ``updates=False``
    skips the updates after each line and builds only the final model, which does not depend
    on them (an offline replay, where nobody watches them).
    """

    def __init__(self, flank: Flank | None = None, opts: Options | None = None,
                 validation: Iterable[int] = (),
                 on_update: Callable[[LiveModel], None] | None = None,
                 tooth: int | None = None, side: str | None = None,
                 updates: bool = True) -> None:
        self.flank = flank
        self.updates = updates
        self.tooth, self.side = tooth, side
        self.group: dict[int, tuple[int | None, str | None]] = {}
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

    def begin(self, probe_radius: float, lines: Iterable[PlannedLine] = ()) -> None:
        """A run starts: the ball radius (mm) and the plan's lines in plan order."""
        self.probe_radius = float(probe_radius)
        for line in lines:
            self.group[line.line_id] = (line.tooth, line.flank)
            self.order.append(line.line_id)
            if line.normals is not None:
                self.normals[line.line_id] = np.asarray(line.normals, float)

    def start_line(self, lid: int, attempt: int) -> None:
        """An attempt of line ``lid`` starts (it replaces earlier attempts)."""
        tooth, side = self.group.get(lid, (None, None))
        if self.tooth is None:
            self.tooth = tooth
        if self.side is None:
            self.side = side
        if (tooth, side) != (self.tooth, self.side):
            return
        self.lines[lid] = _Line(attempt)
        if lid not in self.order:
            self.order.append(lid)

    def add_samples(self, lid: int, attempt: int, index: np.ndarray, xyz: np.ndarray) -> None:
        """Samples of an attempt: target indices (k,) and probe centres (k, 3) mm."""
        line = self.lines.get(lid)
        if line is None or attempt != line.attempt:
            return
        line.index.append(np.asarray(index, dtype=np.int64).reshape(-1))
        line.xyz.append(np.asarray(xyz, dtype=float).reshape(-1, 3))

    def end_line(self, lid: int, attempt: int) -> None:
        """The attempt is complete: update the mesh and segmentation."""
        line = self.lines.get(lid)
        if line is None or attempt != line.attempt:
            return
        line.done = True
        if self.updates:
            self._update()

    def finish(self, exit_status: str | None) -> None:
        """The run ended: build the final model (``result``) from the finished lines."""
        self.exit_status = exit_status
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
            normals = np.asarray(self.flank.project(build.centres).normal, float)
        self.mesh = compensate(build, self._radius(), normals, self.flank, self.opts.flip)
        if self.flank is not None:
            dev = against_nominal(self.mesh.points, self.flank)
        else:
            uv = parameters(build, self.mesh.points)
            dev = against_best_fit(self.mesh.points, uv, self.mesh.normals)
        sigma = max(noise_sigma(dev.d, build.offsets), 1e-5)
        self.segmentation = segment_surface(self.mesh, dev, self.opts, sigma, scan=build)
        if self.on_update:
            self.on_update(self)

