"""One test (or a few) per defect of issue 11, numbered as the issue numbers them; each fails
on the code before the fix. The protocol peers are real: the simulator's servers over TCP and
pseudo-terminals, a hostile instrument over TCP (tests/robustness/hostile.py), toothscan in
subprocesses where signals and crashes are the point."""

from __future__ import annotations

import json
import os
import resource
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from contextlib import closing
from pathlib import Path

import numpy as np
import pytest

from tests.robustness.helpers import (
    ROOT,
    assert_refused,
    assert_still_lists,
    cli,
    store_runs,
    toothscan,
)
from tests.robustness.hostile import FOREVER, HostileInstrument, frame
from toothscan.drivers import serial_codec as sc
from toothscan.drivers.instrument import InstrumentTimeout, ProtocolError
from toothscan.geometry.errors import BadInput
from toothscan.instruments import open_instrument


def _scan(plan: Path, url: str, db: Path, *extra: str) -> tuple[int, str, str]:
    return cli("scan", "--plan", str(plan), "--instrument", url, "--db", str(db), *extra)


def _faults(db: Path) -> list[tuple]:
    with closing(sqlite3.connect(db)) as con:
        return con.execute("SELECT line_id, kind, detail FROM faults ORDER BY ord").fetchall()


def _attempts(db: Path, run_id: str) -> list[tuple]:
    with closing(sqlite3.connect(db)) as con:
        return con.execute(
            "SELECT a.line_id, a.attempt, a.status, a.n_samples FROM attempts a JOIN runs r"
            " ON r.id = a.run WHERE r.run_id = ? ORDER BY a.ord", (run_id,)).fetchall()


def _in_thread(fn, timeout: float):
    """Run fn() in a daemon thread; (finished, result or exception)."""
    box: list = []

    def target() -> None:
        try:
            box.append(fn())
        except BaseException as exc:  # noqa: BLE001 - handed to the test
            box.append(exc)

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    thread.join(timeout)
    return (not thread.is_alive()), (box[0] if box else None)


def _simulate(*args: str, limit_memory: bool = False) -> tuple[subprocess.Popen, list[str]]:
    """``toothscan simulate`` in a subprocess; returns it and the endpoint lines it printed."""
    def limits() -> None:
        if limit_memory:  # a runaway allocation dies quickly instead of eating the machine
            resource.setrlimit(resource.RLIMIT_AS, (1 << 31, 1 << 31))

    proc = subprocess.Popen(
        [sys.executable, "-m", "toothscan.cli", "simulate", "--design",
         str(ROOT / "examples" / "hypoid-6x37.toml"), "--no-pacing", *args],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        preexec_fn=limits)
    wanted = sum(a in ("--serial", "--modbus-tcp", "--modbus-rtu") for a in args)
    endpoints = [proc.stdout.readline().strip() for _ in range(wanted)]
    return proc, endpoints


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


# ---- 1: an output path that is the store --------------------------------------------------


@pytest.mark.parametrize("fmt", ["csv", "jsonl"])
@pytest.mark.parametrize("suffix", ["", "-wal"])
def test_item01_export_onto_the_store_is_refused_and_the_store_survives(good, fmt, suffix):
    run_id = next(iter(good.runs))
    target = f"{good.path}{suffix}"
    before = good.path.read_bytes()
    assert_refused(cli("export", run_id, "--db", str(good.path), "--format", fmt, "-o", target),
                   2, target, "run store")
    assert good.path.read_bytes() == before
    assert_still_lists(good.path, good.runs)


def test_item01_scan_jsonl_onto_the_store_and_export_onto_another_store(good, plan_path,
                                                                        tmp_path):
    assert_refused(_scan(plan_path, "sim://?accel=0", good.path, "--jsonl", str(good.path)),
                   2, str(good.path))
    assert_still_lists(good.path, good.runs)
    other = tmp_path / "other.db"
    assert _scan(plan_path, "sim://?accel=0", other)[0] == 0
    kept = store_runs(other)
    run_id = next(iter(good.runs))
    assert_refused(cli("export", run_id, "--db", str(good.path), "--format", "jsonl", "-o",
                       str(other)), 2, str(other), "SQLite database")
    assert store_runs(other) == kept


# ---- 2: a start that fails, and damaged runs -----------------------------------------------


def test_item02_a_failing_start_leaves_no_run(good, plan_path, tmp_path):
    data = json.loads(plan_path.read_text())
    data["lines"][1]["id"] = 2**70
    plan = tmp_path / "plan.json"
    plan.write_text(json.dumps(data))
    assert_refused(_scan(plan, "sim://?accel=0", good.path), 2, "lines[1].id")
    assert_still_lists(good.path, good.runs)


def test_item02_the_writer_rolls_back_a_start_it_cannot_store(good, exports):
    """Below the CLI: a start document whose plan does not fit the store writes nothing."""
    from toothscan.acquisition.store import RunStore

    start = json.loads(exports["jsonl"].read_text().splitlines()[0])["doc"]
    start["run_id"] = "20200101T000000-dead"
    start["plan"]["lines"][0]["id"] = 2**70
    with RunStore(good.path) as store, pytest.raises(ValueError):
        store("start", start)
    assert_still_lists(good.path, good.runs)


def _forge(target: str, sql: str, args: tuple = ()) -> None:
    """One statement (``?`` placeholders) on a store of either backend."""
    from toothscan.acquisition.store import RunStore

    with RunStore(target, create=False) as store, store.db.transaction() as conn, \
            store.db.errors():
        conn.execute(sql, args)


