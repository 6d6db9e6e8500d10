"""Runs copied from one store into another, row for row (``toothscan sync``: a machine's
SQLite store into the plant's PostgreSQL store; any backend into any other).

Each run is copied in one transaction of the destination (all its rows or none), so a sync
that is interrupted (a lost connection, a kill) leaves whole runs only and the next one goes
on where it stopped. A run already in the destination with the same stamp is up to date and
not copied again; one the source has continued since (a resumed session) is replaced whole;
one the destination has continued itself, or that is another run under the same id, is left
alone and reported. Runs still being written are left for the next sync.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from toothscan.acquisition.store.reader import StoreReader
from toothscan.acquisition.store.schema import Connection

CHILD_TABLES = ("lines", "targets", "sessions", "attempts", "samples", "faults")
"""A run's tables after ``runs``; every one starts with the column ``run``."""
RUN_COLUMNS = ("run_id", "created", "plan", "design_hash", "probe_radius", "operator", "part",
               "status", "reason", "member")


class Conflict(ValueError):
    """A run that must not be copied over (its reason is the message)."""


@dataclass
class SyncReport:
    """What a sync did: run ids copied (new), replaced (continued in the source), and left."""

    copied: list[str] = field(default_factory=list)
    replaced: list[str] = field(default_factory=list)
    up_to_date: int = 0
    running: list[str] = field(default_factory=list)
    refused: list[tuple[str, str]] = field(default_factory=list)


def sync_runs(source: StoreReader, dest: StoreReader,
              echo: Callable[[str], None] = lambda _: None) -> SyncReport:
    """Copy every run of ``source`` that ``dest`` lacks or holds an older copy of; ``echo``
    gets one line per run copied or left."""
    report = SyncReport()
    ours, theirs = source.stamps(), dest.stamps()
    for summary in source.runs():
        run_id, status = summary["run_id"], summary["status"]
        if status in ("running", "damaged"):
            report.running.append(run_id) if status == "running" else \
                report.refused.append((run_id, f"damaged: {summary.get('damaged', '')}"))
            echo(f"{run_id}: left: {'still running' if status == 'running' else 'damaged'}")
            continue
        if theirs.get(run_id) == ours[run_id]:
            report.up_to_date += 1
            continue
        try:
            n_samples = copy_run(source, dest, run_id, replace=run_id in theirs)
        except Conflict as exc:
            report.refused.append((run_id, str(exc)))
            echo(f"{run_id}: left: {exc}")
            continue
        (report.replaced if run_id in theirs else report.copied).append(run_id)
        echo(f"{run_id}: {'replaced' if run_id in theirs else 'copied'} ({status}, "
             f"{summary['n_lines']} lines, {n_samples} samples stored)")
    return report


def copy_run(source: StoreReader, dest: StoreReader, run_id: str, replace: bool) -> int:
    """Copy one run's rows in one transaction of ``dest``; returns the samples copied.
    Conflict if ``dest`` holds another run under this id or has continued this one."""
    src = source.db
    (key, *run_row), = src.query(f"SELECT id, {', '.join(RUN_COLUMNS)} FROM runs WHERE run_id=?",
                                 (run_id,))
    rows = {t: src.query(f"SELECT * FROM {t} WHERE run=?", (key,)) for t in CHILD_TABLES}
    db = dest.db
    with db.transaction() as conn, db.errors():
        if replace:
            dest_key = _replaceable(conn, run_id, run_row, rows["sessions"])
            for table in CHILD_TABLES:
                conn.execute(f"DELETE FROM {table} WHERE run=?", (dest_key,))
            conn.execute(f"UPDATE runs SET {', '.join(f'{c}=?' for c in RUN_COLUMNS)}"
                         " WHERE id=?", (*run_row, dest_key))
        else:
            dest_key = conn.execute(
                f"INSERT INTO runs ({', '.join(RUN_COLUMNS)}) VALUES "
                f"({','.join('?' * len(RUN_COLUMNS))}) RETURNING id", tuple(run_row)
            ).fetchone()[0]
        for table in CHILD_TABLES:
            if rows[table]:
                conn.insert(table, len(rows[table][0]),
                            ((dest_key, *row[1:]) for row in rows[table]))
    return len(rows["samples"])


def _replaceable(conn: Connection, run_id: str, run_row: list, sessions: list[tuple]) -> int:
    """The destination's key of ``run_id``, if its copy is an older copy of the same run."""
    (key, created, design_hash), = conn.execute(
        "SELECT id, created, design_hash FROM runs WHERE run_id=?", (run_id,)).fetchall()
    if (created, design_hash) != (run_row[1], run_row[3]):
        raise Conflict("the destination holds another run under this id")
    theirs = conn.execute("SELECT session, started, host, pid FROM sessions WHERE run=?"
                          " ORDER BY session", (key,)).fetchall()
    ours = sorted((s[1], s[3], s[5], s[6]) for s in sessions)  # session, started, host, pid
    if [tuple(s) for s in theirs] != ours[:len(theirs)]:
        raise Conflict("the destination has continued this run itself (another session)")
    return key
