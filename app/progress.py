"""A progress display subscriber (rich): lines and samples done, sample rate, time left."""

from __future__ import annotations

from typing import Any

from rich.console import Console
from rich.progress import (
    BarColumn,
    Progress,
    TaskID,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)


class ProgressDisplay:
    """Shows a run's progress on stderr while it is a terminal; silent otherwise.

    Samples count those of the committed lines and of the attempt in flight."""

    def __init__(self, console: Console | None = None, done_lines: int = 0) -> None:
        self.console = console or Console(stderr=True)
        self.done_lines = done_lines
        self._progress: Progress | None = None
        self._task: TaskID | None = None
        self._lines = 0
        self._n_lines = 0
        self._in_line = 0

    def __call__(self, name: str, doc: dict[str, Any]) -> None:
        if name == "start":
            self._begin(doc)
        elif self._progress is None or self._task is None:
            return
        elif name == "samples":
            self._in_line += len(doc["seq"])
            self._progress.advance(self._task, len(doc["seq"]))
        elif name == "line_end":
            self._lines += 1
            self._in_line = 0
            self._update()
        elif name == "line_start":
            self._progress.advance(self._task, -self._in_line)  # a re-scan starts over
            self._in_line = 0
        elif name == "stop":
            self._progress.stop()
            self._progress = None

    def _begin(self, doc: dict[str, Any]) -> None:
        lines = (doc["plan"] or {}).get("lines", [])
        self._n_lines = len(lines)
        self._lines = self.done_lines
        total = sum(len(line["targets"]) for line in lines[self.done_lines:])
        self._progress = Progress(
            TextColumn("[bold]{task.description}"), BarColumn(),
            TextColumn("lines {task.fields[lines]}"),
            TextColumn("samples {task.completed:.0f}/{task.total:.0f}"),
            TextColumn("{task.fields[rate]}"), TimeElapsedColumn(), TextColumn("left"),
            TimeRemainingColumn(), console=self.console, disable=not self.console.is_terminal,
            refresh_per_second=4,
        )
        self._task = self._progress.add_task(doc["run_id"], total=total, lines="", rate="")
        self._update()
        self._progress.start()

    def _update(self) -> None:
        assert self._progress is not None and self._task is not None
        speed = self._progress.tasks[0].speed
        self._progress.update(self._task, lines=f"{self._lines}/{self._n_lines}",
                              rate=f"{speed:,.0f} samples/s" if speed else "")
