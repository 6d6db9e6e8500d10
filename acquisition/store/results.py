"""Results of reprocessing kept beside the runs (the ``results`` table, schema 2).

One row per run and reconstruction version (a stable identifier of the code and options
that built it, chosen by whoever reprocesses): the run's ``stamp`` when it was read
(:meth:`StoreReader.stamps`, so a result of a run that changed since is stale), where and
when it was made, and its parts as JSON text (per rebuilt tooth and flank: the folder, the
summary and the model document, exactly as the files hold them). The store only keeps the
text: what is in it is the reprocessing's business.
"""

from __future__ import annotations

import json
import time
from typing import Any, NamedTuple

from toothscan.acquisition.store.reader import StoreReader
from toothscan.acquisition.store.schema import this_host


class StoredResult(NamedTuple):
    """A result as stored."""

    run_id: str
    version: str
    stamp: str
    created: float
    host: str
    parts: list[dict[str, Any]]


def result_stamps(store: StoreReader, version: str) -> dict[str, str]:
    """Per run id, the stamp of its result of ``version`` (runs without one are absent)."""
    return dict(store.db.query(
        "SELECT r.run_id, x.stamp FROM results x JOIN runs r ON r.id = x.run"
        " WHERE x.version = ?", (version,)))


def get_result(store: StoreReader, run_id: str, version: str) -> StoredResult | None:
    rows = store.db.query(
        "SELECT x.stamp, x.created, x.host, x.parts FROM results x JOIN runs r ON r.id = x.run"
        " WHERE r.run_id = ? AND x.version = ?", (run_id, version))
    if not rows:
        return None
    stamp, created, host, parts = rows[0]
    return StoredResult(run_id, version, stamp, created, host, json.loads(parts))


def put_result(store: StoreReader, run_id: str, version: str, stamp: str,
               parts: list[dict[str, Any]], host: str | None = None) -> None:
    """Store (or replace) the result of ``run_id`` for ``version``, in one transaction."""
    text = json.dumps(parts, separators=(",", ":"))
    db = store.db
    with db.transaction() as conn, db.errors():
        (run,), = conn.execute("SELECT id FROM runs WHERE run_id=?", (run_id,)).fetchall()
        conn.execute("INSERT INTO results (run, version, stamp, created, host, parts)"
                     " VALUES (?,?,?,?,?,?) ON CONFLICT (run, version) DO UPDATE SET"
                     " stamp=excluded.stamp, created=excluded.created, host=excluded.host,"
                     " parts=excluded.parts",
                     (run, version, stamp, time.time(), host or this_host(), text))
