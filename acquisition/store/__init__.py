"""The run store (docs/run-store.md): many runs in one SQLite file, or in a PostgreSQL
database for a plant (docs/plant.md); the same schema and the same logic on both.

- :mod:`~toothscan.acquisition.store.schema`: the schema, its versions, the backend seam;
- :mod:`~toothscan.acquisition.store.sqlite`, :mod:`~toothscan.acquisition.store.postgres`:
  the backends;
- :mod:`~toothscan.acquisition.store.writer`: the subscriber that records the stream;
- :mod:`~toothscan.acquisition.store.reader`: summaries, one run, committed lines, replay;
- :mod:`~toothscan.acquisition.store.copy`: runs copied from one store into another (sync);
- :mod:`~toothscan.acquisition.store.results`: results of reprocessing kept with the runs.

:class:`RunStore` joins them on one connection: read it like a :class:`StoreReader`, call it
as a subscriber ``store(name, doc)``.
"""

from __future__ import annotations

import re
from contextlib import AbstractContextManager
from pathlib import Path
from typing import Any

from toothscan.acquisition.store.reader import StoreReader
from toothscan.acquisition.store.schema import LOCK_TIMEOUT_S, Database
from toothscan.acquisition.store.writer import StoredLine, StoreWriter
from toothscan.geometry.errors import BadInput

__all__ = ["RunStore", "StoreReader", "StoreWriter", "StoredLine", "is_url", "open_database"]

_SCHEME = re.compile(r"^([A-Za-z][A-Za-z0-9+.-]*)://")
POSTGRES_SCHEMES = ("postgresql", "postgres")


def is_url(target: str | Path) -> bool:
    """Whether ``target`` names a database server (``SCHEME://...``) rather than a file."""
    return isinstance(target, str) and _SCHEME.match(target) is not None


def open_database(target: str | Path, create: bool = True, synchronous: str = "NORMAL",
                  lock_timeout: float = LOCK_TIMEOUT_S, check_schema: bool = True) -> Database:
    """The store's database: ``postgresql://USER@HOST:PORT/DBNAME`` (psycopg, imported only
    here) or a SQLite file. BadInput for another scheme."""
    if is_url(target):
        scheme = _SCHEME.match(str(target)).group(1).lower()  # type: ignore[union-attr]
        if scheme not in POSTGRES_SCHEMES:
            raise BadInput(f"{target}: unknown kind of run store {scheme!r} (a SQLite file, or "
                           "postgresql://USER@HOST:PORT/DBNAME)")
        from toothscan.acquisition.store.postgres import PostgresDatabase

        return PostgresDatabase(str(target), create, lock_timeout, check_schema)
    from toothscan.acquisition.store.sqlite import SqliteDatabase

    return SqliteDatabase(target, create, synchronous, lock_timeout, check_schema)


class RunStore(StoreReader):
    """A toothscan run store: a SQLite file or a ``postgresql://`` URL; ``create=False``
    requires it to exist.

    ``synchronous`` (SQLite) 'NORMAL' (default: a crash of the process loses at most the
    line in flight) or 'FULL' (also survives a power loss, at one fsync per line); PostgreSQL
    commits durably at every checkpoint as the server is configured.
    """

    def __init__(self, target: str | Path, create: bool = True,
                 synchronous: str = "NORMAL", lock_timeout: float = LOCK_TIMEOUT_S) -> None:
        super().__init__(open_database(target, create, synchronous, lock_timeout))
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
