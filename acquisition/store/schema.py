"""The run store's database: the schema and its versions, the seam between the store and its
SQL engines, and the stored form of a plan.

The store's logic (:mod:`~toothscan.acquisition.store.writer`, ``reader``, ``copy``) is
written once against :class:`Database`; a backend (:mod:`~toothscan.acquisition.store.sqlite`,
the default, or :mod:`~toothscan.acquisition.store.postgres`, for a plant) supplies the
connection, transactions, its SQL dialect of the one schema, and how it tells that a run's
writer is gone (docs/run-store.md). :func:`pack_plan` / :func:`unpack_plan` convert the plan
column.
"""

from __future__ import annotations

import base64
import json
import socket
import struct
import threading
import time
from collections.abc import Callable, Iterable
from contextlib import AbstractContextManager
from pathlib import Path
from typing import Any, NamedTuple, Protocol

from toothscan.geometry.errors import BadInput

SCHEMA_VERSION = 2
"""The schema version this toothscan reads and writes (the ``toothscan_schema`` table)."""

BASE_SCHEMA = """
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
    reason TEXT NOT NULL DEFAULT ''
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

VERSIONS_AND_RESULTS = """
CREATE TABLE toothscan_schema (
    version INTEGER PRIMARY KEY,
    applied REAL NOT NULL,
    software TEXT NOT NULL,
    note TEXT NOT NULL
);
CREATE TABLE results (
    run INTEGER NOT NULL REFERENCES runs(id),
    version TEXT NOT NULL,
    stamp TEXT NOT NULL,
    created REAL NOT NULL,
    host TEXT NOT NULL,
    parts TEXT NOT NULL,
    PRIMARY KEY (run, version)
) WITHOUT ROWID;
"""


MEMBER_AND_ROLE = """
ALTER TABLE runs ADD COLUMN member TEXT NOT NULL DEFAULT '';
ALTER TABLE lines ADD COLUMN role TEXT NOT NULL DEFAULT 'measure';
"""


class Migration(NamedTuple):
    """One schema version: what it adds (neutral SQL, see :meth:`Database.ddl`) and how the
    rows already stored get the new columns' values (``fill``, inside the same transaction)."""

    version: int
    note: str
    sql: str
    fill: Callable[[Connection], None] | None = None


def fill_member_and_role(conn: Connection) -> None:
    """Schema 2's ``runs.member`` and ``lines.role`` of the runs stored before, from each
    run's plan (a run without plan, an import, keeps '' and 'measure')."""
    for run, text in conn.execute("SELECT id, plan FROM runs WHERE plan IS NOT NULL").fetchall():
        try:
            plan = json.loads(text)
            member = str(plan.get("member", ""))
            validation = [int(line["id"]) for line in plan["lines"]
                          if line.get("role") == "validation"]
        except (ValueError, TypeError, KeyError, AttributeError):
            continue  # a damaged plan stays damaged (the reader says so)
        conn.execute("UPDATE runs SET member=? WHERE id=?", (member, run))
        for line_id in validation:
            conn.execute("UPDATE lines SET role='validation' WHERE run=? AND line_id=?",
                         (run, line_id))


MIGRATIONS = (
    Migration(1, "runs, sessions, lines, targets, attempts, samples, faults", BASE_SCHEMA),
    Migration(2, "schema version table; results of batch reprocessing; runs.member and "
                 "lines.role (filled from the plans)", VERSIONS_AND_RESULTS + MEMBER_AND_ROLE,
              fill_member_and_role),
)
"""Every schema version in order; a store of version v is upgraded by the ones after v."""

TABLES = ("runs", "sessions", "lines", "targets", "attempts", "samples", "faults", "results")
"""The tables of a run's record, parents first (``results`` hold derived data)."""

BUSY_TIMEOUT_S = 5.0
"""SQLite's own wait for a lock held by another connection, per try."""
LOCK_TIMEOUT_S = 60.0
"""How long a writer keeps retrying to get the store's write lock before it gives up."""


class Cursor(Protocol):
    def fetchone(self) -> Any: ...
    def fetchall(self) -> list[Any]: ...


class Connection(Protocol):
    """What the store's logic uses inside a transaction: ``?`` placeholders in both
    dialects, and a bulk insert of whole rows."""

    def execute(self, sql: str, args: tuple = ()) -> Cursor: ...
    def insert(self, table: str, n_columns: int, rows: Iterable[tuple]) -> None: ...


class SchemaState(NamedTuple):
    """What :meth:`Database.schema` found: the version (0: an empty database) and, from
    version 2 on, the versions applied (version, time applied, toothscan version, note)."""

    version: int
    history: list[tuple[int, float, str, str]]