@pytest.mark.parametrize("damage", ["orphan", "part", "created", "status", "plan"])
def test_item02_a_damaged_run_is_listed_with_its_reason_and_stops_nothing(good_target, template,
                                                                          tmp_path, damage):
    """On both backends (PostgreSQL's typed column refuses a text ``created``: that damage
    cannot be made there, and the refused edit leaves every run listed)."""
    run_id, other = list(template.runs)
    target = good_target
    if damage == "created" and "://" in target:
        with pytest.raises(BadInput, match="invalid input syntax for type double"):
            _forge(target, "UPDATE runs SET created=? WHERE run_id=?", ("yesterday", other))
        code, out, err = cli("runs", "--db", target)
        assert code == 0 and run_id in out and other in out and "damaged" not in out, err
        return
    if damage == "orphan":  # what a start that failed half-way left behind
        _forge(target, "INSERT INTO runs (run_id, created, plan, design_hash, probe_radius,"
               " operator, part, status) VALUES ('20200101T000000-0bad', 1.6e9, NULL, '', 1.0,"
               " '', '{}', 'running')")
        bad = "20200101T000000-0bad"
    else:
        column, value = {"part": ("part", "[1]"), "created": ("created", "yesterday"),
                         "status": ("status", "exploded"), "plan": ("plan", "{not json")}[damage]
        _forge(target, f"UPDATE runs SET {column}=? WHERE run_id=?", (value, other))
        bad = other
    code, out, err = cli("runs", "--db", target)
    assert code == 0 and run_id in out and bad in out, err
    if damage != "plan":  # a plan is unpacked when the run is read, not when it is listed
        assert "damaged" in out
    assert_refused(cli("show", bad, "--db", target), 2, bad, "damaged")
    assert_refused(cli("export", bad, "--db", target, "--format", "jsonl", "-o",
                       str(tmp_path / "x.jsonl")), 2, bad)
    assert_refused(cli("resume", bad, "--db", target, "--instrument",
                       "sim://?accel=0"), 2, bad)
    if damage != "plan":
        assert cli("show", run_id, "--db", target)[0] == 0
        assert cli("export", run_id, "--db", target, "--format", "csv", "-o",
                   str(tmp_path / "ok.csv"))[0] == 0


# ---- 3: forged imports ------------------------------------------------------------------


FORGED = [
    ("start", "part", ["P-1"]), ("start", "time", "yesterday"), ("start", "time", 1e300),
    ("start", "probe_radius", "big"), ("samples", "index", [99999]),
    ("samples", "index", [-1]), ("samples", "line_id", 99), ("stop", "n_lines", 999999),
    ("stop", "n_lines", -5), ("start", "operator", {"name": "x"}), ("samples", "seq", [2**70]),
]


@pytest.mark.parametrize(("name", "key", "value"), FORGED,
                         ids=[f"{n}.{k}={str(v)[:12]}" for n, k, v in FORGED])
def test_item03_forged_jsonl_is_refused_before_anything_is_stored(good, exports, tmp_path,
                                                                  name, key, value):
    records = [json.loads(line) for line in exports["jsonl"].read_text().splitlines()]
    for record in records:  # a run the store does not hold yet
        record["doc"]["run_id"] = "20200101T000000-f00d"
    k = next(i for i, r in enumerate(records) if r["name"] == name)
    if name == "samples" and key in ("index", "seq"):
        for other in ("index", "seq", "xyz"):
            records[k]["doc"][other] = records[k]["doc"][other][:1]
    records[k]["doc"][key] = value
    forged = tmp_path / "forged.jsonl"
    forged.write_text("\n".join(json.dumps(r) for r in records) + "\n")
    assert_refused(cli("import", str(forged), "--db", str(good.path)), 2, f"{forged}:{k + 1}:")
    assert_still_lists(good.path, good.runs)
    records[k]["doc"] = json.loads(exports["jsonl"].read_text().splitlines()[k])["doc"]
    records[k]["doc"]["run_id"] = "20200101T000000-f00d"
    forged.write_text("\n".join(json.dumps(r) for r in records) + "\n")
    assert cli("import", str(forged), "--db", str(good.path))[0] == 0  # the rest was fine
    # every command still works on the good runs
    for run_id in good.runs:
        assert cli("show", run_id, "--db", str(good.path))[0] == 0


def test_item03_csv_import_refuses_normals_reconstruct_refuses(good, exports, tmp_path):
    rows = [r.split(",") for r in exports["csv"].read_text().splitlines()]
    h = next(i for i, r in enumerate(rows) if r[0] == "line")  # after the '#' lines
    k = rows[h].index("nx")
    rows[h + 5][k:k + 3] = ["5", "0", "0"]
    bad = tmp_path / "n5.csv"
    bad.write_text("\n".join(",".join(r) for r in rows) + "\n")
    line = assert_refused(cli("import", str(bad), "--db", str(good.path), "--probe-radius",
                              "1"), 2, f"{bad}:{h + 6}:", "unit vector")
    same = assert_refused(cli("reconstruct", str(bad), "--probe-radius", "1", "-o",
                              str(tmp_path / "o")), 2)
    assert line == same
    assert_still_lists(good.path, good.runs)


# ---- 4: several scanners on one store ---------------------------------------------------


