"""The store's reader: run summaries, one run in full, committed lines, and replay.

Every listing is one query per table, whatever the number of runs; a run is shown as
``interrupted`` when its status is ``running`` but its writer is gone (the backend tells:
SQLite by the host and process id of the last session, PostgreSQL by the writer's lock).
"""

from __future__ import annotations

import json
import math
import struct
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

from toothscan.acquisition.checks import MAX_TIME
from toothscan.acquisition.store.schema import Database, unpack_plan
from toothscan.acquisition.store.writer import StoredLine
from toothscan.geometry.errors import BadInput

if TYPE_CHECKING:
    import numpy as np

REPLAY_CHUNK = 1000

SAMPLE_DTYPE = [("idx", "i4"), ("seq", "i8"), ("x", "f8"), ("y", "f8"), ("z", "f8")]
"""The fields of a line's samples (numpy structured array; numpy is imported where used,
so that listing runs does not load it)."""

# One row per run: the run, its line and fault counts, its committed lines and samples, and
# the host and process of its last session.
_SUMMARIES = """
SELECT r.id, r.run_id, r.created, r.operator, r.part, r.status, r.reason,
       (SELECT count(*) FROM lines l WHERE l.run = r.id),
       coalesce(c.n_lines, 0), CAST(coalesce(c.n_samples, 0) AS BIGINT),
       (SELECT count(*) FROM faults f WHERE f.run = r.id),
       s.host, s.pid, r.design_hash
FROM runs r
LEFT JOIN (SELECT run, count(*) AS n_lines, sum(n_samples) AS n_samples FROM attempts
           WHERE status = 'committed' GROUP BY run) c ON c.run = r.id
LEFT JOIN sessions s ON s.run = r.id
     AND s.session = (SELECT max(session) FROM sessions WHERE run = r.id)
{where}
ORDER BY r.created, r.id
"""

# Per run: its status, number of sessions and the last ``ord`` of its documents.
_STAMPS = """
SELECT r.run_id, r.status, s.n, s.last_start, s.last_stop, a.last, f.last
FROM runs r
LEFT JOIN (SELECT run, count(*) AS n, max(ord) AS last_start, max(stop_ord) AS last_stop
           FROM sessions GROUP BY run) s ON s.run = r.id
LEFT JOIN (SELECT run, max(ord) AS last FROM attempts GROUP BY run) a ON a.run = r.id
LEFT JOIN (SELECT run, max(ord) AS last FROM faults GROUP BY run) f ON f.run = r.id
{where}
"""


