"""JSONL interchange: one document per line, ``{"name": ..., "doc": {...}}`` (docs/run-store.md)."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

from toothscan.acquisition.checks import check_document
from toothscan.acquisition.documents import samples_arrays, to_json
from toothscan.geometry.errors import BadInput


class JsonlWriter:
    """A subscriber writing every document as one JSON line; flushed at each checkpoint.
    ``append`` adds to an existing file (a resumed run continues its JSONL)."""

    def __init__(self, path: str | Path, append: bool = False) -> None:
        self.path = Path(path)
        self._file: IO[str] = self.path.open("a" if append else "w", encoding="utf-8")

    def __call__(self, name: str, doc: dict[str, Any]) -> None:
        self._file.write(to_json(name, doc) + "\n")
        if name in ("start", "line_end", "fault", "stop"):
            self._file.flush()

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> JsonlWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_jsonl(path: str | Path) -> Iterator[tuple[int, str, dict[str, Any]]]:
    """Yield ``(line number, name, doc)`` for each document; BadInput names file:line."""
    path = Path(path)
    try:
        with path.open(encoding="utf-8") as f:
            for lineno, text in enumerate(f, 1):
                if not text.strip():
                    continue
                yield lineno, *parse_line(text, f"{path}:{lineno}")
    except FileNotFoundError:
        raise BadInput(f"{path}: no such file") from None
    except UnicodeDecodeError:
        raise BadInput(f"{path}: not a UTF-8 text file") from None


def parse_line(text: str, where: str) -> tuple[str, dict[str, Any]]:
    """One JSONL line as a checked ``(name, doc)`` with numpy sample arrays."""
    try:
        record = json.loads(text)
    except json.JSONDecodeError as exc:
        raise BadInput(f"{where}: not JSON ({exc.msg} at column {exc.colno})") from None
    if not isinstance(record, dict) or set(record) != {"name", "doc"}:
        raise BadInput(f"{where}: expected an object with keys 'name' and 'doc'")
    name, doc = record["name"], record["doc"]
    try:
        check_document(name, doc)
    except ValueError as exc:
        raise BadInput(f"{where}: {exc}") from None
    if name == "samples":
        doc["seq"], doc["index"], doc["xyz"] = samples_arrays(doc)
    return name, doc
