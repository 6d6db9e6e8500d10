"""The document stream of a run: names, subscribers, and conversion to and from JSON.

A document is ``(name, doc)`` with ``doc`` a dict (see ``docs/interfaces.md``). In process,
``samples`` documents carry numpy arrays; :func:`to_json` turns them into lists (floats
round-trip exactly through ``repr``). :class:`DocumentRouter` is the base of every consumer
that handles documents by name (the run store's writer, live reconstruction).
"""

from __future__ import annotations

import json
import secrets
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import numpy as np

Subscriber = Callable[[str, dict[str, Any]], None]

EXIT_STATUSES = ("success", "abort", "fail")


RUN_ID_RANDOM_BYTES = 6
"""Random bytes after the time in a run id: 48 bits, so that the runs a plant's instruments
start in the same second never share an id (for 10,000 runs a day the chance of one clash
in a year is about 1e-9; the store's unique key refuses one anyway). Ids of toothscan before
the plant store had 2 bytes (4 hex digits) and stay valid."""


def new_run_id(now: float | None = None) -> str:
    """A sortable, unique run id: UTC time of the start plus 12 random hex digits
    (``YYYYMMDDTHHMMSS-xxxxxxxxxxxx``)."""
    stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime(time.time() if now is None else now))
    return f"{stamp}-{secrets.token_hex(RUN_ID_RANDOM_BYTES)}"


def to_jsonable(doc: dict[str, Any]) -> dict[str, Any]:
    """A copy of ``doc`` with numpy arrays and scalars turned into plain lists and numbers."""
    return {key: _plain(value) for key, value in doc.items()}


def _plain(value: Any) -> Any:
    import numpy as np

    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


def to_json(name: str, doc: dict[str, Any]) -> str:
    """One JSONL line (without newline): ``{"name": ..., "doc": {...}}``."""
    return json.dumps({"name": name, "doc": to_jsonable(doc)}, separators=(",", ":"))


def samples_arrays(doc: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The ``seq`` (int64), ``index`` (int32) and ``xyz`` ((k, 3)) arrays of a samples doc."""
    import numpy as np

    seq = np.asarray(doc["seq"], dtype=np.int64).reshape(-1)
    index = np.asarray(doc["index"], dtype=np.int32).reshape(-1)
    xyz = np.asarray(doc["xyz"], dtype=float).reshape(-1, 3)
    return seq, index, xyz


REQUIRED: dict[str, tuple[str, ...]] = {
    "start": ("run_id", "time", "plan", "design_hash", "instrument", "operator", "part",
              "probe_radius"),
    "line_start": ("run_id", "line_id", "tooth", "flank", "n_targets", "attempt", "time"),
    "samples": ("run_id", "line_id", "attempt", "seq", "index", "xyz"),
    "line_end": ("run_id", "line_id", "attempt", "n_samples", "time"),
    "fault": ("run_id", "line_id", "kind", "command", "detail", "action", "time"),
    "stop": ("run_id", "exit_status", "reason", "time", "n_lines", "n_samples"),
}


class DocumentRouter:
    """A subscriber that calls ``self.on_<name>(doc)`` for each ``(name, doc)`` it receives.

    The handlers here do nothing, so a subclass defines only those it needs; a name that is
    not a document of the stream raises ValueError.
    """

    def __call__(self, name: str, doc: dict[str, Any]) -> None:
        if name not in REQUIRED:
            raise ValueError(f"unknown document name {name!r}")
        getattr(self, f"on_{name}")(doc)

    def on_start(self, doc: dict[str, Any]) -> None:
        """The run (or a resumed session of it) starts."""

    def on_line_start(self, doc: dict[str, Any]) -> None:
        """An attempt of a line starts."""

    def on_samples(self, doc: dict[str, Any]) -> None:
        """A batch of samples of the attempt in flight."""

    def on_line_end(self, doc: dict[str, Any]) -> None:
        """The attempt in flight is complete: the checkpoint."""

    def on_fault(self, doc: dict[str, Any]) -> None:
        """A fault and what was done about it."""

    def on_stop(self, doc: dict[str, Any]) -> None:
        """The session ends with its exit status."""