class StoreReader:
    """Read access to the runs of ``db``."""

    def __init__(self, db: Database) -> None:
        self.db = db

    @property
    def path(self) -> Path | str:
        """The store's file (SQLite) or its URL without password (PostgreSQL)."""
        return self.db.path

    @property
    def name(self) -> str:
        """The store as messages name it (never with a password)."""
        return self.db.name

    def resolve(self, ref: str) -> str:
        """The run id that ``ref`` names exactly or as a unique prefix."""
        pattern = ref.replace("\\", "\\\\").replace("%", "\\%").replace("_", "\\_") + "%"
        ids = [r[0] for r in self.db.query(
            "SELECT run_id FROM runs WHERE run_id=? OR run_id LIKE ? ESCAPE '\\'", (ref, pattern))]
        if ref in ids:
            return ref
        if len(ids) == 1:
            return ids[0]
        if not ids:
            raise BadInput(f"{self.name}: no run {ref!r}")
        raise BadInput(f"{self.name}: run {ref!r} is ambiguous ({', '.join(ids[:4])}, ...)")

    def has_run(self, run_id: str) -> bool:
        return bool(self.db.query("SELECT 1 FROM runs WHERE run_id=?", (run_id,)))

    def _run_key(self, run_id: str) -> int:
        rows = self.db.query("SELECT id FROM runs WHERE run_id=?", (run_id,))
        if not rows:
            raise BadInput(f"{self.name}: no run {run_id!r}")
        return rows[0][0]

    def status(self, run_id: str) -> str:
        """'running', 'interrupted' (its process died without a stop), 'damaged', or the exit
        status."""
        return self._summaries(run_id)[0]["status"]

    def runs(self) -> list[dict[str, Any]]:
        """One summary per run, oldest first; a run whose record does not make sense is listed
        with status 'damaged' and the reason (it never stops the listing of the others)."""
        return self._summaries()

    def _summaries(self, run_id: str | None = None) -> list[dict[str, Any]]:
        where, args = ("WHERE r.run_id = ?", (run_id,)) if run_id is not None else ("", ())
        rows = self.db.query(_SUMMARIES.format(where=where), args)
        if run_id is not None and not rows:
            raise BadInput(f"{self.name}: no run {run_id!r}")
        summaries = [_summary(row) for row in rows]
        running = [(row[0], row[11], row[12]) for row, s in zip(rows, summaries, strict=True)
                   if s["status"] == "running"]
        gone = self.db.interrupted(running)
        for row, summary in zip(rows, summaries, strict=True):
            if row[0] in gone and summary["status"] == "running":
                summary["status"] = "interrupted"
        return summaries

    def stamps(self, run_id: str | None = None) -> dict[str, str]:
        """Per run id, what its record holds in a few numbers (status, sessions, last
        document): it changes whenever the run does (a resumed session, a re-scanned line),
        so a copy or a result made from a run can be checked for being up to date."""
        return {run_id: f"{status}/{sessions}/{max(a or 0, b or 0, c or 0, d or 0)}"
                for run_id, status, sessions, a, b, c, d in self.db.query(
                    _STAMPS.format(where="" if run_id is None else "WHERE r.run_id = ?"),
                    () if run_id is None else (run_id,))}

    def run(self, run_id: str) -> dict[str, Any]:
        """Everything about one run except its samples: summary, plan, sessions, lines,
        faults and attempts. BadInput for a damaged run (naming what is wrong)."""
        run = self._run_key(run_id)
        summary = self._summaries(run_id)[0]
        if summary["status"] == "damaged":
            raise self._damaged(run_id, summary["damaged"])
        try:
            self._details(run, summary)
        except (ValueError, TypeError, KeyError, IndexError, struct.error) as exc:
            raise self._damaged(run_id, f"{type(exc).__name__}: {exc}") from None
        return summary

    def _damaged(self, run_id: str, why: str) -> BadInput:
        return BadInput(f"{self.name}: run {run_id} is damaged ({why[:200]})")

    def _details(self, run: int, summary: dict[str, Any]) -> None:
        (plan, design_hash, radius, member), = self.db.query(
            "SELECT plan, design_hash, probe_radius, member FROM runs WHERE id=?", (run,))
        summary.update(plan=None if plan is None else unpack_plan(plan),
                       design_hash=_text(design_hash, "design_hash"),
                       probe_radius=_radius(radius), member=_text(member, "member"))
        summary["sessions"] = [
            {"session": s, "started": _time(t0, "session start"),
             "instrument": _object(inst, "instrument"),
             "stopped": None if t1 is None else _time(t1, "session stop"),
             "exit_status": st, "reason": why}
            for s, t0, inst, t1, st, why in self.db.query(
                "SELECT session, started, instrument, stopped, exit_status, reason FROM sessions"
                " WHERE run=? ORDER BY session", (run,))]
        attempts = self.db.query(
            "SELECT line_id, attempt, started, ended, n_samples, status FROM attempts"
            " WHERE run=? ORDER BY ord", (run,))
        summary["lines"] = _lines(self.db.query(
            "SELECT line_id, tooth, flank, n_targets, role FROM lines WHERE run=? ORDER BY pos",
            (run,)), attempts)
        summary["faults"] = [
            {"line_id": lid, "kind": kind, "command": cmd, "detail": detail, "action": action,
             "time": _time(t, "fault time")}
            for lid, kind, cmd, detail, action, t in self.db.query(
                "SELECT line_id, kind, command, detail, action, time FROM faults WHERE run=?"
                " ORDER BY ord", (run,))]
        summary["attempts"] = [
            {"line_id": lid, "attempt": att, "started": t0, "ended": t1, "samples": n,
             "status": status} for lid, att, t0, t1, n, status in attempts]

    def committed_lines(self, run_id: str) -> Iterator[tuple[StoredLine, int, np.ndarray]]:
        """Per committed line in plan order: the line (with normals, if known), the attempt,
        and its samples (:data:`SAMPLE_DTYPE`) ordered by target index."""
        return self._guarded(run_id, self._committed_lines(run_id))

    def stored_lines(self, run_id: str) -> list[StoredLine]:
        """Every line of the run in plan order with its role and target normals (if known),
        without samples."""
        return list(self._guarded(run_id, (line for line, _ in self._lines(run_id, False))))

    def _guarded(self, run_id: str, items: Iterator[Any]) -> Iterator[Any]:
        """``items``, with a run that turns out damaged while read as BadInput."""
        if self.status(run_id) == "damaged":
            raise self._damaged(run_id, self._summaries(run_id)[0]["damaged"])
        try:
            yield from items
        except (ValueError, TypeError, KeyError, IndexError, struct.error) as exc:
            if isinstance(exc, BadInput):
                raise
            raise self._damaged(run_id, f"{type(exc).__name__}: {exc}") from None

    def _committed_lines(self, run_id: str) -> Iterator[tuple[StoredLine, int, np.ndarray]]:
        run = self._run_key(run_id)
        for line, attempt in self._lines(run_id, True):
            yield line, attempt, self._samples(run, line.line_id, attempt)

    def _lines(self, run_id: str, committed: bool) -> Iterator[tuple[StoredLine, int | None]]:
        """The run's lines (only those with a committed attempt, or all) and that attempt."""
        import numpy as np

        run = self._run_key(run_id)
        normals: dict[int, list[tuple[float, float, float]]] = {}
        for line_id, nx, ny, nz in self.db.query(
                "SELECT line_id, nx, ny, nz FROM targets WHERE run=? ORDER BY line_id, idx",
                (run,)):
            normals.setdefault(line_id, []).append((nx, ny, nz))
        join = "JOIN" if committed else "LEFT JOIN"
        for line_id, tooth, flank, n_targets, role, attempt in self.db.query(
                "SELECT l.line_id, l.tooth, l.flank, l.n_targets, l.role, a.attempt FROM lines l"
                f" {join} attempts a ON a.run=l.run AND a.line_id=l.line_id AND"
                " a.status='committed' WHERE l.run=? ORDER BY l.pos", (run,)):
            known = normals.get(line_id)
            yield StoredLine(line_id, tooth, flank, n_targets,
                             np.array(known, dtype=float) if known else None, role), attempt

    def _samples(self, run: int, line_id: int, attempt: int) -> np.ndarray:
        import numpy as np

        rows = self.db.query("SELECT idx, seq, x, y, z FROM samples WHERE run=? AND line_id=? "
                             "AND attempt=? ORDER BY idx", (run, line_id, attempt))
        return np.array(rows, dtype=SAMPLE_DTYPE)

    def replay(self, run_id: str) -> Iterator[tuple[str, dict[str, Any]]]:
        """The stored run as a document stream, in the order it was received.

        Each attempt's samples follow its ``line_start`` in chunks of ``REPLAY_CHUNK``; faults
        reported during a line follow that line.
        """
        return self._guarded(run_id, self._replay(run_id))

    def _replay(self, run_id: str) -> Iterator[tuple[str, dict[str, Any]]]:
        run = self._run_key(run_id)
        (plan, design_hash, radius, operator, part, member), = self.db.query(
            "SELECT plan, design_hash, probe_radius, operator, part, member FROM runs WHERE id=?",
            (run,))
        lines = {lid: (tooth, flank, n) for lid, tooth, flank, n in self.db.query(
            "SELECT line_id, tooth, flank, n_targets FROM lines WHERE run=?", (run,))}
        start = {"run_id": run_id, "plan": None if plan is None else unpack_plan(plan),
                 "design_hash": design_hash, "operator": operator, "part": json.loads(part),
                 "probe_radius": radius, "member": member}
        for _, kind, row in self._events(run):
            if kind == "start":
                yield "start", {**start, "time": row[2], "instrument": json.loads(row[3])}
            elif kind == "stop":
                yield "stop", {"run_id": run_id, "exit_status": row[5], "reason": row[6],
                               "time": row[4], "n_lines": row[7], "n_samples": row[8]}
            elif kind == "fault":
                yield "fault", {"run_id": run_id, "line_id": row[1], "kind": row[2],
                                "command": row[3], "detail": row[4], "action": row[5],
                                "time": row[6]}
            else:
                yield from self._replay_attempt(run, run_id, lines, row)

    def _events(self, run: int) -> list[tuple[int, str, tuple]]:
        """Sessions' starts and stops, attempts and faults, in the order they arrived."""
        events: list[tuple[int, str, tuple]] = []
        for row in self.db.query("SELECT ord, stop_ord, started, instrument, stopped,"
                                 " exit_status, reason, n_lines, n_samples FROM sessions"
                                 " WHERE run=?", (run,)):
            events.append((row[0], "start", row))
            if row[1] is not None:
                events.append((row[1], "stop", row))
        for row in self.db.query("SELECT ord, line_id, attempt, started, ended, n_samples,"
                                 " status FROM attempts WHERE run=?", (run,)):
            events.append((row[0], "line", row))
        for row in self.db.query("SELECT ord, line_id, kind, command, detail, action, time"
                                 " FROM faults WHERE run=?", (run,)):
            events.append((row[0], "fault", row))
        return sorted(events, key=lambda e: e[0])

    def _replay_attempt(self, run: int, run_id: str, lines: dict[int, tuple],
                        row: tuple) -> Iterator[tuple[str, dict[str, Any]]]:
        import numpy as np

        _, line_id, attempt, started, ended, n_samples, status = row
        tooth, flank, n_targets = lines.get(line_id, (0, "", 0))
        key = {"run_id": run_id, "line_id": line_id, "attempt": attempt}
        yield "line_start", {**key, "tooth": tooth, "flank": flank, "n_targets": n_targets,
                             "time": started}
        samples = self._samples(run, line_id, attempt)
        for k in range(0, len(samples), REPLAY_CHUNK):
            chunk = samples[k:k + REPLAY_CHUNK]
            yield "samples", {**key, "seq": chunk["seq"].copy(), "index": chunk["idx"].copy(),
                              "xyz": np.column_stack([chunk["x"], chunk["y"], chunk["z"]])}
        if status in ("committed", "superseded"):
            yield "line_end", {**key, "n_samples": n_samples, "time": ended}