@pytest.mark.slow
def test_item04_scanners_in_parallel_into_a_new_store(plan_path, tmp_path):
    db = tmp_path / "new.db"
    procs = [subprocess.Popen([sys.executable, "-m", "toothscan.cli", "scan", "--plan",
                               str(plan_path), "--instrument", f"sim://?accel=0&seed={k}",
                               "--db", str(db)], cwd=ROOT, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for k in range(4)]
    results = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [0] * 4, [err for _, err in results]
    runs = store_runs(db)
    assert len(runs) == 4 and set(runs.values()) == {24}


@pytest.mark.slow
def test_item04_a_lock_held_longer_than_sqlites_timeout_does_not_kill_a_scan(plan_path,
                                                                             tmp_path):
    db = tmp_path / "runs.db"
    assert _scan(plan_path, "sim://?accel=0", db)[0] == 0
    holder = sqlite3.connect(db, isolation_level=None)
    holder.execute("BEGIN IMMEDIATE")  # another process holding the write lock ...
    proc = subprocess.Popen([sys.executable, "-m", "toothscan.cli", "scan", "--plan",
                             str(plan_path), "--instrument", "sim://?accel=0", "--db", str(db)],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(7.0)  # ... for longer than SQLite's 5 s busy timeout
    holder.execute("ROLLBACK")
    holder.close()
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    assert "Traceback" not in err and len(store_runs(db)) == 2


def test_item04_a_store_locked_past_the_lock_timeout_ends_the_scan_in_one_line(plan_path,
                                                                               tmp_path):
    from toothscan.acquisition.store import RunStore

    db = tmp_path / "runs.db"
    RunStore(db).close()
    holder = sqlite3.connect(db, isolation_level=None)
    holder.execute("BEGIN IMMEDIATE")
    try:
        with pytest.raises(Exception) as caught:
            RunStore(db, lock_timeout=0.5).check_writable()
        assert "stayed locked by another process" in str(caught.value)
    finally:
        holder.execute("ROLLBACK")
        holder.close()


# ---- 5: disk full ------------------------------------------------------------------------


def _limited(limit: int):
    def preexec() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    return preexec


def test_item05_a_write_that_fails_part_way_leaves_the_old_file_whole(design_path, tmp_path):
    """RLIMIT_FSIZE makes the write fail part-way (EFBIG, as ENOSPC would): the old plan stays
    as it was, no temporary file is left, one line names the file."""
    out = tmp_path / "plan.json"
    out.write_text("the old plan\n")
    proc = subprocess.run([sys.executable, "-m", "toothscan.cli", "plan", str(design_path),
                           "-o", str(out)], cwd=ROOT, capture_output=True, text=True,
                          timeout=60, preexec_fn=_limited(20_000))
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert str(out) in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    assert out.read_text() == "the old plan\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plan.json"]


def _small_fs(path: Path, size: str = "256k"):
    path.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                          capture_output=True)
    if done.returncode:
        pytest.skip("cannot mount a small file system here (needs root)")


def _fill(path: Path, leave: int = 0) -> None:
    """Fill the file system of ``path`` to the last block, then free ``leave`` bytes."""
    fd = os.open(path / "filler", os.O_WRONLY | os.O_CREAT)
    try:
        while os.write(fd, b"x" * 4096):
            pass
    except OSError:
        pass
    finally:
        os.close(fd)
    if leave:
        size = (path / "filler").stat().st_size
        os.truncate(path / "filler", max(0, size - leave))


@pytest.mark.parametrize("fmt", ["csv", "jsonl"])
def test_item05_export_onto_a_full_disk_leaves_no_truncated_file(good, tmp_path, fmt):
    full = tmp_path / "full"
    _small_fs(full, "64k")
    try:
        _fill(full)
        out = full / f"run.{fmt}"
        run_id = next(iter(good.runs))
        assert_refused(cli("export", run_id, "--db", str(good.path), "--format", fmt, "-o",
                           str(out)), 2, str(out), "No space left")
        assert sorted(p.name for p in full.iterdir()) == ["filler"]
    finally:
        subprocess.run(["umount", str(full)], check=True)
    assert_still_lists(good.path, good.runs)


def test_item05_scan_jsonl_onto_a_full_disk_ends_at_a_checkpoint(good, plan_path, tmp_path):
    full = tmp_path / "full"
    _small_fs(full, "64k")
    try:
        _fill(full, leave=8 * 1024)  # room for the start document (7.5 kB), not the run (11)
        out = full / "run.jsonl"
        code, _, err = _scan(plan_path, "sim://?accel=0", good.path, "--jsonl", str(out))
        assert code == 2 and "Traceback" not in err, err
        assert str(out) in err and "resume" in err
        lines = out.read_text().splitlines()
        assert lines and all(json.loads(line) for line in lines)  # whole documents only
        assert json.loads(lines[-1])["name"] in ("start", "line_end", "fault", "stop")
    finally:
        subprocess.run(["umount", str(full)], check=True)


# ---- 6, 7, 9, 12, 13: a hostile instrument ----------------------------------------------


def test_item06_a_done_reply_with_an_impossible_range_fails_at_once(line_targets):
    def lie(inst, tag, line_id, targets, attempt):
        clean = inst.clean_scan(tag, line_id, targets)
        return clean[:-1] + [frame(tag, "% " + sc.call("Line", line_id, "done", 15, 100,
                                                         2_000_000_100))]

    with HostileInstrument(lie) as hostile:
        inst = open_instrument(hostile.url + "?timeout=0.2&retries=1")
        inst.connect()
        c, n = line_targets(0, 6)
        t0 = time.monotonic()
        finished, result = _in_thread(lambda: list(inst.scan_line(0, c, n)), 10)
        inst.close()
    assert finished, "the driver spins on the done reply's sequence range"
    assert isinstance(result, ProtocolError) and time.monotonic() - t0 < 5


def test_item07_a_flood_of_foreign_frames_is_failed_and_line_timeout_is_an_option(
        line_targets):
    def flood(inst, tag, line_id, targets, attempt):
        return [frame(tag, "&"), frame(tag + 1, "&"), FOREVER]

    with HostileInstrument(flood) as hostile:
        inst = open_instrument(hostile.url + "?timeout=0.2&retries=1&line_timeout=3")
        assert inst.line_timeout == 3
        inst.connect()
        c, n = line_targets(0, 6)
        finished, result = _in_thread(lambda: list(inst.scan_line(0, c, n)), 15)
        inst.close()
    assert finished, "a flood of frames for another tag keeps the scan going"
    assert isinstance(result, ProtocolError | InstrumentTimeout), result
    assert_refused(cli("instrument", "socket://127.0.0.1:9?line_timeout=0", "status"), 2,
                   "line_timeout")


@pytest.fixture
def line_targets():
    """targets(k, m): probe-centre targets and normals on the example's convex gear flank."""
    from toothscan.geometry.design import load_design
    from toothscan.geometry.flank import nominal_flank

    flank = nominal_flank(load_design(ROOT / "examples" / "hypoid-6x37.toml"), "gear", "convex")

    def targets(k: int, m: int) -> tuple[np.ndarray, np.ndarray]:
        p, nrm = flank.evaluate(np.full(m, -0.5 + 0.2 * k), np.linspace(-0.7, 0.7, m))
        return p + nrm, nrm

    return targets


