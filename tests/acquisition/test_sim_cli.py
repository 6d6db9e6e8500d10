"""``toothscan scan`` and friends against the in-process simulator, in subprocesses; the
store tests on both backends (``store_target``)."""

from __future__ import annotations

import json
import signal
import sqlite3
import subprocess
import sys
import time
from contextlib import closing
from pathlib import Path

import pytest

from tests.acquisition.helpers import ROOT, sim_url, toothscan
from toothscan.acquisition.store import RunStore
from toothscan.geometry.errors import BadInput
from toothscan.geometry.plan import ScanPlan


def committed(db: Path | str) -> int:
    """Committed lines in the store, a file or a URL (0 while it does not exist yet)."""
    if "://" not in str(db):
        if not Path(db).exists():
            return 0
        with closing(sqlite3.connect(db, timeout=5)) as con:
            try:
                return con.execute("SELECT count(*) FROM attempts WHERE status='committed'"
                                   ).fetchall()[0][0]
            except sqlite3.OperationalError:
                return 0
    try:
        with RunStore(db, create=False) as store:
            (n,), = store.db.query("SELECT count(*) FROM attempts WHERE status='committed'")
            return n
    except BadInput:  # no schema yet
        return 0


def start_scan(plan: Path, url: str, db: Path | str) -> subprocess.Popen:
    env = {"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"}
    return subprocess.Popen([sys.executable, "-m", "toothscan.cli", "scan", "--plan",
                             str(plan), "--instrument", url, "--db", str(db)], cwd=ROOT,
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_for(proc: subprocess.Popen, db: Path | str, lines: int, timeout: float = 30) -> None:
    deadline = time.monotonic() + timeout
    while committed(db) < lines:
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            pytest.fail(f"scan ended or stalled before {lines} lines: {proc.communicate()}")
        time.sleep(0.02)


def lines_and_counts(db: Path | str, run_id: str) -> list[tuple[int, int]]:
    with RunStore(db, create=False) as store:
        return [(li.line_id, len(s)) for li, _, s in store.committed_lines(run_id)]


def test_scan_stores_every_sample_exactly_once(multi_plan, store_target, tmp_path):
    """Both flanks of two teeth on sim:// with its default design (the example)."""
    db, out = store_target, tmp_path / "run.jsonl"
    proc = toothscan("scan", "--plan", str(multi_plan), "--instrument", "sim://?accel=0&seed=3",
                     "--db", str(db), "--part", "P-1", "--operator", "ann", "--jsonl", str(out))
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()  # the run id, a line per scan line, the summary
    run_id, summary = lines[0], lines[-1]
    assert len(lines) == 2 + 16
    assert summary.startswith("success: all 16 lines committed; 16 lines, 128 samples")
    plan = ScanPlan.load(multi_plan)
    assert {(line.tooth, line.flank) for line in plan.lines} == {
        (0, "concave"), (0, "convex"), (5, "concave"), (5, "convex")}
    with RunStore(db, create=False) as store:
        rows = store.db.query("SELECT line_id, idx, seq FROM samples ORDER BY seq")
    assert [seq for _, _, seq in rows] == list(range(plan.n_targets))
    assert sorted((lid, idx) for lid, idx, _ in rows) == [
        (line.id, j) for line in plan.lines for j in range(len(line))]
    docs = [json.loads(text) for text in out.read_text().splitlines()]
    assert docs[0]["doc"]["part"] == {"serial": "P-1"} and docs[-1]["name"] == "stop"
    assert sum(len(d["doc"]["seq"]) for d in docs if d["name"] == "samples") == 128
    listing = toothscan("runs", "--db", str(db))
    assert run_id in listing.stdout and "16/16" in listing.stdout


def test_sigkill_then_resume_matches_an_uninterrupted_run(sim_plan, design_path, store_target,
                                                          tmp_path):
    """Killed mid-line (after two committed lines), resumed by another process."""
    db = store_target
    proc = start_scan(sim_plan, sim_url(design_path, accel=4), db)
    wait_for(proc, db, 2)
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=10)
    if "://" not in db:
        with sqlite3.connect(db) as con:
            assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    with RunStore(db, create=False) as store:
        (run,) = store.runs()
        assert run["status"] == "interrupted"
        kept = [li["line_id"] for li in store.run(run["run_id"])["lines"]
                if li["committed"] is not None]
    plan = ScanPlan.load(sim_plan)
    assert 2 <= len(kept) < 6 and kept == [line.id for line in plan.lines[:len(kept)]]
    resumed = toothscan("resume", run["run_id"], "--instrument", sim_url(design_path, accel=0),
                        "--db", str(db))
    assert resumed.returncode == 0, resumed.stderr
    again = toothscan("scan", "--plan", str(sim_plan), "--instrument",
                      sim_url(design_path, accel=0), "--db", str(db))
    reference = again.stdout.split("\n")[0]
    assert lines_and_counts(db, run["run_id"]) == lines_and_counts(db, reference)
    with RunStore(db, create=False) as store:
        info = store.run(run["run_id"])
    assert info["status"] == "success" and len(info["sessions"]) == 2
    assert toothscan("resume", run["run_id"], "--instrument", sim_url(design_path, accel=0),
                     "--db", str(db)).returncode == 2
    rebuilt = toothscan("reprocess", run["run_id"], "--db", str(db), "-o", str(tmp_path / "out"))
    assert rebuilt.returncode == 0, rebuilt.stderr
    assert "6 lines, 72 points" in rebuilt.stdout


