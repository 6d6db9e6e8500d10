"""The store's writer: the document-stream subscriber that records runs (docs/run-store.md).

Every document is checked when it arrives (:mod:`toothscan.acquisition.checks`: its fields,
and its references to the run's plan) and kept in memory; the documents received since the
last checkpoint are written in one short transaction at ``start``, at every ``line_end`` (the
checkpoint) and at ``stop``. So a crash of the process loses at most the line in flight,
another process may write the same store between two checkpoints (the write lock is held for
milliseconds, not for a line), and a document that fails its checks or a write that fails
leaves nothing half-written. Every attempt's samples are kept, and ``attempts.status`` marks
the committed attempt of each line.
"""

from __future__ import annotations

import json
import os
import socket
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from itertools import repeat
from typing import TYPE_CHECKING, Any

from toothscan.acquisition.checks import ROLES, PlannedLine, RunChecks, check_document
from toothscan.acquisition.documents import DocumentRouter, samples_arrays
from toothscan.acquisition.store.schema import Connection, Database, pack_plan

if TYPE_CHECKING:
    import numpy as np

CHECKPOINTS = ("start", "line_end", "stop")


@dataclass
class StoredLine:
    """A line of a run as the store records it: its place, the normals of its targets
    (unit, out of the material; None when the run does not know them) and its role
    ('measure' builds the model, 'validation' checks it)."""

    line_id: int
    tooth: int
    flank: str
    n_targets: int
    normals: np.ndarray | None = None
    role: str = "measure"


@dataclass
class _Open:
    """The attempt currently receiving samples."""

    line_id: int
    attempt: int
    count: int = 0


