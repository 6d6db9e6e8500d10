"""The SQLite run store: a document-stream sink that keeps every run durably (docs/run-store.md).

One database file holds many runs. WAL mode; the store commits at every ``line_end`` (and at
``start`` and ``stop``), so a crash of the process loses at most the line in flight
(``synchronous=NORMAL``; ``FULL`` also survives a power loss, at one fsync per line). Every
attempt's samples are kept; ``attempts.status`` marks the committed attempt of each line.
"""

from __future__ import annotations

import base64
import json
import os
import socket
import sqlite3
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from itertools import repeat
from pathlib import Path
from typing import Any

import numpy as np

from toothscan.acquisition.documents import samples_arrays
from toothscan.geometry.errors import BadInput

APPLICATION_ID = 0x54534331  # "TSC1"
SCHEMA_VERSION = 1
REPLAY_CHUNK = 1000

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

_PACKED = ("point", "normal", "probe_centre", "face", "profile")


def pack_plan(plan: dict[str, Any]) -> str:
    """The plan as stored in ``runs.plan``: plan JSON whose target arrays are packed as
    base64 little-endian float64 (bit-exact; JSON float text of a 17 x 31 plan costs ~5 ms,
    which is most of what the store adds to a delay-free scan)."""
    lines = []
    for line in plan["lines"]:
        packed = {k: v for k, v in line.items() if k != "targets"}
        targets = line["targets"]
        packed["packed_targets"] = {
            key: base64.b64encode(np.asarray([t[key] for t in targets], "<f8").tobytes()
                                  ).decode("ascii") for key in _PACKED}
        packed["n_targets"] = len(targets)
        lines.append(packed)
    return json.dumps({**plan, "lines": lines}, separators=(",", ":"))


def unpack_plan(text: str) -> dict[str, Any]:
    """The plan dict (docs/plan-format.md) from ``runs.plan`` (packed or plain JSON)."""
    plan = json.loads(text)
    for line in plan["lines"]:
        packed = line.pop("packed_targets", None)
        if packed is None:
            continue
        n = line.pop("n_targets")
        cols = {key: np.frombuffer(base64.b64decode(packed[key]), "<f8") for key in _PACKED}
        vec = {key: cols[key].reshape(n, 3).tolist() for key in _PACKED[:3]}
        line["targets"] = [
            {"point": p, "normal": nv, "probe_centre": c, "face": f, "profile": q}
            for p, nv, c, f, q in zip(vec["point"], vec["normal"], vec["probe_centre"],
                                      cols["face"].tolist(), cols["profile"].tolist(),
                                      strict=True)]
    return plan


@dataclass
class LineInfo:
    """A line of a run as the store knows it: its place, and the normals of its targets."""

    line_id: int
    tooth: int
    flank: str
    n_targets: int
    normals: np.ndarray | None = None


@dataclass
class ResumeState:
    """What a resumed run starts from: committed lines and the next attempt number per line."""

    done: set[int] = field(default_factory=set)
    next_attempt: dict[int, int] = field(default_factory=dict)
    n_samples: int = 0


@dataclass
class _Open:
    """The attempt currently receiving samples."""

    line_id: int
    attempt: int
    count: int = 0


