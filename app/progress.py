"""Progress subscribers of a scan: a bar (rich) for a terminal, and plain lines (one per
committed line: line, samples, rate, time left) for a log, a cron job or CI."""

from __future__ import annotations

import time
from typing import Any, TextIO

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
        self._progress = Progress(  # about 60 columns besides the bar: fits 80 with a bar of 20
            TextColumn("[bold]scan"), BarColumn(bar_width=None),
            TextColumn("lines {task.fields[lines]}"),
            TextColumn("samples {task.completed:.0f}/{task.total:.0f}"),
            TextColumn("{task.fields[rate]}"), TimeElapsedColumn(), TextColumn("left"),
            TimeRemainingColumn(), console=self.console, disable=not self.console.is_terminal,
            refresh_per_second=4, expand=False,
        )
        self._task = self._progress.add_task(doc["run_id"], total=total, lines="", rate="")
        self._update()
        self._progress.start()

    def _update(self) -> None:
        assert self._progress is not None and self._task is not None
        speed = self._progress.tasks[0].speed
        self._progress.update(self._task, lines=f"{self._lines}/{self._n_lines}",
                              rate=f"{speed:,.0f}/s" if speed else "")


class PlainProgress:
    """One line per committed line on ``stream``: ``line 3/17: 31 samples (93/527), 1,204
    samples/s, 0:00:05 left``; with ``verbose`` also each fault and re-scan. Lines already
    committed before a resume count as done."""

    def __init__(self, stream: TextIO, done_lines: int = 0, verbose: bool = False) -> None:
        self.stream = stream
        self.done_lines = done_lines
        self.verbose = verbose
        self._n_lines = self._lines = self._total = self._done = self._in_line = 0
        self._t0 = 0.0

    def __call__(self, name: str, doc: dict[str, Any]) -> None:
        if name == "start":
            lines = (doc["plan"] or {}).get("lines", [])
            self._n_lines, self._lines = len(lines), self.done_lines
            self._total = sum(len(line["targets"]) for line in lines[self.done_lines:])
            self._t0 = time.monotonic()
        elif name == "samples":
            self._in_line += len(doc["seq"])
        elif name == "line_start":
            if self.verbose and int(doc.get("attempt", 1)) > 1:
                self._write(f"line {doc['line_id']}: attempt {doc['attempt']}")
            self._in_line = 0
        elif name == "line_end":
            self._lines += 1
            self._done += int(doc["n_samples"])
            self._in_line = 0
            self._write(self.text(int(doc["line_id"]), int(doc["n_samples"])))
        elif name == "fault" and self.verbose:
            self._write(f"fault on line {doc.get('line_id')}: {doc['kind']}: {doc['detail']} "
                        f"({doc['action']})")

    def text(self, line_id: int, n_samples: int) -> str:
        elapsed = max(time.monotonic() - self._t0, 1e-9)
        rate = self._done / elapsed
        left = (self._total - self._done) / rate if rate > 0 else 0.0
        return (f"line {self._lines}/{self._n_lines} (id {line_id}): {n_samples} samples "
                f"({self._done}/{self._total}), {rate:,.0f} samples/s, "
                f"{_clock(max(left, 0.0))} left")

    def _write(self, text: str) -> None:
        try:
            self.stream.write(text + "\n")
            self.stream.flush()
        except (OSError, ValueError):  # the log is gone (a closed pipe): the store has it all
            pass


def _clock(seconds: float) -> str:
    whole = int(round(seconds))
    return f"{whole // 3600}:{whole // 60 % 60:02d}:{whole % 60:02d}"