def test_sigint_once_stops_after_the_current_line(sim_plan, design_path, tmp_path):
    db = tmp_path / "runs.db"
    proc = start_scan(sim_plan, sim_url(design_path, accel=2), db)
    wait_for(proc, db, 1)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err
    assert "abort: stopped by the operator (Ctrl-C)" in out
    with RunStore(db, create=False) as store:
        (run,) = store.runs()
        info = store.run(run["run_id"])
    assert run["status"] == "abort" and 1 <= run["n_lines"] < 6
    assert all(li["attempts"] == (li["committed"] is not None) for li in info["lines"])


def test_sigint_twice_aborts_at_once(sim_plan, design_path, tmp_path):
    db = tmp_path / "runs.db"
    proc = start_scan(sim_plan, sim_url(design_path, accel=1), db)
    wait_for(proc, db, 1)
    time.sleep(0.1)
    proc.send_signal(signal.SIGINT)
    time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    t0 = time.monotonic()
    out, err = proc.communicate(timeout=30)
    assert time.monotonic() - t0 < 2.0
    assert proc.returncode == 130, err
    assert "aborted by the operator (Ctrl-C twice)" in out
    with sqlite3.connect(db) as con:
        status, = con.execute("SELECT status FROM runs").fetchone()
        stored = con.execute("SELECT count(*) FROM samples").fetchone()[0]
        counted = con.execute("SELECT sum(n_samples) FROM attempts").fetchone()[0]
        open_attempts = con.execute("SELECT count(*) FROM attempts WHERE status='open'"
                                    ).fetchone()[0]
    assert status == "abort" and stored == counted and open_attempts == 0


def test_alarm_fails_the_run_with_its_reason(sim_plan, design_path, tmp_path):
    data = json.loads(sim_plan.read_text())
    for target in data["lines"][3]["targets"]:
        for key in ("point", "probe_centre"):
            target[key][2] += 500.0  # far outside the axis travel
    plan = tmp_path / "plan.json"
    plan.write_text(json.dumps(data))
    db = tmp_path / "runs.db"
    proc = toothscan("scan", "--plan", str(plan), "--instrument", sim_url(design_path, accel=0),
                     "--db", str(db))
    assert proc.returncode == 1, proc.stderr
    assert "fail: instrument alarm 101: overtravel" in proc.stdout
    with RunStore(db, create=False) as store:
        (run,) = store.runs()
        info = store.run(run["run_id"])
    assert run["status"] == "fail" and "(line 3, attempt 1)" in run["reason"]
    assert run["n_lines"] == 3 and info["faults"][0]["kind"] == "alarm"


@pytest.mark.parametrize("args, message", [
    (["--instrument", "nope://x"], "unknown scheme 'nope'"),
    (["--instrument", "serial:///dev/ttyNOPE"], "cannot reach instrument serial:///dev/ttyNOPE"),
    (["--instrument", "modbus+tcp://127.0.0.1:1?timeout=0.2"], "cannot reach instrument"),
    (["--instrument", "sim://?colour=red"], "unknown option 'colour'"),
    (["--instrument", "sim://?design=/no/such.toml"], "/no/such.toml"),
    (["--instrument", "{sim}&probe_radius=2"], "does not match the probe"),
    (["--instrument", "{sim}", "--db", "{garbage}"], "not a usable toothscan run store"),
    (["--instrument", "{sim}", "--tooth", "99"], "--tooth 99"),
])
def test_bad_input_exits_2_with_one_line(sim_plan, design_path, tmp_path, args, message):
    garbage = tmp_path / "garbage.db"
    garbage.write_bytes(b"\x00garbage" * 600)
    fill = {"sim": sim_url(design_path, accel=0), "garbage": str(garbage)}
    args = [a.format(**fill) for a in args]
    if "--db" not in args:
        args += ["--db", str(tmp_path / "runs.db")]
    proc = toothscan("scan", "--plan", str(sim_plan), *args)
    assert proc.returncode == 2, proc.stderr
    assert message in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


def test_plan_of_another_design_is_bad_input(sim_plan, tmp_path):
    from toothscan.geometry.derive import derive_design
    from toothscan.geometry.design import read_toml, to_toml

    other = tmp_path / "spiral.toml"
    other.write_text(to_toml(derive_design(read_toml(ROOT / "examples" /
                                                     "spiral-bevel-38x51.blank.toml"))))
    proc = toothscan("scan", "--plan", str(sim_plan), "--instrument", sim_url(other, accel=0),
                     "--db", str(tmp_path / "runs.db"))
    assert proc.returncode == 2 and "plan was made for design" in proc.stderr


def test_injected_alarm_keeps_every_sample_the_simulator_sent(sim_plan, design_path, tmp_path):
    """Seed 2: the injected alarm stops line 2 at target 5; its 5 samples are kept."""
    from toothscan.instruments import connect_instrument
    from toothscan.run import run_scan

    instrument = connect_instrument(sim_url(design_path, accel=0, seed=2, faults="alarm=0.02"))
    with RunStore(tmp_path / "runs.db") as store:
        result = run_scan(ScanPlan.load(sim_plan), instrument, store, progress=False)
    assert result.exit_status == "fail" and "(injected) (line 2, attempt 1)" in result.reason
    with sqlite3.connect(tmp_path / "runs.db") as con:
        stored = sorted(r[0] for r in con.execute("SELECT seq FROM samples"))
    sent = sorted(seq for seq, *_ in instrument.record)
    assert stored == sent and result.n_received == len(sent) == result.n_samples + 5