def _hostile_scan(good, plan_path, hook) -> tuple[int, str, str, str]:
    with HostileInstrument(hook) as hostile:
        code, out, err = _scan(plan_path, hostile.url + "?timeout=0.2&retries=2", good.path)
    run_id = out.split()[0] if out else ""
    return code, out, err, run_id


def test_item09_a_malformed_sample_frame_is_a_fault_and_a_rescan(good, plan_path):
    def malformed(inst, tag, line_id, targets, attempt):
        if line_id == 1 and attempt == 1:  # CRC-valid, but not base64 sample records
            return [frame(tag, "&"), frame(tag, "# S !!!!not-base64!!!!")]
        return None

    code, out, err, run_id = _hostile_scan(good, plan_path, malformed)
    assert code == 0, err
    faults = [f for f in _faults(good.path) if f[0] == 1]
    assert faults and faults[0][1] == "protocol"
    assert [(a[0], a[1], a[2]) for a in _attempts(good.path, run_id) if a[0] == 1] == [
        (1, 1, "interrupted"), (1, 2, "committed")]


def test_item12_samples_far_from_their_targets_are_refused(good, plan_path):
    def far(inst, tag, line_id, targets, attempt):
        if line_id == 2 and attempt == 1:
            return inst.clean_scan(tag, line_id, targets, offset=1000.0)
        return None

    code, out, err, run_id = _hostile_scan(good, plan_path, far)
    assert code == 0, err
    assert any("1000.000 mm from its target" in f[2] for f in _faults(good.path))
    line2 = [a for a in _attempts(good.path, run_id) if a[0] == 2]
    assert line2[-1][:3] == (2, 2, "committed") and line2[0][3] == 0  # nothing far is stored


def test_item12_a_run_of_far_samples_fails(good, plan_path):
    code, out, err, run_id = _hostile_scan(
        good, plan_path, lambda i, t, lid, tg, a: i.clean_scan(t, lid, tg, offset=1000.0))
    assert code == 1 and "lies 1000.000 mm from its target" in out, out + err


def test_item13_a_flood_of_duplicates_writes_a_bounded_number_of_faults(good, plan_path):
    def repeat(inst, tag, line_id, targets, attempt):
        clean = inst.clean_scan(tag, line_id, targets)
        if attempt > 1:
            return None
        return clean[:2] + [clean[1]] * 20_000 + clean[2:]

    code, out, err, run_id = _hostile_scan(good, plan_path, repeat)
    assert code == 0, err
    assert len(_faults(good.path)) <= 4 * 22, len(_faults(good.path))


# ---- 8, 14, 19: the simulator's serial server -----------------------------------------------


def _raw(endpoint: str):
    import socket

    host, port = endpoint.removeprefix("socket://").rsplit(":", 1)
    conn = socket.create_connection((host, int(port)), timeout=5)
    return conn


def _ask(conn, tag: int, body: str, expect: int = 1, timeout: float = 5.0) -> list[str]:
    conn.sendall(sc.encode_frame(tag, body))
    got: list[str] = []
    buf = b""
    deadline = time.monotonic() + timeout
    conn.settimeout(0.2)
    while len(got) < expect and time.monotonic() < deadline:
        try:
            chunk = conn.recv(65536)
        except TimeoutError:
            continue
        if not chunk:
            break
        buf += chunk
        while b"\n" in buf:
            line, buf = buf.split(b"\n", 1)
            got.append(sc.decode_frame(line).body if b"*" in line else line.decode())
    return got


@pytest.mark.slow
def test_item08_resend_from_after_to_is_refused_and_sigterm_stops_the_server():
    proc, endpoints = _simulate("--serial", "socket://127.0.0.1:0", "--accel", "0",
                                limit_memory=True)
    try:
        endpoint = endpoints[0].split(": ", 1)[1]
        with closing(_raw(endpoint)) as conn:
            assert _ask(conn, 1, "Sync(7)", 2) == ["&", "%"]
            reply = _ask(conn, 2, "Resend(5,3,2)")
            assert reply and reply[0].startswith("! Error(3,"), reply
            assert _ask(conn, 3, "Status()", 3)[0] == "&"  # the endpoint is alive
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 0
    finally:
        _stop(proc)


@pytest.fixture
def serial_sim():
    """A simulator (no delays) serving the serial protocol on TCP: (endpoint, servers)."""
    from toothscan.geometry.design import load_design
    from toothscan.simulator.instrument import SimInstrument, Timing
    from toothscan.simulator.serve import SimServers

    sim = SimInstrument(load_design(ROOT / "examples" / "hypoid-6x37.toml"), seed=1,
                        timing=Timing(accel=1.0))
    servers = SimServers(sim, pacing=False)
    endpoint = servers.add_serial("socket://127.0.0.1:0")
    yield endpoint, servers
    servers.stop()


CONFORMANCE = [  # body, the error code docs/serial-protocol.md gives
    ("Identify", 2), ("hello world", 2), ("Foo()", 2), ("Home(1)", 3),
    ("LoadTargets(1,5,40,{b})", 3), ("LoadTargets(1,0,40,{b33})", 3),
    ("LoadTargets(1,0,1,{zero})", 3), ("ProbePoint(100.0,0.0,0.0,0.0,0.0,2.0)", 3),
    ("ScanLine(1,0)", 3), ("LineStatus(-1)", 3),
]  # Resend(5,3,2) is item 8's, in a subprocess whose memory is limited


