"""JSONL interchange: one document per line, ``{"name": ..., "doc": {...}}`` (docs/run-store.md)."""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO, Any

from toothscan.acquisition.checks import check_document
from toothscan.acquisition.documents import samples_arrays, to_json
from toothscan.geometry.errors import BadInput
from toothscan.geometry.files import MAX_IMPORT_BYTES, atomic_write, check_input, check_output

MAX_JSONL_LINE = 16 * 1024 * 1024
"""Characters of one JSONL line at most (a samples document of 65536 samples is ~6 MB)."""


class JsonlWriter:
    """A subscriber writing every document of a live run as one JSON line, flushed at each
    checkpoint. ``append`` adds to an existing file (a resumed run continues its JSONL).

    The file always ends at a checkpoint: if a write fails (disk full), the file is cut back
    to the end of the last flushed document and BadInput names the file, so what is there
    reads back whole.
    """

    def __init__(self, path: str | Path, append: bool = False) -> None:
        self.path = check_output(path, "JSONL file")
        try:
            self._file: IO[str] = self.path.open("a" if append else "w", encoding="utf-8")
        except OSError as exc:
            raise BadInput(f"{self.path}: cannot write the JSONL file ({exc.strerror})") from None
        self._good = self._file.tell()

    def __call__(self, name: str, doc: dict[str, Any]) -> None:
        try:
            self._file.write(to_json(name, doc) + "\n")
            if name in ("start", "line_end", "fault", "stop"):
                self._file.flush()
                self._good = self._file.tell()
        except OSError as exc:
            self._cut_back()
            raise BadInput(f"{self.path}: cannot write the JSONL file ({exc.strerror}); it "
                           "ends at the last checkpoint") from None

    def _cut_back(self) -> None:
        """Drop what was written after the last flushed document."""
        try:
            self._file.close()
        except OSError:
            pass
        try:
            os.truncate(self.path, self._good)
        except OSError:
            pass

    def close(self) -> None:
        if self._file.closed:
            return
        try:
            self._file.close()
        except OSError as exc:
            self._cut_back()
            raise BadInput(f"{self.path}: cannot write the JSONL file ({exc.strerror}); it "
                           "ends at the last checkpoint") from None

    def __enter__(self) -> JsonlWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def write_jsonl(path: str | Path, docs: Iterable[tuple[str, dict[str, Any]]]) -> int:
    """Write documents to a JSONL file atomically (complete or not at all); returns how many."""
    n = 0
    with atomic_write(path, "JSONL file") as fh:
        for name, doc in docs:
            fh.write(to_json(name, doc) + "\n")
            n += 1
    return n


def read_jsonl(path: str | Path) -> Iterator[tuple[int, str, dict[str, Any]]]:
    """Yield ``(line number, name, doc)`` for each document; BadInput names file:line."""
    path = check_input(path, "JSONL file", MAX_IMPORT_BYTES)
    try:
        with path.open(encoding="utf-8-sig") as f:
            lineno = 0
            while text := f.readline(MAX_JSONL_LINE + 1):
                lineno += 1
                if len(text) > MAX_JSONL_LINE:
                    raise BadInput(f"{path}:{lineno}: line longer than {MAX_JSONL_LINE} "
                                   "characters")
                if not text.strip():
                    continue
                yield lineno, *parse_line(text, f"{path}:{lineno}")
    except OSError as exc:
        raise BadInput(f"{path}: cannot read ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise BadInput(f"{path}: not a UTF-8 text file") from None


def parse_line(text: str, where: str) -> tuple[str, dict[str, Any]]:
    """One JSONL line as a checked ``(name, doc)`` with numpy sample arrays."""
    try:
        record = json.loads(text)
    except json.JSONDecodeError as exc:
        raise BadInput(f"{where}: not JSON ({exc.msg} at column {exc.colno})") from None
    except RecursionError:
        raise BadInput(f"{where}: JSON nested too deeply") from None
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
