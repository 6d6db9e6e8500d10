"""The plant run store (docs/plant.md): scanners writing into one PostgreSQL store at once,
the schema commands (``db init|upgrade|status``) and their messages, ``sync`` from a
machine's SQLite store, and the refusals (unreachable server, wrong password, another schema
version) that write nothing. Subprocesses where processes are what is tested."""

from __future__ import annotations

import signal
import sqlite3
import subprocess
import sys
import time
from contextlib import closing

from tests.acquisition.helpers import ROOT, ScriptedInstrument, cli, flat_plan, sim_url, toothscan
from tests.acquisition.test_sim_cli import start_scan
from toothscan.acquisition.store import RunStore
from toothscan.acquisition.store.schema import SCHEMA_VERSION
from toothscan.geometry.plan import ScanPlan
from toothscan.run import run_scan

SCANNERS = 4


def _samples(target: str) -> list[tuple]:
    with RunStore(target, create=False) as store:
        return store.db.query("SELECT r.run_id, s.line_id, s.idx, s.seq FROM samples s JOIN"
                              " runs r ON r.id = s.run ORDER BY r.run_id, s.seq")


def test_four_scanners_into_one_store_at_once(sim_plan, design_path, pg_url):
    """Four processes on a new database (they race to create the schema): four complete runs
    with distinct ids, each sample exactly once, and their sessions overlap in time."""
    procs = [start_scan(sim_plan, sim_url(design_path, accel=8, seed=k), pg_url)
             for k in range(SCANNERS)]
    outputs = [proc.communicate(timeout=120) for proc in procs]
    assert [proc.returncode for proc in procs] == [0] * SCANNERS, outputs
    run_ids = [out.split("\n")[0] for out, _ in outputs]
    assert len(set(run_ids)) == SCANNERS
    plan = ScanPlan.load(sim_plan)
    want = sorted((line.id, j) for line in plan.lines for j in range(len(line)))
    rows = _samples(pg_url)
    for run_id in run_ids:
        mine = [r[1:] for r in rows if r[0] == run_id]
        assert sorted((line, idx) for line, idx, _ in mine) == want
        assert [seq for _, _, seq in mine] == list(range(plan.n_targets))
    assert len(rows) == SCANNERS * plan.n_targets
    with RunStore(pg_url, create=False) as store:
        runs = store.runs()
        spans = [(s["started"], s["stopped"]) for r in runs
                 for s in store.run(r["run_id"])["sessions"]]
    assert sorted(r["run_id"] for r in runs) == sorted(run_ids)
    assert {(r["status"], r["n_lines"], r["n_samples"]) for r in runs} == {
        ("success", len(plan.lines), plan.n_targets)}
    assert max(a for a, _ in spans) < min(b for _, b in spans), "the scans did not overlap"
    listing = toothscan("runs", "--db", pg_url)
    assert listing.returncode == 0 and all(r in listing.stdout for r in run_ids)
    assert listing.stdout.count(f"{len(plan.lines)}/{len(plan.lines)}") == SCANNERS


# ---- the schema: db init | upgrade | status, and another version's store -----------------

def test_db_init_and_status_on_both_backends(store_target, capsys):
    code, out, _ = cli(capsys, "db", "init", "--db", store_target)
    assert code == 0 and f"new run store, schema version {SCHEMA_VERSION}" in out
    code, out, _ = cli(capsys, "db", "init", "--db", store_target)
    assert code == 0 and "already a run store" in out
    code, out, _ = cli(capsys, "db", "status", "--db", store_target)
    kind = "postgresql" if "://" in store_target else "sqlite"
    assert code == 0 and f"{kind} run store, schema version {SCHEMA_VERSION} (this" in out
    assert "0 runs" in out and "version 1: runs, sessions" in out
    assert "version 2: schema version table" in out
    code, out, _ = cli(capsys, "db", "upgrade", "--db", store_target)
    assert code == 0 and "up to date" in out


