"""The run store's database: schema, identification, and the stored form of a plan.

One SQLite file holds many runs (docs/run-store.md). :class:`Database` opens or creates it,
checks that it is a toothscan store of this schema version, and serializes access to its one
connection; :func:`pack_plan` / :func:`unpack_plan` convert the plan column.
"""

from __future__ import annotations

import base64
import json
import os
import sqlite3
import struct
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from toothscan.geometry.errors import BadInput
from toothscan.geometry.files import protect, unprotect

APPLICATION_ID = 0x54534331  # "TSC1"
SCHEMA_VERSION = 2

SCHEMA = """
CREATE TABLE runs (
    id INTEGER PRIMARY KEY,
    run_id TEXT NOT NULL UNIQUE,
    created REAL NOT NULL,
    plan TEXT,
    design_hash TEXT NOT NULL,
    probe_radius REAL NOT NULL,
    operator TEXT NOT NULL,
    part TEXT NOT NULL,
    status TEXT NOT NULL,
    reason TEXT NOT NULL DEFAULT '',
    member TEXT NOT NULL DEFAULT ''
);
CREATE TABLE sessions (
    run INTEGER NOT NULL REFERENCES runs(id),
    session INTEGER NOT NULL,
    ord INTEGER NOT NULL,
    started REAL NOT NULL,
    instrument TEXT NOT NULL,
    host TEXT NOT NULL,
    pid INTEGER NOT NULL,
    stop_ord INTEGER,
    stopped REAL,
    exit_status TEXT,
    reason TEXT,
    n_lines INTEGER,
    n_samples INTEGER,
    PRIMARY KEY (run, session)
);
CREATE TABLE lines (
    run INTEGER NOT NULL REFERENCES runs(id),
    line_id INTEGER NOT NULL,
    pos INTEGER NOT NULL,
    tooth INTEGER NOT NULL,
    flank TEXT NOT NULL,
    n_targets INTEGER NOT NULL,
    role TEXT NOT NULL DEFAULT 'measure',
    PRIMARY KEY (run, line_id)
) WITHOUT ROWID;
CREATE TABLE targets (
    run INTEGER NOT NULL,
    line_id INTEGER NOT NULL,
    idx INTEGER NOT NULL,
    nx REAL NOT NULL, ny REAL NOT NULL, nz REAL NOT NULL,
    PRIMARY KEY (run, line_id, idx)
) WITHOUT ROWID;
CREATE TABLE attempts (
    run INTEGER NOT NULL,
    line_id INTEGER NOT NULL,
    attempt INTEGER NOT NULL,
    ord INTEGER NOT NULL,
    session INTEGER NOT NULL,
    started REAL NOT NULL,
    ended REAL,
    n_samples INTEGER NOT NULL DEFAULT 0,
    status TEXT NOT NULL,
    PRIMARY KEY (run, line_id, attempt)
) WITHOUT ROWID;
CREATE TABLE samples (
    run INTEGER NOT NULL,
    line_id INTEGER NOT NULL,
    attempt INTEGER NOT NULL,
    idx INTEGER NOT NULL,
    seq INTEGER NOT NULL,
    x REAL NOT NULL, y REAL NOT NULL, z REAL NOT NULL,
    PRIMARY KEY (run, line_id, attempt, idx)
) WITHOUT ROWID;
CREATE TABLE faults (
    run INTEGER NOT NULL,
    ord INTEGER NOT NULL,
    line_id INTEGER,
    kind TEXT NOT NULL,
    command TEXT NOT NULL,
    detail TEXT NOT NULL,
    action TEXT NOT NULL,
    time REAL NOT NULL,
    PRIMARY KEY (run, ord)
) WITHOUT ROWID;
"""


BUSY_TIMEOUT_S = 5.0
"""SQLite's own wait for a lock held by another connection, per try."""
LOCK_TIMEOUT_S = 60.0
"""How long a writer keeps retrying to get the store's write lock before it gives up."""