@pytest.mark.parametrize(("body", "code"), CONFORMANCE, ids=[b for b, _ in CONFORMANCE])
def test_item19_serial_errors_as_the_document_gives_them(serial_sim, body, code):
    record = sc.pack_targets(np.array([[100.0, 0, 0]]), np.array([[0, 0, 1.0]]))
    blocks = {"b": record, "b33": record * 33,
              "zero": sc.pack_targets(np.array([[100.0, 0, 0]]), np.zeros((1, 3)))}
    import base64

    text = body.format(**{k: base64.b64encode(v).decode() for k, v in blocks.items()})
    endpoint, _ = serial_sim
    with closing(_raw(endpoint)) as conn:
        reply = _ask(conn, 4, text)
    assert reply and reply[0].startswith(f"! Error({code},"), (text[:40], reply)


def test_item19_tag_00000_is_not_executed_and_setprobe_is_refused_while_scanning(
        serial_sim, line_targets):
    endpoint, servers = serial_sim
    sim = servers.inst
    with closing(_raw(endpoint)) as conn:
        assert _ask(conn, 0, "Home()")[0].startswith("! Error(3,")
        time.sleep(0.2)
        assert not sim.status().homed  # not executed
        assert _ask(conn, 1, "Home()", 2)[-1] == "%"
        c, n = line_targets(0, 40)
        for first in range(0, 40, 32):
            block = sc.pack_targets(c[first:first + 32], n[first:first + 32])
            assert _ask(conn, 2 + first, sc.call("LoadTargets", 3, first, 40, block), 2) == [
                "&", "%"]
        assert _ask(conn, 50, "ScanLine(3,40)")[0] == "&"
        time.sleep(0.3)
        reply = _ask(conn, 51, "SetProbe(2.0)")
        assert any(r.startswith("! Error(4,") for r in reply), reply
        _ask(conn, 52, "Abort()", 2)
    assert sim.status().probe_radius == 1.0


def test_item14_a_second_serial_tcp_client_is_refused_and_the_first_scans_on(serial_sim,
                                                                             line_targets):
    endpoint, servers = serial_sim
    inst = open_instrument(endpoint + "?timeout=1")
    inst.connect()
    inst.home()
    c, n = line_targets(1, 60)
    finished = {}

    def scan() -> None:
        finished["batches"] = list(inst.scan_line(1, c, n))

    thread = threading.Thread(target=scan, daemon=True)
    thread.start()
    time.sleep(0.3)
    with closing(_raw(endpoint)) as second:
        reply = _ask(second, 1, "Sync(1)", 1)
        assert reply and reply[0].startswith("! Error(5,"), reply
    thread.join(30)
    inst.close()
    assert sum(len(b) for b in finished["batches"]) == 60


def _simulate_once(*args: str) -> tuple[int, str, str]:
    """``toothscan simulate`` that must refuse its arguments (a subprocess with a deadline:
    if it wrongly serves, it is stopped and the test fails)."""
    try:
        done = toothscan("simulate", *args, timeout=30)
    except subprocess.TimeoutExpired:
        pytest.fail(f"simulate {' '.join(args)} served instead of refusing")
    return done.returncode, done.stdout, done.stderr


def test_item14_simulate_binds_loopback_unless_allowed(design_path):
    assert_refused(_simulate_once("--design", str(design_path), "--modbus-tcp", "0.0.0.0:0"),
                   2, "0.0.0.0", "--allow-remote")
    assert_refused(_simulate_once("--design", str(design_path), "--serial",
                                  "socket://0.0.0.0:0"), 2, "0.0.0.0")
    from toothscan.simulator.server_links import bind_host

    host, warning = bind_host("0.0.0.0", "modbus-tcp endpoint", allow_remote=True)
    assert host == "0.0.0.0" and "warning" in warning


# ---- 14, 20: the simulator's Modbus server ---------------------------------------------------


@pytest.fixture
def modbus_sim():
    """A simulator (real time) serving Modbus TCP; yields (host, port, servers)."""
    from toothscan.geometry.design import load_design
    from toothscan.simulator.instrument import SimInstrument, Timing
    from toothscan.simulator.serve import SimServers

    sim = SimInstrument(load_design(ROOT / "examples" / "hypoid-6x37.toml"), seed=1,
                        timing=Timing(accel=1.0))
    servers = SimServers(sim)
    host, port = servers.add_modbus_tcp("127.0.0.1:0").rsplit(":", 1)
    yield host, int(port), servers
    servers.stop()


def _client(host: str, port: int):
    from pymodbus.client import ModbusTcpClient

    client = ModbusTcpClient(host, port=port, timeout=2, retries=0)
    assert client.connect()
    return client


def _exception(rr) -> int:
    return getattr(rr, "exception_code", 0) if rr.isError() else 0


REQUESTS = [  # (what, call on a pymodbus client, the exception docs/modbus-map.md gives)
    ("IR 46", lambda c: c.read_input_registers(46, count=1, device_id=1), 2),
    ("IR 99", lambda c: c.read_input_registers(99, count=1, device_id=1), 2),
    ("IR 168", lambda c: c.read_input_registers(168, count=1, device_id=1), 2),
    ("IR 999", lambda c: c.read_input_registers(999, count=1, device_id=1), 2),
    ("IR 160..169", lambda c: c.read_input_registers(160, count=10, device_id=1), 2),
    ("HR 14", lambda c: c.read_holding_registers(14, count=1, device_id=1), 2),
    ("HR 999", lambda c: c.read_holding_registers(999, count=1, device_id=1), 2),
    ("write HR 14", lambda c: c.write_registers(14, [1], device_id=1), 2),
    ("write HR 5", lambda c: c.write_registers(5, [1], device_id=1), 2),
    ("15 registers at 0", lambda c: c.write_registers(0, [1, 9] + [0] * 13, device_id=1), 2),
    ("FC 6 at 0", lambda c: c.write_register(0, 1, device_id=1), 2),
    ("FC 1", lambda c: c.read_coils(0, count=1, device_id=1), 1),
    ("FC 2", lambda c: c.read_discrete_inputs(0, count=1, device_id=1), 1),
    ("FC 5", lambda c: c.write_coil(0, True, device_id=1), 1),
    ("FC 15", lambda c: c.write_coils(0, [True], device_id=1), 1),
    ("FC 23", lambda c: c.readwrite_registers(read_address=0, read_count=1, write_address=1000,
                                              values=[0], device_id=1), 1),
    ("FC 43", lambda c: c.read_device_information(device_id=1), 1),
    ("token 0", lambda c: c.write_registers(0, [1, 0], device_id=1), 3),
    ("unknown code", lambda c: c.write_registers(0, [9, 7], device_id=1), 3),
    ("unit 7", lambda c: c.read_input_registers(0, count=1, device_id=7), 11),
]