def test_an_empty_postgresql_database_is_named_as_such(pg_url, capsys):
    code, out, _ = cli(capsys, "db", "status", "--db", pg_url)
    assert code == 0 and "an empty database, not a run store yet" in out
    code, _, err = cli(capsys, "runs", "--db", pg_url)
    assert code == 2 and "db init" in err and len(err.strip().splitlines()) == 1


def _version_1_store(path) -> str:
    """A store as toothscan wrote it before schema 2 (no version table, no results), with
    one run."""
    with RunStore(path) as store:
        run_id = run_scan(flat_plan(n_lines=3), ScriptedInstrument(), store,
                          progress=False).run_id
    with closing(sqlite3.connect(path)) as con:
        con.executescript("DROP TABLE results; DROP TABLE toothscan_schema; "
                          "ALTER TABLE runs DROP COLUMN member; "
                          "ALTER TABLE lines DROP COLUMN role; PRAGMA user_version=1;")
    return run_id


def test_an_older_store_is_refused_until_upgraded(tmp_path, capsys):
    path = tmp_path / "old.db"
    run_id = _version_1_store(path)
    capsys.readouterr()
    code, _, err = cli(capsys, "runs", "--db", str(path))
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "schema version 1 is older than this toothscan's (2)" in err and "db upgrade" in err
    code, out, _ = cli(capsys, "db", "upgrade", "--db", str(path))
    assert code == 0 and "upgraded from schema version 1 to 2" in out
    code, out, _ = cli(capsys, "show", run_id, "--db", str(path))
    assert code == 0 and "lines 3/3 committed, 27 samples" in out


def test_a_failing_upgrade_leaves_the_old_schema_whole(tmp_path, capsys):
    """Schema 2 cannot be created over a stray ``results`` table: the upgrade fails as a
    whole (no version table left behind, still version 1)."""
    path = tmp_path / "old.db"
    _version_1_store(path)
    with closing(sqlite3.connect(path)) as con:
        con.execute("CREATE TABLE results (x)")
        con.commit()
    capsys.readouterr()
    code, _, err = cli(capsys, "db", "upgrade", "--db", str(path))
    assert code == 2 and "results already exists" in err and len(err.strip().splitlines()) == 1
    with closing(sqlite3.connect(path)) as con:
        assert con.execute("PRAGMA user_version").fetchone()[0] == 1
        tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master")}
    assert "toothscan_schema" not in tables and "runs" in tables


def test_a_newer_store_is_refused_and_nothing_is_written(pg_url, sim_plan, design_path,
                                                          capsys):
    with RunStore(pg_url) as store, store.db.transaction() as conn:
        conn.execute("INSERT INTO toothscan_schema VALUES (?,?,?,?)",
                     (SCHEMA_VERSION + 1, time.time(), "9.9", "from the future"))
    for args in (("runs",), ("scan", "--plan", str(sim_plan), "--instrument",
                             sim_url(design_path, accel=0))):
        code, _, err = cli(capsys, *args, "--db", pg_url)
        assert code == 2 and len(err.strip().splitlines()) == 1, err
        assert f"schema version {SCHEMA_VERSION + 1} is newer than this toothscan" in err
    code, out, _ = cli(capsys, "db", "status", "--db", pg_url)
    assert code == 0 and "0 runs" in out and "newer than this toothscan's" in out


# ---- bad input: one line, exit 2, nothing written ------------------------------------------

def test_unreachable_server_and_wrong_password(pg_cluster, pg_url, sim_plan, design_path,
                                               capsys):
    from tests.pgcluster import free_port

    dbname = pg_url.rsplit("/", 1)[1]
    closed = f"postgresql://toothscan:x@127.0.0.1:{free_port()}/{dbname}?connect_timeout=3"
    wrong = pg_cluster.url(dbname, password="not-the-password")
    scan = ("scan", "--plan", str(sim_plan), "--instrument", sim_url(design_path, accel=0))
    for url, message in ((closed, "cannot connect to the run store"),
                         (wrong, "password authentication failed")):
        for args in (("runs",), scan, ("db", "init")):
            code, _, err = cli(capsys, *args, "--db", url)
            assert code == 2 and message in err, err
            assert len(err.strip().splitlines()) == 1 and "not-the-password" not in err
    code, out, _ = cli(capsys, "db", "status", "--db", pg_url)
    assert code == 0 and "an empty database" in out  # nothing was written