def _lines(rows: list[tuple], attempts: list[tuple]) -> list[dict[str, Any]]:
    """Per line in plan order: its attempts, and the attempt and samples it committed."""
    count: dict[int, int] = {}
    committed: dict[int, tuple[int, int]] = {}
    for line_id, attempt, _, _, n_samples, status in attempts:
        count[line_id] = count.get(line_id, 0) + 1
        if status == "committed":
            committed[line_id] = (attempt, n_samples)
    return [{"line_id": lid, "tooth": tooth, "flank": flank, "n_targets": n, "role": role,
             "attempts": count.get(lid, 0), "committed": committed.get(lid, (None, None))[0],
             "n_samples": committed.get(lid, (None, None))[1]}
            for lid, tooth, flank, n, role in rows]


STATUSES = ("running", "success", "abort", "fail")


def _summary(row: tuple) -> dict[str, Any]:
    """The summary of one run from its row of the listing; 'damaged' (with the reason) when
    the row does not make sense."""
    (_, rid, created, operator, part, status, reason, planned, lines, samples, faults, host,
     pid, design_hash) = row
    out = {"run_id": str(rid), "created": None, "operator": "", "part": {}, "status": status,
           "design_hash": design_hash if isinstance(design_hash, str) else "",
           "reason": reason if isinstance(reason, str) else "", "n_lines_planned": planned,
           "n_lines": lines, "n_samples": samples, "n_faults": faults}
    try:
        out["created"] = _time(created, "start time")
        out["operator"] = _text(operator, "operator")
        out["part"] = _object(part, "part")
        if status not in STATUSES:
            raise ValueError(f"status {str(status)[:20]!r} is not one of {', '.join(STATUSES)}")
        if host is None:
            raise ValueError("no session: the start of the run was never recorded")
    except ValueError as exc:
        out.update(status="damaged", damaged=str(exc), reason=f"damaged: {exc}")
        return out
    return out


def _time(value: Any, what: str) -> float:
    if isinstance(value, int | float) and not isinstance(value, bool) and \
            math.isfinite(value) and 0 <= value <= MAX_TIME:
        return float(value)
    raise ValueError(f"{what} {str(value)[:20]!r} is not a time")


def _radius(value: Any) -> float:
    if isinstance(value, int | float) and math.isfinite(value) and value > 0:
        return float(value)
    raise ValueError(f"probe radius {str(value)[:20]!r} is not a number of mm > 0")


def _text(value: Any, what: str) -> str:
    if isinstance(value, str):
        return value
    raise ValueError(f"{what} {str(value)[:20]!r} is not text")


def _object(text: Any, what: str) -> dict[str, Any]:
    try:
        value = json.loads(text)
    except (TypeError, ValueError, RecursionError):
        value = None
    if not isinstance(value, dict):
        raise ValueError(f"{what} {str(text)[:20]!r} is not a JSON object")
    return value