@pytest.mark.parametrize(("what", "request_", "code"), REQUESTS, ids=[r[0] for r in REQUESTS])
def test_item20_modbus_answers_as_the_document_says(modbus_sim, what, request_, code):
    host, port, servers = modbus_sim
    client = _client(host, port)
    try:
        assert _exception(request_(client)) == code
        token = client.read_input_registers(130, count=1, device_id=1).registers[0]
    finally:
        client.close()
    assert token == 0 and not servers.inst.status().homed  # nothing ran


def _scan_line_regs(line_targets, m: int = 60, normals_scale: float = 1.0) -> list[list[int]]:
    from toothscan.drivers import modbus_map as mm

    c, n = line_targets(2, m)
    regs = mm.target_regs(c, n * normals_scale) if normals_scale else None
    if regs is None:
        raw = np.zeros((m, 6), dtype=np.int64)
        raw[:, :3] = np.rint(c * mm.NM_PER_MM)
        regs = mm.i32_to_regs(raw.ravel())
    return [regs[k:k + 120] for k in range(0, len(regs), 120)]


def test_item20_abort_keeps_the_aborted_commands_token_and_zero_normals_are_refused(
        modbus_sim, line_targets):
    from toothscan.drivers import modbus_map as mm

    host, port, servers = modbus_sim
    client = _client(host, port)
    try:
        assert not client.write_registers(0, [mm.CMD_HOME, 1], device_id=1).isError()
        for k, chunk in enumerate(_scan_line_regs(line_targets, normals_scale=0.0)):
            client.write_registers(1000 + 120 * k, chunk, device_id=1)
        zero = client.write_registers(0, [mm.CMD_SCAN_LINE, 2, 0, 7, 0, 60], device_id=1)
        assert _exception(zero) == 3
        for k, chunk in enumerate(_scan_line_regs(line_targets)):
            client.write_registers(1000 + 120 * k, chunk, device_id=1)
        time.sleep(0.1)
        assert not client.write_registers(0, [mm.CMD_SCAN_LINE, 3, 0, 7, 0, 60],
                                          device_id=1).isError()
        time.sleep(0.3)
        assert not client.write_registers(0, [mm.CMD_ABORT, 4], device_id=1).isError()
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:
            token, result, error = client.read_input_registers(130, count=3,
                                                               device_id=1).registers
            if result != mm.RESULT_RUNNING:
                break
            time.sleep(0.02)
    finally:
        client.close()
    assert (token, result, error) == (3, mm.RESULT_ERROR, 8)


def test_item14_a_second_modbus_clients_commands_are_refused_during_a_scan(modbus_sim,
                                                                           line_targets):
    from toothscan.drivers import modbus_map as mm

    host, port, servers = modbus_sim
    inst = open_instrument(f"modbus+tcp://{host}:{port}?timeout=1")
    inst.connect()
    inst.home()
    c, n = line_targets(3, 80)
    got = {}

    def scan() -> None:
        got["batches"] = list(inst.scan_line(4, c, n))

    thread = threading.Thread(target=scan, daemon=True)
    thread.start()
    time.sleep(0.4)
    other = _client(host, port)
    try:
        assert _exception(other.write_registers(0, [mm.CMD_ABORT, 900], device_id=1)) == 6
        assert _exception(other.write_registers(0, [mm.CMD_HOME, 901], device_id=1)) == 6
        assert _exception(other.write_registers(1000, [0] * 12, device_id=1)) == 6
        assert not other.read_input_registers(100, count=68, device_id=1).isError()
    finally:
        other.close()
    thread.join(30)
    inst.close()
    assert sum(len(b) for b in got["batches"]) == 80


# ---- 10, 11: signals and a resume right after a crash ----------------------------------------