class StoreWriter(DocumentRouter):
    """Records the documents it is called with into ``db``; see :class:`DocumentRouter`."""

    def __init__(self, db: Database) -> None:
        self.db = db
        self._keys: dict[str, int] = {}
        self._ord: dict[int, int] = {}
        self._session: dict[int, int] = {}
        self._open: dict[int, _Open] = {}
        self._checks: dict[str, RunChecks] = {}
        self._pending: list[tuple[str, Any]] = []
        self._deferred = False
        self._conn: Connection | None = None
        self._claimed: set[int] = set()
        self._stopped: list[int] = []

    def __call__(self, name: str, doc: dict[str, Any]) -> None:
        check_document(name, doc)
        with self.db.lock:
            self._run_checks(name, doc).check(name, doc)
            self._pending.append((name, doc))
            if name in CHECKPOINTS and not self._deferred:
                self.flush()

    def _run_checks(self, name: str, doc: dict[str, Any]) -> RunChecks:
        run_id = doc["run_id"]
        if name == "start":
            checks = RunChecks.from_start(doc)
            if run_id in self._checks:  # a further session of a run in this stream
                checks = self._checks[run_id]
                checks.open = None
            else:
                self._resumed_checks(checks)
            self._checks[run_id] = checks
        if run_id not in self._checks:
            raise ValueError(f"run {run_id} has no start document in this stream")
        return self._checks[run_id]

    def _resumed_checks(self, checks: RunChecks) -> None:
        """A start of a run the store holds: what it has recorded of the run so far."""
        rows = self.db.query("SELECT id, status FROM runs WHERE run_id=?", (checks.run_id,))
        if not rows:
            return
        (run, status), = rows
        if status == "success":
            raise ValueError(f"run {checks.run_id} is complete: it cannot be resumed")
        if not checks.lines:
            checks.declare({lid: PlannedLine(n, tooth, flank) for lid, tooth, flank, n in
                            self.db.query("SELECT line_id, tooth, flank, n_targets FROM lines"
                                          " WHERE run=?", (run,))})
        for line_id, attempt, n, state in self.db.query(
                "SELECT line_id, attempt, n_samples, status FROM attempts WHERE run=?", (run,)):
            checks.attempts.setdefault(line_id, set()).add(attempt)
            if state == "committed":
                checks.committed[line_id] = n

    def flush(self) -> None:
        """Write the documents received since the last checkpoint in one transaction; on a
        failure nothing of them is written and they stay pending (BadInput names the store)."""
        with self.db.lock:
            if not self._pending:
                return
            state = (dict(self._keys), dict(self._ord), dict(self._session),
                     {run: replace(cur) for run, cur in self._open.items()})
            claimed = set(self._claimed)
            try:
                with self.db.transaction() as conn, self.db.errors():
                    self._conn = conn
                    for name, doc in self._pending:
                        if name == "declare":
                            self._declare(self._key(doc[0]), doc[1])
                        elif name == "close":
                            self._close_open(doc)
                        else:
                            super().__call__(name, doc)
            except BaseException:
                self._keys, self._ord, self._session, self._open = state
                self._release(self._claimed - claimed)
                self._claimed = claimed
                raise
            finally:
                self._conn = None
                self._stopped, stopped = [], self._stopped
            self._pending.clear()
            self._release(set(stopped) & self._claimed)

    def _release(self, runs: set[int]) -> None:
        """This writer writes ``runs`` no more (another process may resume them)."""
        for run in runs:
            self._claimed.discard(run)
            self.db.release_run(run)

    def close(self) -> None:
        """Write what was received (an attempt in flight becomes 'interrupted')."""
        with self.db.lock:
            if self._pending:
                self._pending += [("close", run_id) for run_id in self._checks]
            try:
                self.flush()
            finally:
                self._release(set(self._claimed))

    @contextmanager
    def deferred(self) -> Iterator[None]:
        """Write everything inside one transaction (for import): all or nothing."""
        with self.db.lock:
            self._deferred = True
            try:
                yield
                self.flush()
            except BaseException:
                self._pending.clear()
                raise
            finally:
                self._deferred = False

    def declare_lines(self, run_id: str, lines: list[StoredLine]) -> None:
        """Record the lines of a run that has no plan (an imported CSV)."""
        with self.db.lock:
            if run_id not in self._checks:
                raise ValueError(f"run {run_id} has no start document in this stream")
            bad = [li for li in lines if li.role not in ROLES]
            if bad:
                raise ValueError(f"line {bad[0].line_id}: role {bad[0].role!r} is not one of "
                                 f"{', '.join(ROLES)}")
            self._checks[run_id].declare({li.line_id: PlannedLine(li.n_targets, li.tooth,
                                                                  li.flank) for li in lines})
            self._pending.append(("declare", (run_id, lines)))
            if not self._deferred:
                self.flush()

    # ---- keys ----------------------------------------------------------------------------

    def _sql(self, sql: str, args: tuple = ()) -> Any:
        assert self._conn is not None, "documents are written by flush()"
        return self._conn.execute(sql, args)

    def _next_ord(self, run: int) -> int:
        self._ord[run] += 1
        return self._ord[run]

    def _key(self, run_id: str) -> int:
        if run_id not in self._keys:
            raise ValueError(f"run {run_id} has no start document in this stream")
        return self._keys[run_id]

    # ---- the documents (called by flush, inside its transaction) -------------------------

    def on_start(self, doc: dict[str, Any]) -> None:
        row = self._sql("SELECT id, status FROM runs WHERE run_id=?", (doc["run_id"],)).fetchone()
        if row is None:
            run, session = self._new_run(doc), 1
        else:
            run, session = self._resumed_run(doc["run_id"], *row)
        self._keys[doc["run_id"]] = run
        self._session[run] = session
        if run not in self._claimed:
            self.db.claim_run(self._conn, run, doc["run_id"])  # type: ignore[arg-type]
            self._claimed.add(run)
        self._sql("INSERT INTO sessions (run, session, ord, started, instrument, host, pid)"
                  " VALUES (?,?,?,?,?,?,?)",
                  (run, session, self._next_ord(run), doc["time"], json.dumps(doc["instrument"]),
                   socket.gethostname(), os.getpid()))

    def _new_run(self, doc: dict[str, Any]) -> int:
        plan = doc["plan"]
        member = plan["member"] if plan is not None else doc.get("member", "")
        run = self._sql(
            "INSERT INTO runs (run_id, created, plan, design_hash, probe_radius, operator,"
            " part, status, member) VALUES (?,?,?,?,?,?,?, 'running', ?) RETURNING id",
            (doc["run_id"], doc["time"], None if plan is None else pack_plan(plan),
             doc["design_hash"], doc["probe_radius"], doc["operator"], json.dumps(doc["part"]),
             member),
        ).fetchone()[0]
        if plan is not None:
            self._declare(run, plan_lines(plan))
        self._ord[run] = 0
        return run

    def _resumed_run(self, run_id: str, run: int, status: str) -> tuple[int, int]:
        if status == "success":
            raise ValueError(f"run {run_id} is complete: it cannot be resumed")
        session = self._sql("SELECT coalesce(max(session), 0) FROM sessions WHERE run=?",
                            (run,)).fetchone()[0] + 1
        self._ord[run] = max(
            self._sql(f"SELECT coalesce(max({col}), 0) FROM {table} WHERE run=?",
                      (run,)).fetchone()[0]
            for table, col in (("sessions", "ord"), ("sessions", "stop_ord"),
                               ("attempts", "ord"), ("faults", "ord")))
        self._sql("UPDATE runs SET status='running', reason='' WHERE id=?", (run,))
        return run, session

    def _declare(self, run: int, lines: list[StoredLine]) -> None:
        assert self._conn is not None, "documents are written by flush()"
        self._conn.insert("lines", 7, [(run, li.line_id, pos, li.tooth, li.flank, li.n_targets,
                                        li.role) for pos, li in enumerate(lines)])
        import numpy as np

        for li in lines:
            if li.normals is not None:
                self._conn.insert("targets", 6, zip(
                    repeat(run), repeat(li.line_id), range(len(li.normals)),
                    *np.asarray(li.normals, dtype=float).T.tolist(), strict=False))

    def on_line_start(self, doc: dict[str, Any]) -> None:
        run = self._key(doc["run_id"])
        self._close_open(run)
        self._sql("INSERT INTO attempts (run, line_id, attempt, ord, session, started, status)"
                  " VALUES (?,?,?,?,?,?, 'open')",
                  (run, doc["line_id"], doc["attempt"], self._next_ord(run), self._session[run],
                   doc["time"]))
        self._open[run] = _Open(doc["line_id"], doc["attempt"])

    def _current(self, doc: dict[str, Any]) -> tuple[int, _Open]:
        run = self._key(doc["run_id"])
        cur = self._open.get(run)
        if cur is None or (cur.line_id, cur.attempt) != (doc["line_id"], doc["attempt"]):
            raise ValueError(f"{doc['run_id']}: line {doc['line_id']} attempt {doc['attempt']}"
                             " was not started")
        return run, cur

    def on_samples(self, doc: dict[str, Any]) -> None:
        run, cur = self._current(doc)
        seq, index, xyz = samples_arrays(doc)
        self._conn.insert(  # type: ignore[union-attr]
            "samples", 8, zip(repeat(run), repeat(cur.line_id), repeat(cur.attempt),
                              index.tolist(), seq.tolist(), *xyz.T.tolist(), strict=False))
        cur.count += len(seq)

    def on_line_end(self, doc: dict[str, Any]) -> None:
        run, cur = self._current(doc)
        self._sql("UPDATE attempts SET status='superseded' WHERE run=? AND line_id=?"
                  " AND status='committed'", (run, cur.line_id))
        self._sql("UPDATE attempts SET status='committed', ended=?, n_samples=? WHERE run=? AND "
                  "line_id=? AND attempt=?", (doc["time"], cur.count, run, cur.line_id,
                                               cur.attempt))
        del self._open[run]

    def on_fault(self, doc: dict[str, Any]) -> None:
        run = self._key(doc["run_id"])
        self._sql("INSERT INTO faults VALUES (?,?,?,?,?,?,?,?)",
                  (run, self._next_ord(run), doc["line_id"], doc["kind"], doc["command"],
                   doc["detail"], doc["action"], doc["time"]))

    def on_stop(self, doc: dict[str, Any]) -> None:
        run = self._key(doc["run_id"])
        self._close_open(run)
        self._sql("UPDATE sessions SET stop_ord=?, stopped=?, exit_status=?, reason=?,"
                  " n_lines=?, n_samples=? WHERE run=? AND session=?",
                  (self._next_ord(run), doc["time"], doc["exit_status"], doc["reason"],
                   doc["n_lines"], doc["n_samples"], run, self._session[run]))
        self._sql("UPDATE runs SET status=?, reason=? WHERE id=?",
                  (doc["exit_status"], doc["reason"], run))
        self._stopped.append(run)

    def _close_open(self, run: int | str) -> None:
        if isinstance(run, str):  # a run id (from close)
            run = self._keys.get(run, -1)
        cur = self._open.pop(run, None)
        if cur is not None:
            self._sql("UPDATE attempts SET status='interrupted', n_samples=? WHERE run=? AND "
                      "line_id=? AND attempt=?", (cur.count, run, cur.line_id, cur.attempt))


def plan_lines(plan: dict[str, Any]) -> list[StoredLine]:
    """The lines of a plan dict, with the nominal normals of their targets."""
    import numpy as np

    source = getattr(plan, "source", None)  # a PlanDict: its plan's arrays
    if source is not None:
        return [StoredLine(line.id, line.tooth, line.flank or source.flank, len(line),
                           line.normals, line.role) for line in source.lines]
    return [
        StoredLine(line["id"], line.get("tooth", 0), line.get("flank") or plan["flank"],
                   len(line["targets"]), np.array([t["normal"] for t in line["targets"]]),
                   line.get("role", "measure"))
        for line in plan["lines"]
    ]