# ---- sync: a machine's SQLite store into the plant's ---------------------------------------

def _machine_store(path, n_runs: int, n_lines: int = 4, m: int = 9) -> dict[str, int]:
    """A SQLite store of ``n_runs`` complete runs; run id -> samples."""
    with RunStore(path) as store:
        runs = [run_scan(flat_plan(n_lines=n_lines, m=m), ScriptedInstrument(), store,
                         progress=False) for _ in range(n_runs)]
    return {r.run_id: r.n_received for r in runs}


def _held(target: str) -> dict[str, int]:
    """run id -> samples stored, of every run."""
    with RunStore(target, create=False) as store:
        return dict(store.db.query(
            "SELECT r.run_id, count(s.idx) FROM runs r LEFT JOIN samples s ON s.run = r.id"
            " GROUP BY r.run_id"))


def test_sync_copies_once_and_carries_a_resumed_run(tmp_path, pg_url, capsys):
    local = tmp_path / "machine.db"
    first = _machine_store(local, 2)
    code, out, _ = cli(capsys, "sync", "--from", str(local), "--to", pg_url)
    assert code == 0 and "2 copied, 0 replaced, 0 up to date" in out
    code, out, _ = cli(capsys, "sync", "--from", str(local), "--to", pg_url)
    assert code == 0 and "0 copied, 0 replaced, 2 up to date" in out
    assert _held(pg_url) == first
    # offline for a while: a failed run resumed to success, and a new run
    with RunStore(local) as store:
        from toothscan.acquisition.resume import ResumeState

        plan = flat_plan(n_lines=4)
        bad = run_scan(plan, ScriptedInstrument(alarm_line=2), store, progress=False)
        new = run_scan(plan, ScriptedInstrument(), store, progress=False).run_id
    assert cli(capsys, "sync", "--from", str(local), "--to", pg_url)[0] == 0
    with RunStore(local) as store:
        state = ResumeState.from_attempts(store.run(bad.run_id)["attempts"])
        run_scan(plan, ScriptedInstrument(), store, progress=False, run_id=bad.run_id,
                 resume=state)
    code, out, _ = cli(capsys, "sync", "--from", str(local), "--to", pg_url)
    assert code == 0 and "0 copied, 1 replaced, 3 up to date" in out
    assert _held(pg_url) == _held(str(local)) and new in _held(pg_url)
    with RunStore(pg_url, create=False) as plant, RunStore(local) as machine:
        assert plant.stamps() == machine.stamps()
        assert plant.run(bad.run_id)["status"] == "success"
        assert len(plant.run(bad.run_id)["sessions"]) == 2


def test_an_interrupted_sync_goes_on_where_it_stopped(tmp_path, pg_url):
    """SIGKILL a sync part way: the plant holds whole runs only, and the next sync copies
    the rest and nothing twice."""
    local = tmp_path / "machine.db"
    want = _machine_store(local, 40, n_lines=10, m=200)
    env = {"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"}
    proc = subprocess.Popen([sys.executable, "-m", "toothscan.cli", "sync", "--from",
                             str(local), "--to", pg_url], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    import psycopg

    with psycopg.connect(pg_url, autocommit=True) as conn:
        while True:
            try:
                n = conn.execute("SELECT count(*) FROM runs").fetchone()[0]
            except psycopg.errors.UndefinedTable:
                n = 0
            if n >= 3 or proc.poll() is not None or time.monotonic() > deadline:
                break
            time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=10)
    held = _held(pg_url)
    assert 3 <= len(held) < len(want), "the sync was not interrupted part way"
    assert all(want[r] == n for r, n in held.items())  # whole runs only
    again = toothscan("sync", "--from", str(local), "--to", pg_url)
    assert again.returncode == 0, again.stderr
    assert f"{len(want) - len(held)} copied, 0 replaced, {len(held)} up to date" in again.stdout
    assert _held(pg_url) == want