def _scan_process(plan: Path, url: str, db: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "toothscan.cli", "scan", "--plan", str(plan),
                             "--instrument", url, "--db", str(db)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_committed(db: Path, n: int, proc: subprocess.Popen, timeout: float = 60) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            pytest.fail(f"scan ended early: {proc.communicate()}")
        if db.exists():
            with closing(sqlite3.connect(db, timeout=5)) as con:
                try:
                    done = con.execute("SELECT count(*) FROM attempts WHERE status='committed'"
                                       ).fetchone()[0]
                except sqlite3.OperationalError:
                    done = 0
            if done >= n:
                return
        time.sleep(0.05)
    proc.kill()
    pytest.fail("scan stalled")


@pytest.mark.slow
@pytest.mark.parametrize(("sig", "reason"), [(signal.SIGTERM, "stopped by SIGTERM"),
                                             (signal.SIGHUP, "stopped by SIGHUP")])
def test_item10_sigterm_and_sighup_stop_like_ctrl_c_and_the_run_id_comes_first(
        plan_path, tmp_path, sig, reason):
    db = tmp_path / "runs.db"
    proc = _scan_process(plan_path, "sim://?accel=1&seed=4", db)
    first = proc.stderr.readline()
    assert first.startswith("toothscan: run ") and first.strip().endswith(" started"), first
    run_id = first.split()[2]
    _wait_committed(db, 1, proc)
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert run_id in out and reason in out
    with closing(sqlite3.connect(db)) as con:
        status, why = con.execute("SELECT status, reason FROM runs").fetchone()
        open_ = con.execute("SELECT count(*) FROM attempts WHERE status='open'").fetchone()[0]
    assert status == "abort" and reason in why and open_ == 0


@pytest.mark.slow
def test_item11_resume_right_after_a_killed_scan_aborts_the_motion_and_goes_on(plan_path,
                                                                              tmp_path):
    proc, endpoints = _simulate("--serial", "socket://127.0.0.1:0", "--accel", "2")
    try:
        endpoint = endpoints[0].split(": ", 1)[1]
        db = tmp_path / "runs.db"
        scan = _scan_process(plan_path, endpoint + "?timeout=1", db)
        run_id = scan.stderr.readline().split()[2]
        _wait_committed(db, 1, scan)
        time.sleep(0.3)  # in the middle of the next line
        scan.kill()
        scan.wait()
        done = toothscan("resume", run_id, "--instrument", endpoint + "?timeout=1", "--db",
                         str(db), timeout=120)
        assert done.returncode == 0, done.stderr
        assert "busy" not in done.stdout
        assert store_runs(db)[run_id] == 24
    finally:
        _stop(proc)


# ---- 15: formula injection -----------------------------------------------------------------


def test_item15_a_forged_flank_never_reaches_a_csv_cell(good, exports, tmp_path):
    records = [json.loads(line) for line in exports["jsonl"].read_text().splitlines()]
    evil = '=HYPERLINK("http://x","y")'
    for line in records[0]["doc"]["plan"]["lines"]:
        line["flank"] = evil
    for r in records:
        if r["name"] == "line_start":
            r["doc"]["flank"] = evil
        r["doc"]["run_id"] = "20200101T000000-beef"
    forged = tmp_path / "evil.jsonl"
    forged.write_text("\n".join(json.dumps(r) for r in records) + "\n")
    assert_refused(cli("import", str(forged), "--db", str(good.path)), 2, f"{forged}:1:")
    assert "20200101T000000-beef" not in store_runs(good.path)
    for run_id in good.runs:
        out = tmp_path / f"{run_id}.csv"
        assert cli("export", run_id, "--db", str(good.path), "--format", "csv", "-o",
                   str(out))[0] == 0
        cells = [c for row in out.read_text().splitlines() for c in row.split(",")]
        assert not any(c[:1] in "=+-@" and not c[1:2].isdigit() for c in cells if c)


# ---- 16: output paths and unwritable stores --------------------------------------------------


def test_item16_scan_into_an_immutable_or_corrupt_store_is_one_line(good, plan_path, tmp_path):
    corrupt = tmp_path / "corrupt.db"
    with closing(sqlite3.connect(good.path)) as con:
        page_size = con.execute("PRAGMA page_size").fetchone()[0]
        root = con.execute("SELECT rootpage FROM sqlite_master WHERE name='samples'"
                           ).fetchone()[0]
    data = bytearray(good.path.read_bytes())
    start = (root - 1) * page_size  # the page a scan writes its samples into is garbage
    data[start:start + page_size] = b"\xa5" * page_size
    corrupt.write_bytes(bytes(data))
    assert_refused(_scan(plan_path, "sim://?accel=0", corrupt), 2, str(corrupt))
    if subprocess.run(["chattr", "+i", str(good.path)], capture_output=True).returncode:
        pytest.skip("chattr +i is not available here")
    try:
        assert_refused(_scan(plan_path, "sim://?accel=0", good.path), 2, str(good.path),
                       "read-only")
        code, out, _ = cli("runs", "--db", str(good.path))
        assert code == 0 and all(run_id in out for run_id in good.runs)
    finally:
        subprocess.run(["chattr", "-i", str(good.path)], check=True)


def test_item16_a_store_on_a_read_only_file_system(good, plan_path, tmp_path):
    ro = tmp_path / "ro"
    _small_fs(ro, "1m")
    try:
        (ro / "runs.db").write_bytes(good.path.read_bytes())
        subprocess.run(["mount", "-o", "remount,ro", str(ro)], check=True)
        assert_refused(_scan(plan_path, "sim://?accel=0", ro / "runs.db"), 2, "runs.db",
                       "cannot be written")
        code, out, err = cli("runs", "--db", str(ro / "runs.db"))
        assert code == 0 and all(run_id in out for run_id in good.runs), err
        assert_refused(cli("plan", str(ROOT / "examples" / "hypoid-6x37.toml"), "-o",
                           str(ro / "p.json")), 2, "not writable")
    finally:
        subprocess.run(["umount", str(ro)], check=True)


OUTPUT_CASES = [(command, target)
                for command in ("design-derive", "plan", "plan-plot", "export", "reprocess",
                                "reconstruct", "scan-jsonl")
                for target in ("missing-dir", "directory", "dev-full")
                # reprocess and reconstruct write a directory, which they create if missing
                if not (command in ("reprocess", "reconstruct") and target == "missing-dir")]


@pytest.mark.parametrize(("command", "target"), OUTPUT_CASES)
def test_item16_output_paths_are_one_line(good, plan_path, design_path, exports, tmp_path,
                                          command, target):
    path = {"missing-dir": str(tmp_path / "none" / "out"), "directory": str(tmp_path),
            "dev-full": "/dev/full"}[target]
    if target == "directory" and command in ("reprocess", "reconstruct"):
        path = str(exports["csv"])  # a directory output onto a file
    run_id = next(iter(good.runs))
    args = {
        "design-derive": ["design", "derive", str(ROOT / "examples" / "hypoid-6x37.blank.toml"),
                          "-o", path],
        "plan": ["plan", str(design_path), "--lines", "3", "--points", "4", "-o", path],
        "plan-plot": ["plan", str(design_path), "--lines", "3", "--points", "4", "-o",
                      str(tmp_path / "p.json"), "--plot", path],
        "export": ["export", run_id, "--db", str(good.path), "--format", "csv", "-o", path],
        "reprocess": ["reprocess", run_id, "--db", str(good.path), "-o", path],
        "reconstruct": ["reconstruct", str(exports["csv"]), "--probe-radius", "1", "-o", path],
        "scan-jsonl": ["scan", "--plan", str(plan_path), "--instrument", "sim://?accel=0",
                       "--db", str(good.path), "--jsonl", path],
    }[command]
    assert_refused(cli(*args), 2, path)
    assert_still_lists(good.path, good.runs)


# ---- 17, 18: inputs and messages ---------------------------------------------------------------


def test_item17_inputs_the_parsers_choked_on(good, design_path, plan_path, exports, tmp_path):
    deep_toml = tmp_path / "deep.toml"
    deep_toml.write_text("a = " + "[" * 100_000 + "]" * 100_000)
    assert_refused(cli("design", "check", str(deep_toml)), 2, str(deep_toml), "nested")
    deep_json = tmp_path / "deep.json"
    deep_json.write_text("[" * 100_000 + "]" * 100_000)
    assert_refused(_scan(deep_json, "sim://?accel=0", good.path), 2, str(deep_json), "nested")
    text = design_path.read_text()
    for old, new, needle in [("shaft_angle_deg = 90.0", "shaft_angle_deg = 1e-300",
                              "shaft_angle_deg"),
                             ("offset_mm = -31.75", "offset_mm = 1e12", "offset_mm"),
                             ("teeth = 37", "teeth = 100000000000000000", "gear.teeth")]:
        bad = tmp_path / "bad.toml"
        bad.write_text(text.replace(old, new))
        assert_refused(cli("design", "check", str(bad)), 2, str(bad), needle)
        assert_refused(cli("plan", str(bad), "-o", str(tmp_path / "p.json")), 2, needle)
    plan = json.loads(plan_path.read_text())
    for edit, needle in [(lambda p: p["lines"][0].__setitem__("tooth", "abc"), "tooth"),
                         (lambda p: p.__setitem__("teeth", 5), "teeth")]:
        data = json.loads(json.dumps(plan))
        edit(data)
        bad = tmp_path / "bad.json"
        bad.write_text(json.dumps(data))
        assert_refused(_scan(bad, "sim://?accel=0", good.path), 2, needle)
    assert_refused(cli("import", str(exports["csv"]), "--db", str(good.path), "--probe-radius",
                       "nan"), 2, "--probe-radius")
    u16 = tmp_path / "u16.csv"
    u16.write_bytes(exports["csv"].read_text().encode("utf-16"))
    assert_refused(cli("import", str(u16), "--db", str(good.path), "--probe-radius", "1"), 2,
                   "UTF-16")
    big = tmp_path / "big.csv"
    big.write_text(exports["csv"].read_text() + "0,0," + "1" * 50_000_000 + ",0,0\n")
    t0 = time.monotonic()
    assert_refused(cli("reconstruct", str(big), "--probe-radius", "1", "-o",
                       str(tmp_path / "o")), 2, str(big))
    assert time.monotonic() - t0 < 10
    assert_still_lists(good.path, good.runs)


def test_item18_clear_messages(good, exports, design_path, tmp_path):
    text = exports["csv"].read_text()
    bom = tmp_path / "bom.csv"
    bom.write_text("\ufeff" + text)
    code, out, err = cli("import", str(bom), "--db", str(good.path), "--probe-radius", "1")
    assert code == 0, err  # a byte-order mark is fine
    semi = tmp_path / "semi.csv"
    semi.write_text("\ufeff" + text.replace(",", ";"))
    assert_refused(cli("import", str(semi), "--db", str(good.path), "--probe-radius", "1"), 2,
                   "separated by ';'")
    rows = [r for r in text.splitlines() if not r.startswith("#")]
    ids = tmp_path / "ids.csv"
    big = [2**53, 2**53 + 1]
    ids.write_text("\n".join([rows[0]] + [f"{big[int(r.split(',')[0]) % 2]},"
                                          + r.split(",", 1)[1] for r in rows[1:]]) + "\n")
    assert_refused(cli("reconstruct", str(ids), "--probe-radius", "1", "-o",
                       str(tmp_path / "o")), 2, "outside 0..4294967295")
    assert_refused(_simulate_once("--design", str(design_path), "--modbus-tcp", "[::]:0"), 2,
                   "not a loopback address")
    import socket

    with closing(socket.create_server(("127.0.0.1", 0))) as taken:
        port = taken.getsockname()[1]
        assert_refused(_simulate_once("--design", str(design_path), "--modbus-tcp",
                                      f"127.0.0.1:{port}"), 2, "Address already in use")


# ---- 21: the documents say what an integrator needs --------------------------------------------


def test_item21_the_protocol_documents_state_the_numbers_the_code_uses():
    from toothscan.drivers.modbus_driver import LINE_TIMEOUT_S as MB_LINE
    from toothscan.drivers.serial_driver import LINE_TIMEOUT_S, MOTION_TIMEOUT_S
    from toothscan.simulator.instrument import PRETRAVEL, SEARCH
    from toothscan.simulator.serial_server import KEEP_LINES
    from toothscan.simulator.server_links import E_CONTROLLED

    serial = (ROOT / "docs" / "serial-protocol.md").read_text()
    modbus = (ROOT / "docs" / "modbus-map.md").read_text()
    assert f"last **{KEEP_LINES}** lines" in serial
    assert PRETRAVEL == SEARCH == 2.0 and "2 mm before it along the normal" in serial
    assert f"| `line_timeout` | {LINE_TIMEOUT_S:g} |" in serial and MB_LINE == LINE_TIMEOUT_S
    assert f"| `motion_timeout` | {MOTION_TIMEOUT_S:g} |" in serial
    assert "`Sync` does not reset them" in serial and "±2147" in serial
    assert f"| {E_CONTROLLED} | `Error` | another client controls this endpoint" in serial
    for statement in ("What survives a reset", "how a host leaves the alarm state", "un-homes"):
        assert statement in serial
    for statement in ("30001", "40001", "exception 11", "### Requests and exceptions",
                      "### Several masters", "### Reset", "does **not** take the token",
                      "un-homes", "±2147"):
        assert statement in modbus, statement