class Database:
    """The seam between the store's logic and one SQL engine (subclasses: the backends).

    Opening identifies the store: an empty database is given the current schema when
    ``create`` (two processes may race to do it), a toothscan store of another schema version
    is a :class:`BadInput` saying which way it is off and what to do (unless
    ``check_schema=False``, for ``toothscan db``), anything else is a :class:`BadInput`
    naming the store. Every statement runs under :attr:`lock` (one connection per store,
    shared by the threads of a process).
    """

    kind = ""
    """``sqlite`` or ``postgresql``."""

    def __init__(self, name: str, lock_timeout: float) -> None:
        self.name = name
        self.lock = threading.RLock()
        self.lock_timeout = lock_timeout
        self.read_only = False

    # ---- what a backend supplies ---------------------------------------------------------

    @property
    def path(self) -> Path | str:
        """The file of a SQLite store, the (password-free) URL of a server's."""
        return self.name

    def errors(self) -> AbstractContextManager[None]:
        """The engine's failures as one-line BadInput naming the store."""
        raise NotImplementedError

    def transaction(self) -> AbstractContextManager[Connection]:
        """A write transaction: committed when the block ends, rolled back if it raises."""
        raise NotImplementedError

    def query(self, sql: str, args: tuple = ()) -> list[tuple]:
        """All rows of one statement (``?`` placeholders), outside any transaction."""
        raise NotImplementedError

    def check_writable(self) -> None:
        """BadInput unless this process can write the store now."""
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def ddl(self, sql: str) -> list[str]:
        """The statements of a neutral schema text (SQLite's types; ``INTEGER`` is 64-bit,
        ``REAL`` float64) in this engine's dialect."""
        return [s.strip() for s in sql.split(";") if s.strip()]

    def _read_schema(self, conn: Connection | None) -> SchemaState:
        """The schema version of the store (0: empty); BadInput if it is not a toothscan
        store. ``conn``: inside a transaction."""
        raise NotImplementedError

    def _lock_schema(self, conn: Connection) -> None:
        """Keep other processes from creating or upgrading the schema until the transaction
        ends."""

    def _mark_version(self, conn: Connection, version: int) -> None:
        """Engine-level marks of the schema version (SQLite's pragmas)."""

    def interrupted(self, writers: list[tuple[int, str | None, int | None]]) -> set[int]:
        """Of runs stored as ``running`` (key, host and pid of the last session): those
        whose writer is gone."""
        raise NotImplementedError

    def claim_run(self, conn: Connection, run: int, run_id: str) -> None:
        """Mark this process as the writer of run ``run`` (ValueError if another live
        process writes it)."""

    def release_run(self, run: int) -> None:
        """This process writes run ``run`` no more."""

    # ---- identification, creation and upgrade (the same on every engine) -----------------

    def _open_schema(self, create: bool, check_schema: bool) -> None:
        found = self._read_schema(None)
        if found.version == 0 and create and not self.read_only:
            with self.transaction() as conn:  # another process may be creating it too
                self._lock_schema(conn)
                if self._read_schema(conn).version == 0:
                    self._migrate(conn, 0)
            found = self._read_schema(None)
        if check_schema:
            self.require_current(found.version)

    def require_current(self, version: int) -> None:
        """BadInput unless ``version`` is the schema version this toothscan writes."""
        upgrade = f"`toothscan db upgrade --db {self.name}` upgrades it"
        if version == 0:
            raise BadInput(f"{self.name}: an empty database, not a toothscan run store yet "
                           f"(`toothscan db init --db {self.name}` makes one)")
        if version < SCHEMA_VERSION:
            raise BadInput(f"{self.name}: run store schema version {version} is older than "
                           f"this toothscan's ({SCHEMA_VERSION}): {upgrade}")
        if version > SCHEMA_VERSION:
            raise BadInput(f"{self.name}: run store schema version {version} is newer than "
                           f"this toothscan supports ({SCHEMA_VERSION}): use a newer toothscan")

    def schema(self) -> SchemaState:
        """The store's schema version and history."""
        return self._read_schema(None)

    def upgrade(self) -> tuple[int, int]:
        """Bring the schema to :data:`SCHEMA_VERSION` (an empty database gets the whole
        schema) in one transaction: all of it or, on any failure, none (a BadInput naming
        the store). Returns (from, to)."""
        with self.transaction() as conn, self.errors():
            self._lock_schema(conn)
            before = self._read_schema(conn).version
            if before > SCHEMA_VERSION:
                self.require_current(before)
            self._migrate(conn, before)
        return before, max(before, SCHEMA_VERSION)

    def _migrate(self, conn: Connection, version: int) -> None:
        """Apply every migration after ``version`` inside the caller's transaction."""
        applied = [step for step in MIGRATIONS if step.version > version]
        for step in applied:
            for statement in self.ddl(step.sql):
                conn.execute(statement)
            if step.fill is not None:
                step.fill(conn)
            self._mark_version(conn, step.version)
        if applied and applied[-1].version >= 2:  # the version table exists from 2 on
            software = _software_version()
            for step in applied:
                conn.execute("INSERT INTO toothscan_schema VALUES (?,?,?,?)",
                             (step.version, time.time(), software, step.note))


def _software_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("toothscan")
    except PackageNotFoundError:  # running from a source tree
        return "unknown"


def this_host() -> str:
    """This machine's name, as sessions record it."""
    return socket.gethostname()


def one_line(text: object) -> str:
    """An engine's message on one line (libpq's span several)."""
    return " ".join(str(text).split())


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