class Database:
    """The store's SQLite connection (autocommit off by hand: ``BEGIN`` / ``commit``).

    ``create`` makes the schema in an empty file; otherwise the file must be a toothscan store
    of :data:`SCHEMA_VERSION`. Several processes may open one store: writes go through
    :meth:`transaction` (``BEGIN IMMEDIATE``, retried while another writer holds the lock, up
    to ``lock_timeout`` s), and two processes may race to create a new store. Every failure is
    a :class:`BadInput` naming the file. While open, the file is refused as an output
    (:func:`toothscan.geometry.files.protect`).
    """

    def __init__(self, path: str | Path, create: bool = True,
                 synchronous: str = "NORMAL", lock_timeout: float = LOCK_TIMEOUT_S) -> None:
        self.path = Path(path)
        if not create and not self.path.exists():
            raise BadInput(f"{self.path}: no such run store")
        if self.path.exists() and not self.path.is_file():
            raise BadInput(f"{self.path}: is not a file, expected a run store")
        if synchronous not in ("NORMAL", "FULL"):
            raise ValueError(f"synchronous={synchronous!r}: expected 'NORMAL' or 'FULL'")
        self.lock = threading.RLock()
        self.lock_timeout = lock_timeout
        self.read_only = False
        try:
            self._open(create, synchronous)
        except BadInput:
            if os.access(self.path.parent, os.W_OK):
                raise
            if create:
                raise BadInput(f"{self.path}: its directory cannot be written (a read-only file "
                               "system?): a run cannot be recorded there") from None
            self.read_only = True  # a store on read-only media: read it as it is
            self._open(create, synchronous, "?mode=ro&immutable=1")
        protect(self.path)

    def _open(self, create: bool, synchronous: str, read_only: str = "") -> None:
        with self.errors():
            target = f"{self.path.resolve().as_uri()}{read_only}" if read_only else self.path
            self.conn = sqlite3.connect(target, isolation_level=None, check_same_thread=False,
                                        timeout=min(BUSY_TIMEOUT_S, self.lock_timeout),
                                        uri=bool(read_only))
        try:
            with self.errors():
                if not read_only:
                    self._retry_busy(lambda: self.conn.execute("PRAGMA journal_mode=WAL"))
                self._check_or_create(create)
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
                raise BadInput(f"{self.path}: the run store is read-only here: a run cannot be "
                               f"recorded in it ({text})") from None
            if "disk is full" in text or "disk I/O" in text:
                raise BadInput(f"{self.path}: cannot write the run store ({text})") from None
            raise BadInput(f"{self.path}: not a usable toothscan run store ({text})") from None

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
                    raise BadInput(f"{self.path}: the run store stayed locked by another "
                                   f"process for {self.lock_timeout:g} s") from None
                time.sleep(0.05)

    @contextmanager
    def transaction(self) -> Iterator[sqlite3.Connection]:
        """A write transaction (``BEGIN IMMEDIATE``): committed when the block ends, rolled
        back if it raises. Waits for another writer's lock (see :meth:`_retry_busy`)."""
        with self.lock:
            with self.errors():
                self._retry_busy(lambda: self.conn.execute("BEGIN IMMEDIATE"))
            try:
                yield self.conn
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
            conn.execute(f"PRAGMA user_version={SCHEMA_VERSION}")

    def _check_or_create(self, create: bool) -> None:
        app_id = self.conn.execute("PRAGMA application_id").fetchone()[0]
        n_tables = self.conn.execute("SELECT count(*) FROM sqlite_master").fetchone()[0]
        if app_id == 0 and n_tables == 0 and create:
            with self.transaction() as conn:  # another process may be creating it too
                app_id = conn.execute("PRAGMA application_id").fetchone()[0]
                n_tables = conn.execute("SELECT count(*) FROM sqlite_master").fetchone()[0]
                if app_id == 0 and n_tables == 0:
                    for statement in SCHEMA.split(";"):
                        if statement.strip():
                            conn.execute(statement)
                    conn.execute(f"PRAGMA application_id={APPLICATION_ID}")
                    conn.execute(f"PRAGMA user_version={SCHEMA_VERSION}")
                    return
        if app_id != APPLICATION_ID:
            raise BadInput(f"{self.path}: not a toothscan run store (SQLite application id "
                           f"{app_id:#x})")
        version = self.conn.execute("PRAGMA user_version").fetchone()[0]
        if version == 1:
            self._upgrade_v1()
        elif version != SCHEMA_VERSION:
            raise BadInput(f"{self.path}: run store schema version {version} is not supported "
                           f"(expected {SCHEMA_VERSION}, or 1 to upgrade)")
        self.conn.execute("SELECT count(*) FROM runs").fetchone()

    def _upgrade_v1(self) -> None:
        """Schema 1 -> 2: ``runs.member`` and ``lines.role``, filled from each run's plan
        (docs/run-store.md, "Schema versions"). A store that cannot be written is upgraded
        in temporary copies of those two tables, for this connection only."""
        writable = not self.read_only and os.access(self.path, os.W_OK)
        if not writable:
            for table in ("runs", "lines"):
                self.conn.execute(f"CREATE TEMP TABLE {table} AS SELECT * FROM main.{table}")
            _add_v2_columns(self.conn)
            return
        with self.transaction() as conn:  # another process may be upgrading it too
            if conn.execute("PRAGMA user_version").fetchone()[0] == 1:
                _add_v2_columns(conn)
                conn.execute(f"PRAGMA user_version={SCHEMA_VERSION}")

    def query(self, sql: str, args: tuple = ()) -> list[tuple]:
        """All rows of one statement."""
        with self.lock, self.errors():
            return self._retry_busy(lambda: self.conn.execute(sql, args).fetchall())

    def close(self) -> None:
        with self.lock:
            unprotect(self.path)
            self.conn.close()


