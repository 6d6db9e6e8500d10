"""The run store (docs/run-store.md): one SQLite file, many runs.

- :mod:`~toothscan.acquisition.store.schema`: the database, its schema and identification;
- :mod:`~toothscan.acquisition.store.writer`: the subscriber that records the stream;
- :mod:`~toothscan.acquisition.store.reader`: summaries, one run, committed lines, replay.

:class:`RunStore` joins them on one connection: read it like a :class:`StoreReader`, call it
as a subscriber ``store(name, doc)``.
"""

from __future__ import annotations

from contextlib import AbstractContextManager
from pathlib import Path
from typing import Any

from toothscan.acquisition.store.reader import StoreReader
from toothscan.acquisition.store.schema import LOCK_TIMEOUT_S, Database
from toothscan.acquisition.store.writer import StoredLine, StoreWriter
from toothscan.geometry.errors import BadInput

__all__ = ["RunStore", "StoreReader", "StoreWriter", "StoredLine"]


class RunStore(StoreReader):
    """A toothscan run store in one SQLite file; ``create=False`` requires it to exist.

    ``synchronous`` 'NORMAL' (default: a crash of the process loses at most the line in
    flight) or 'FULL' (also survives a power loss, at one fsync per line).
    """

    def __init__(self, path: str | Path, create: bool = True,
                 synchronous: str = "NORMAL", lock_timeout: float = LOCK_TIMEOUT_S) -> None:
        super().__init__(Database(path, create, synchronous, lock_timeout))
        self.writer = StoreWriter(self.db)

    def __call__(self, name: str, doc: dict[str, Any]) -> None:
        self.writer(name, doc)

    def deferred(self) -> AbstractContextManager[None]:
        """Write everything inside one transaction (for import): all or nothing."""
        return self.writer.deferred()

    def declare_lines(self, run_id: str, lines: list[StoredLine]) -> None:
        """Record the lines of a run that has no plan (an imported CSV)."""
        self.writer.declare_lines(run_id, lines)

    def check_writable(self) -> None:
        """BadInput unless the store can be written now (see :meth:`Database.check_writable`)."""
        self.db.check_writable()

    def close(self, quiet: bool = False) -> None:
        """Commit what was received (an attempt in flight becomes 'interrupted') and close;
        ``quiet``: a store that cannot be written is closed without raising."""
        try:
            self.writer.close()
        except BadInput:
            if not quiet:
                raise
        finally:
            self.db.close()

    def __enter__(self) -> RunStore:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        self.close(quiet=exc_type is not None)