class RunStore:
    """A toothscan run store in one SQLite file; call it as a subscriber ``(name, doc)``."""

    def __init__(self, path: str | Path, create: bool = True,
                 synchronous: str = "NORMAL") -> None:
        self.path = Path(path)
        if not create and not self.path.exists():
            raise BadInput(f"{self.path}: no such run store")
        if synchronous not in ("NORMAL", "FULL"):
            raise ValueError(f"synchronous={synchronous!r}: expected 'NORMAL' or 'FULL'")
        with self._errors():
            self._db = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False)
        try:
            with self._errors():
                self._check_or_create(create)
                self._db.execute("PRAGMA journal_mode=WAL")
                self._db.execute(f"PRAGMA synchronous={synchronous}")
        except BadInput:
            self._db.close()
            raise
        self._lock = threading.RLock()
        self._keys: dict[str, int] = {}
        self._ord: dict[int, int] = {}
        self._session: dict[int, int] = {}
        self._open: dict[int, _Open] = {}
        self._deferred = False

    # ---- opening -------------------------------------------------------------------------

    @contextmanager
    def _errors(self) -> Iterator[None]:
        try:
            yield
        except sqlite3.DatabaseError as exc:
            raise BadInput(f"{self.path}: not a usable toothscan run store ({exc})") from None

    def _check_or_create(self, create: bool) -> None:
        app_id = self._db.execute("PRAGMA application_id").fetchone()[0]
        n_tables = self._db.execute("SELECT count(*) FROM sqlite_master").fetchone()[0]
        if app_id == 0 and n_tables == 0 and create:
            self._db.executescript(
                f"BEGIN; {SCHEMA} PRAGMA application_id={APPLICATION_ID}; "
                f"PRAGMA user_version={SCHEMA_VERSION}; COMMIT;"
            )
            return
        if app_id != APPLICATION_ID:
            raise BadInput(f"{self.path}: not a toothscan run store (SQLite application id "
                           f"{app_id:#x})")
        version = self._db.execute("PRAGMA user_version").fetchone()[0]
        if version != SCHEMA_VERSION:
            raise BadInput(f"{self.path}: run store schema version {version} is not supported "
                           f"(expected {SCHEMA_VERSION})")
        self._db.execute("SELECT count(*) FROM runs").fetchone()

    def close(self) -> None:
        """Commit what was received (an attempt in flight becomes 'interrupted') and close."""
        with self._lock:
            for run in list(self._open):
                self._close_open(run)
            if self._db.in_transaction:
                self._db.commit()
            self._db.close()

    def __enter__(self) -> RunStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @contextmanager
    def deferred(self) -> Iterator[None]:
        """Write everything inside one transaction (for import): all or nothing."""
        with self._lock:
            self._deferred = True
            try:
                self._begin()
                yield
            except BaseException:
                self._db.rollback()
                raise
            else:
                self._db.commit()
            finally:
                self._deferred = False

    # ---- the subscriber ------------------------------------------------------------------

    def __call__(self, name: str, doc: dict[str, Any]) -> None:
        with self._lock:
            self._begin()
            getattr(self, f"_on_{name}")(doc)

    def _begin(self) -> None:
        if not self._db.in_transaction:
            self._db.execute("BEGIN")

    def _commit(self) -> None:
        if not self._deferred:
            self._db.commit()

    def _next_ord(self, run: int) -> int:
        self._ord[run] += 1
        return self._ord[run]

    def _key(self, run_id: str) -> int:
        if run_id not in self._keys:
            raise ValueError(f"run {run_id} has no start document in this stream")
        return self._keys[run_id]

    def _on_start(self, doc: dict[str, Any]) -> None:
        row = self._db.execute("SELECT id, status FROM runs WHERE run_id=?",
                               (doc["run_id"],)).fetchone()
        if row is None:
            run = self._db.execute(
                "INSERT INTO runs (run_id, created, plan, design_hash, probe_radius, operator,"
                " part, status) VALUES (?,?,?,?,?,?,?, 'running')",
                (doc["run_id"], doc["time"], None if doc["plan"] is None else pack_plan(
                    doc["plan"]), doc["design_hash"], doc["probe_radius"], doc["operator"],
                 json.dumps(doc["part"])),
            ).lastrowid
            if doc["plan"] is not None:
                self._declare(run, plan_lines(doc["plan"]))
            session = 1
            self._ord[run] = 0
        else:
            run, status = row
            if status == "success":
                raise ValueError(f"run {doc['run_id']} is complete: it cannot be resumed")
            session = self._db.execute("SELECT max(session) FROM sessions WHERE run=?",
                                       (run,)).fetchone()[0] + 1
            self._ord[run] = max(
                self._db.execute(f"SELECT coalesce(max({col}), 0) FROM {table} WHERE run=?",
                                 (run,)).fetchone()[0]
                for table, col in (("sessions", "ord"), ("sessions", "stop_ord"),
                                   ("attempts", "ord"), ("faults", "ord"))
            )
            self._db.execute("UPDATE runs SET status='running', reason='' WHERE id=?", (run,))
        self._keys[doc["run_id"]] = run
        self._session[run] = session
        self._db.execute(
            "INSERT INTO sessions (run, session, ord, started, instrument, host, pid)"
            " VALUES (?,?,?,?,?,?,?)",
            (run, session, self._next_ord(run), doc["time"], json.dumps(doc["instrument"]),
             socket.gethostname(), os.getpid()),
        )
        self._commit()

    def declare_lines(self, run_id: str, lines: list[LineInfo]) -> None:
        """Record the lines of a run that has no plan (an imported CSV)."""
        with self._lock:
            self._begin()
            self._declare(self._key(run_id), lines)
            self._commit()

    def _declare(self, run: int, lines: list[LineInfo]) -> None:
        self._db.executemany(
            "INSERT INTO lines VALUES (?,?,?,?,?,?)",
            [(run, li.line_id, pos, li.tooth, li.flank, li.n_targets)
             for pos, li in enumerate(lines)],
        )
        for li in lines:
            if li.normals is not None:
                self._db.executemany(
                    "INSERT INTO targets VALUES (?,?,?,?,?,?)",
                    zip(repeat(run), repeat(li.line_id), range(len(li.normals)),
                        *np.asarray(li.normals, dtype=float).T.tolist(), strict=False),
                )

    def _on_line_start(self, doc: dict[str, Any]) -> None:
        run = self._key(doc["run_id"])
        self._close_open(run)
        self._db.execute(
            "INSERT INTO attempts (run, line_id, attempt, ord, session, started, status)"
            " VALUES (?,?,?,?,?,?, 'open')",
            (run, doc["line_id"], doc["attempt"], self._next_ord(run), self._session[run],
             doc["time"]),
        )
        self._open[run] = _Open(doc["line_id"], doc["attempt"])

    def _current(self, doc: dict[str, Any]) -> tuple[int, _Open]:
        run = self._key(doc["run_id"])
        cur = self._open.get(run)
        if cur is None or (cur.line_id, cur.attempt) != (doc["line_id"], doc["attempt"]):
            raise ValueError(f"{doc['run_id']}: line {doc['line_id']} attempt {doc['attempt']}"
                             " was not started")
        return run, cur

    def _on_samples(self, doc: dict[str, Any]) -> None:
        run, cur = self._current(doc)
        seq, index, xyz = samples_arrays(doc)
        self._db.executemany(
            "INSERT INTO samples VALUES (?,?,?,?,?,?,?,?)",
            zip(repeat(run), repeat(cur.line_id), repeat(cur.attempt), index.tolist(),
                seq.tolist(), *xyz.T.tolist(), strict=False),
        )
        cur.count += len(seq)

    def _on_line_end(self, doc: dict[str, Any]) -> None:
        run, cur = self._current(doc)
        if doc["n_samples"] != cur.count:
            raise ValueError(f"{doc['run_id']}: line {cur.line_id} attempt {cur.attempt} ends "
                             f"with n_samples={doc['n_samples']} but {cur.count} were received")
        self._db.execute("UPDATE attempts SET status='superseded' WHERE run=? AND line_id=?"
                         " AND status='committed'", (run, cur.line_id))
        self._db.execute(
            "UPDATE attempts SET status='committed', ended=?, n_samples=? WHERE run=? AND "
            "line_id=? AND attempt=?", (doc["time"], cur.count, run, cur.line_id, cur.attempt))
        del self._open[run]
        self._commit()

    def _on_fault(self, doc: dict[str, Any]) -> None:
        run = self._key(doc["run_id"])
        self._db.execute(
            "INSERT INTO faults VALUES (?,?,?,?,?,?,?,?)",
            (run, self._next_ord(run), doc["line_id"], doc["kind"], doc["command"],
             doc["detail"], doc["action"], doc["time"]),
        )

    def _on_stop(self, doc: dict[str, Any]) -> None:
        run = self._key(doc["run_id"])
        self._close_open(run)
        self._db.execute(
            "UPDATE sessions SET stop_ord=?, stopped=?, exit_status=?, reason=?, n_lines=?,"
            " n_samples=? WHERE run=? AND session=?",
            (self._next_ord(run), doc["time"], doc["exit_status"], doc["reason"],
             doc["n_lines"], doc["n_samples"], run, self._session[run]),
        )
        self._db.execute("UPDATE runs SET status=?, reason=? WHERE id=?",
                         (doc["exit_status"], doc["reason"], run))
        self._commit()

    def _close_open(self, run: int) -> None:
        cur = self._open.pop(run, None)
        if cur is not None:
            self._db.execute(
                "UPDATE attempts SET status='interrupted', n_samples=? WHERE run=? AND "
                "line_id=? AND attempt=?", (cur.count, run, cur.line_id, cur.attempt))

    # ---- reading -------------------------------------------------------------------------

    def _query(self, sql: str, args: tuple = ()) -> list[tuple]:
        with self._lock, self._errors():
            return self._db.execute(sql, args).fetchall()

    def resolve(self, ref: str) -> str:
        """The run id that ``ref`` names exactly or as a unique prefix."""
        rows = self._query("SELECT run_id FROM runs WHERE run_id=? OR run_id LIKE ? ESCAPE '\\'",
                           (ref, ref.replace("\\", "\\\\").replace("%", "\\%")
                            .replace("_", "\\_") + "%"))
        ids = [r[0] for r in rows]
        if ref in ids:
            return ref
        if len(ids) == 1:
            return ids[0]
        if not ids:
            raise BadInput(f"{self.path}: no run {ref!r}")
        raise BadInput(f"{self.path}: run {ref!r} is ambiguous ({', '.join(ids[:4])}, ...)")

    def has_run(self, run_id: str) -> bool:
        return bool(self._query("SELECT 1 FROM runs WHERE run_id=?", (run_id,)))

    def _run_key(self, run_id: str) -> int:
        rows = self._query("SELECT id FROM runs WHERE run_id=?", (run_id,))
        if not rows:
            raise BadInput(f"{self.path}: no run {run_id!r}")
        return rows[0][0]

    def status(self, run_id: str) -> str:
        """'running', 'interrupted' (its process died without a stop), or the exit status."""
        run = self._run_key(run_id)
        status = self._query("SELECT status FROM runs WHERE id=?", (run,))[0][0]
        if status != "running":
            return status
        host, pid = self._query("SELECT host, pid FROM sessions WHERE run=? ORDER BY session "
                                "DESC LIMIT 1", (run,))[0]
        if host == socket.gethostname() and not _alive(pid):
            return "interrupted"
        return status

    def runs(self) -> list[dict[str, Any]]:
        """One summary per run, oldest first."""
        rows = self._query(
            "SELECT r.run_id, r.created, r.operator, r.part, r.reason,"
            " (SELECT count(*) FROM lines l WHERE l.run=r.id),"
            " (SELECT count(*) FROM attempts a WHERE a.run=r.id AND a.status='committed'),"
            " (SELECT coalesce(sum(n_samples), 0) FROM attempts a WHERE a.run=r.id"
            "  AND a.status='committed'),"
            " (SELECT count(*) FROM faults f WHERE f.run=r.id)"
            " FROM runs r ORDER BY r.created, r.id")
        return [
            {"run_id": run_id, "created": created, "operator": operator,
             "part": json.loads(part), "status": self.status(run_id), "reason": reason,
             "n_lines_planned": planned, "n_lines": lines, "n_samples": samples,
             "n_faults": faults}
            for run_id, created, operator, part, reason, planned, lines, samples, faults in rows
        ]

    def run(self, run_id: str) -> dict[str, Any]:
        """Everything about one run except its samples: summary, sessions, lines, faults."""
        run = self._run_key(run_id)
        summary = next(r for r in self.runs() if r["run_id"] == run_id)
        plan, design_hash, radius = self._query(
            "SELECT plan, design_hash, probe_radius FROM runs WHERE id=?", (run,))[0]
        summary["plan"] = None if plan is None else unpack_plan(plan)
        summary["design_hash"] = design_hash
        summary["probe_radius"] = radius
        summary["sessions"] = [
            {"session": s, "started": t0, "instrument": json.loads(inst), "stopped": t1,
             "exit_status": st, "reason": why}
            for s, t0, inst, t1, st, why in self._query(
                "SELECT session, started, instrument, stopped, exit_status, reason FROM sessions"
                " WHERE run=? ORDER BY session", (run,))
        ]
        summary["lines"] = [
            {"line_id": lid, "tooth": tooth, "flank": flank, "n_targets": n, "attempts": na,
             "committed": ca, "n_samples": ns}
            for lid, tooth, flank, n, na, ca, ns in self._query(
                "SELECT l.line_id, l.tooth, l.flank, l.n_targets,"
                " (SELECT count(*) FROM attempts a WHERE a.run=l.run AND a.line_id=l.line_id),"
                " (SELECT attempt FROM attempts a WHERE a.run=l.run AND a.line_id=l.line_id"
                "  AND a.status='committed'),"
                " (SELECT n_samples FROM attempts a WHERE a.run=l.run AND a.line_id=l.line_id"
                "  AND a.status='committed')"
                " FROM lines l WHERE l.run=? ORDER BY l.pos", (run,))
        ]
        summary["faults"] = [
            {"line_id": lid, "kind": kind, "command": cmd, "detail": detail, "action": action,
             "time": t}
            for lid, kind, cmd, detail, action, t in self._query(
                "SELECT line_id, kind, command, detail, action, time FROM faults WHERE run=?"
                " ORDER BY ord", (run,))
        ]
        summary["attempts"] = [
            {"line_id": lid, "attempt": att, "started": t0, "ended": t1, "samples": n,
             "status": status}
            for lid, att, t0, t1, n, status in self._query(
                "SELECT line_id, attempt, started, ended, n_samples, status FROM attempts"
                " WHERE run=? ORDER BY ord", (run,))
        ]
        return summary

    def resume_state(self, run_id: str) -> ResumeState:
        """Committed lines, next attempt numbers and committed samples of a run."""
        run = self._run_key(run_id)
        state = ResumeState()
        for line_id, last, committed, n in self._query(
            "SELECT line_id, max(attempt), max(status='committed'),"
            " sum(CASE WHEN status='committed' THEN n_samples ELSE 0 END)"
            " FROM attempts WHERE run=? GROUP BY line_id", (run,)
        ):
            state.next_attempt[line_id] = last + 1
            if committed:
                state.done.add(line_id)
                state.n_samples += n
        return state

    def committed_lines(self, run_id: str) -> Iterator[tuple[LineInfo, int, np.ndarray]]:
        """Per committed line in plan order: its info (with normals, if known), the attempt,
        and the samples as a structured array (idx, seq, x, y, z) ordered by target index."""
        run = self._run_key(run_id)
        lines = self._query(
            "SELECT l.line_id, l.tooth, l.flank, l.n_targets, a.attempt FROM lines l JOIN "
            "attempts a ON a.run=l.run AND a.line_id=l.line_id AND a.status='committed' "
            "WHERE l.run=? ORDER BY l.pos", (run,))
        for line_id, tooth, flank, n_targets, attempt in lines:
            normals = self._query("SELECT nx, ny, nz FROM targets WHERE run=? AND line_id=? "
                                  "ORDER BY idx", (run, line_id))
            info = LineInfo(line_id, tooth, flank, n_targets,
                            np.array(normals, dtype=float) if normals else None)
            yield info, attempt, self._samples(run, line_id, attempt)

    def _samples(self, run: int, line_id: int, attempt: int) -> np.ndarray:
        rows = self._query("SELECT idx, seq, x, y, z FROM samples WHERE run=? AND line_id=? "
                           "AND attempt=? ORDER BY idx", (run, line_id, attempt))
        return np.array(rows, dtype=[("idx", "i4"), ("seq", "i8"), ("x", "f8"), ("y", "f8"),
                                     ("z", "f8")])

    def replay(self, run_id: str) -> Iterator[tuple[str, dict[str, Any]]]:
        """The stored run as a document stream, in the order it was received.

        Each attempt's samples follow its ``line_start`` in chunks of ``REPLAY_CHUNK``; faults
        reported during a line follow that line.
        """
        run = self._run_key(run_id)
        (plan, design_hash, radius, operator, part), = self._query(
            "SELECT plan, design_hash, probe_radius, operator, part FROM runs WHERE id=?",
            (run,))
        lines = {lid: (tooth, flank, n) for lid, tooth, flank, n in self._query(
            "SELECT line_id, tooth, flank, n_targets FROM lines WHERE run=?", (run,))}
        events: list[tuple[int, str, tuple]] = []
        for row in self._query("SELECT ord, stop_ord, started, instrument, stopped, exit_status,"
                               " reason, n_lines, n_samples FROM sessions WHERE run=?", (run,)):
            events.append((row[0], "start", row))
            if row[1] is not None:
                events.append((row[1], "stop", row))
        for row in self._query("SELECT ord, line_id, attempt, started, ended, n_samples, status"
                               " FROM attempts WHERE run=?", (run,)):
            events.append((row[0], "line", row))
        for row in self._query("SELECT ord, line_id, kind, command, detail, action, time FROM "
                               "faults WHERE run=?", (run,)):
            events.append((row[0], "fault", row))
        plan_dict = None if plan is None else unpack_plan(plan)
        for _, kind, row in sorted(events, key=lambda e: e[0]):
            if kind == "start":
                yield "start", {"run_id": run_id, "time": row[2], "plan": plan_dict,
                                "design_hash": design_hash, "instrument": json.loads(row[3]),
                                "operator": operator, "part": json.loads(part),
                                "probe_radius": radius}
            elif kind == "stop":
                yield "stop", {"run_id": run_id, "exit_status": row[5], "reason": row[6],
                               "time": row[4], "n_lines": row[7], "n_samples": row[8]}
            elif kind == "fault":
                yield "fault", {"run_id": run_id, "line_id": row[1], "kind": row[2],
                                "command": row[3], "detail": row[4], "action": row[5],
                                "time": row[6]}
            else:
                yield from self._replay_attempt(run, run_id, lines, row)

    def _replay_attempt(self, run: int, run_id: str, lines: dict[int, tuple],
                        row: tuple) -> Iterator[tuple[str, dict[str, Any]]]:
        _, line_id, attempt, started, ended, n_samples, status = row
        tooth, flank, n_targets = lines.get(line_id, (0, "", 0))
        key = {"run_id": run_id, "line_id": line_id, "attempt": attempt}
        yield "line_start", {"run_id": run_id, "line_id": line_id, "tooth": tooth,
                             "flank": flank, "n_targets": n_targets, "attempt": attempt,
                             "time": started}
        samples = self._samples(run, line_id, attempt)
        for k in range(0, len(samples), REPLAY_CHUNK):
            chunk = samples[k:k + REPLAY_CHUNK]
            yield "samples", {**key, "seq": chunk["seq"].copy(), "index": chunk["idx"].copy(),
                              "xyz": np.column_stack([chunk["x"], chunk["y"], chunk["z"]])}
        if status in ("committed", "superseded"):
            yield "line_end", {**key, "n_samples": n_samples, "time": ended}


def plan_lines(plan: dict[str, Any]) -> list[LineInfo]:
    """The lines of a plan dict, with the nominal normals of their targets."""
    return [
        LineInfo(line["id"], line.get("tooth", 0), line.get("flank") or plan["flank"],
                 len(line["targets"]), np.array([t["normal"] for t in line["targets"]]))
        for line in plan["lines"]
    ]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