def _add_v2_columns(conn: sqlite3.Connection) -> None:
    """Add ``runs.member`` and ``lines.role`` and fill them from the runs' plans."""
    conn.execute("ALTER TABLE runs ADD COLUMN member TEXT NOT NULL DEFAULT ''")
    conn.execute("ALTER TABLE lines ADD COLUMN role TEXT NOT NULL DEFAULT 'measure'")
    for run, text in conn.execute("SELECT id, plan FROM runs WHERE plan IS NOT NULL").fetchall():
        try:
            plan = json.loads(text)
            member = str(plan.get("member", ""))
            validation = [int(line["id"]) for line in plan["lines"]
                          if line.get("role") == "validation"]
        except (ValueError, TypeError, KeyError, AttributeError):
            continue  # a damaged plan stays damaged (the reader says so)
        conn.execute("UPDATE runs SET member=? WHERE id=?", (member, run))
        conn.executemany("UPDATE lines SET role='validation' WHERE run=? AND line_id=?",
                         [(run, line_id) for line_id in validation])


def _busy(exc: sqlite3.OperationalError) -> bool:
    text = str(exc).lower()
    return "locked" in text or "busy" in text


_PACKED = ("point", "normal", "probe_centre", "face", "profile")
_VECTORS = ("point", "normal", "probe_centre")


def _pack(values: list[float]) -> str:
    return base64.b64encode(struct.pack(f"<{len(values)}d", *values)).decode("ascii")


def _unpack(text: str) -> list[float]:
    data = base64.b64decode(text)
    return list(struct.unpack(f"<{len(data) // 8}d", data))


def pack_plan(plan: dict[str, Any]) -> str:
    """The plan as stored in ``runs.plan``: plan JSON whose target arrays are packed as
    base64 little-endian float64 (bit-exact; JSON float text of a 17 x 31 plan costs ~5 ms,
    which is most of what the store adds to a delay-free scan)."""
    source = getattr(plan, "source", None)  # a PlanDict: pack from the plan's arrays
    lines = []
    for k, line in enumerate(plan["lines"]):
        packed = {key: v for key, v in line.items() if key != "targets"}
        targets = line["targets"]
        if source is not None:
            packed["packed_targets"] = _pack_arrays(source.lines[k])
        else:
            packed["packed_targets"] = {
                key: _pack([float(x) for t in targets for x in
                            (t[key] if key in _VECTORS else (t[key],))]) for key in _PACKED}
        packed["n_targets"] = len(targets)
        lines.append(packed)
    return json.dumps({**plan, "lines": lines}, separators=(",", ":"))


def _pack_arrays(line: Any) -> dict[str, str]:
    """The packed targets of a ScanLine, from its arrays (the same bytes as :func:`_pack`)."""
    import numpy as np

    arrays = {"point": line.points, "normal": line.normals, "probe_centre": line.probe_centres,
              "face": line.face, "profile": line.profile}
    return {key: base64.b64encode(np.ascontiguousarray(arrays[key], dtype="<f8").tobytes()
                                  ).decode("ascii") for key in _PACKED}


def unpack_plan(text: str) -> dict[str, Any]:
    """The plan dict (docs/plan-format.md) from ``runs.plan`` (packed or plain JSON)."""
    plan = json.loads(text)
    for line in plan["lines"]:
        packed = line.pop("packed_targets", None)
        if packed is None:
            continue
        n = line.pop("n_targets")
        cols = {key: _unpack(packed[key]) for key in _PACKED}
        vec = {key: [cols[key][3 * k:3 * k + 3] for k in range(n)] for key in _VECTORS}
        line["targets"] = [
            {"point": p, "normal": nv, "probe_centre": c, "face": f, "profile": q}
            for p, nv, c, f, q in zip(vec["point"], vec["normal"], vec["probe_centre"],
                                      cols["face"], cols["profile"], strict=True)]
    return plan
