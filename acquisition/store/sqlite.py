"""The run store on SQLite: one file, many runs (the default; docs/run-store.md).

WAL mode, ``BEGIN IMMEDIATE`` write transactions retried while another process holds the
write lock, identification by ``PRAGMA application_id`` and ``user_version`` (the schema
version, mirrored in the ``toothscan_schema`` table from version 2 on), and a run's writer
told gone by its host and process id.
"""

from __future__ import annotations

import os
import sqlite3
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from toothscan.acquisition.store.schema import (
    BUSY_TIMEOUT_S,
    LOCK_TIMEOUT_S,
    Database,
    SchemaState,
    this_host,
)
from toothscan.geometry.errors import BadInput
from toothscan.geometry.files import protect, unprotect

APPLICATION_ID = 0x54534331  # "TSC1"


class _Conn:
    """A SQLite connection as the store's logic uses it (see ``schema.Connection``)."""

    def __init__(self, conn: sqlite3.Connection) -> None:
        self.raw = conn

    def execute(self, sql: str, args: tuple = ()) -> sqlite3.Cursor:
        return self.raw.execute(sql, args)

    def insert(self, table: str, n_columns: int, rows: Iterable[tuple]) -> None:
        self.raw.executemany(f"INSERT INTO {table} VALUES ({','.join('?' * n_columns)})", rows)


class SqliteDatabase(Database):
    """The store's SQLite connection (autocommit off by hand: ``BEGIN`` / ``commit``).

    Several processes may open one store: writes go through :meth:`transaction` (``BEGIN
    IMMEDIATE``, retried while another writer holds the lock, up to ``lock_timeout`` s), and
    two processes may race to create a new store. While open, the file is refused as an
    output (:func:`toothscan.geometry.files.protect`); a store on a read-only file system is
    opened read-only.
    """

    kind = "sqlite"

    def __init__(self, path: str | Path, create: bool = True, synchronous: str = "NORMAL",
                 lock_timeout: float = LOCK_TIMEOUT_S, check_schema: bool = True) -> None:
        super().__init__(str(path), lock_timeout)
        self.file = Path(path)
        if not create and not self.file.exists():
            raise BadInput(f"{self.file}: no such run store")
        if self.file.exists() and not self.file.is_file():
            raise BadInput(f"{self.file}: is not a file, expected a run store")
        if synchronous not in ("NORMAL", "FULL"):
            raise ValueError(f"synchronous={synchronous!r}: expected 'NORMAL' or 'FULL'")
        try:
            self._open(create, synchronous, check_schema)
        except BadInput:
            if os.access(self.file.parent, os.W_OK):
                raise
            if create:
                raise BadInput(f"{self.file}: its directory cannot be written (a read-only file "
                               "system?): a run cannot be recorded there") from None
            self.read_only = True  # a store on read-only media: read it as it is
            self._open(create, synchronous, check_schema, "?mode=ro&immutable=1")
        protect(self.file)

    @property
    def path(self) -> Path:
        return self.file

    def _open(self, create: bool, synchronous: str, check_schema: bool,
              read_only: str = "") -> None:
        with self.errors():
            target = f"{self.file.resolve().as_uri()}{read_only}" if read_only else self.file
            self.conn = sqlite3.connect(target, isolation_level=None, check_same_thread=False,
                                        timeout=min(BUSY_TIMEOUT_S, self.lock_timeout),
                                        uri=bool(read_only))
        try:
            with self.errors():
                if not read_only:
                    self._retry_busy(lambda: self.conn.execute("PRAGMA journal_mode=WAL"))
                self._open_schema(create and not read_only, check_schema)
                if not read_only:
                    self.conn.execute(f"PRAGMA synchronous={synchronous}")
        except BadInput:
            self.conn.close()
            raise

    @contextmanager
    def errors(self) -> Iterator[None]:
        """SQLite failures as one-line BadInput naming the store."""
        try:
            yield
        except sqlite3.DatabaseError as exc:
            text = str(exc)
            if "readonly" in text or "read-only" in text:
                raise BadInput(f"{self.file}: the run store is read-only here: a run cannot be "
                               f"recorded in it ({text})") from None
            if "disk is full" in text or "disk I/O" in text:
                raise BadInput(f"{self.file}: cannot write the run store ({text})") from None
            raise BadInput(f"{self.file}: not a usable toothscan run store ({text})") from None

    def _retry_busy(self, fn: Callable[[], Any]) -> Any:
        """``fn()``, retried while SQLite reports the database locked, up to lock_timeout."""
        deadline = time.monotonic() + self.lock_timeout
        while True:
            try:
                return fn()
            except sqlite3.OperationalError as exc:
                if not _busy(exc):
                    raise
                if time.monotonic() > deadline:
                    raise BadInput(f"{self.file}: the run store stayed locked by another "
                                   f"process for {self.lock_timeout:g} s") from None
                time.sleep(0.05)

    @contextmanager
    def transaction(self) -> Iterator[_Conn]:
        """A write transaction (``BEGIN IMMEDIATE``): committed when the block ends, rolled
        back if it raises. Waits for another writer's lock (see :meth:`_retry_busy`)."""
        with self.lock:
            with self.errors():
                self._retry_busy(lambda: self.conn.execute("BEGIN IMMEDIATE"))
            try:
                yield _Conn(self.conn)
                with self.errors():
                    self.conn.commit()
            except BaseException:
                if self.conn.in_transaction:
                    self.conn.rollback()
                raise

    def check_writable(self) -> None:
        """BadInput unless this process can write the store now (read-only file, read-only
        file system, a lock held past the timeout)."""
        with self.transaction() as conn, self.errors():
            version = conn.execute("PRAGMA user_version").fetchone()[0]
            conn.execute(f"PRAGMA user_version={int(version)}")

    def _read_schema(self, conn: _Conn | None) -> SchemaState:
        run = self.conn.execute if conn is None else conn.execute
        app_id = run("PRAGMA application_id").fetchone()[0]
        n_tables = run("SELECT count(*) FROM sqlite_master").fetchone()[0]
        if app_id == 0 and n_tables == 0:
            return SchemaState(0, [])
        if app_id != APPLICATION_ID:
            raise BadInput(f"{self.file}: not a toothscan run store (SQLite application id "
                           f"{app_id:#x})")
        version = run("PRAGMA user_version").fetchone()[0]
        history = []
        if version >= 2 and run("SELECT count(*) FROM sqlite_master WHERE type='table' AND "
                                "name='toothscan_schema'").fetchone()[0]:
            history = [tuple(row) for row in run(
                "SELECT version, applied, software, note FROM toothscan_schema ORDER BY version")]
        run("SELECT count(*) FROM runs").fetchone()
        return SchemaState(version, history)

    def _mark_version(self, conn: _Conn, version: int) -> None:
        conn.execute(f"PRAGMA application_id={APPLICATION_ID}")
        conn.execute(f"PRAGMA user_version={int(version)}")

    def query(self, sql: str, args: tuple = ()) -> list[tuple]:
        with self.lock, self.errors():
            return self._retry_busy(lambda: self.conn.execute(sql, args).fetchall())

    def interrupted(self, writers: list[tuple[int, str | None, int | None]]) -> set[int]:
        """Runs whose last session ran on this host in a process that is gone."""
        host = this_host()
        return {run for run, h, pid in writers
                if h == host and pid is not None and not _alive(pid)}

    def close(self) -> None:
        with self.lock:
            unprotect(self.file)
            self.conn.close()


def _busy(exc: sqlite3.OperationalError) -> bool:
    text = str(exc).lower()
    return "locked" in text or "busy" in text


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
