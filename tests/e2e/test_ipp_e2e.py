"""I++ DME end to end, as on the shop floor: ``toothscan simulate --ipp`` in one process,
``toothscan scan|resume|instrument ipp://...`` in others; and what a user gets for a bad
URL, a server that is not I++, a closed port or a server that refuses the session."""

from __future__ import annotations

import http.server
import os
import select
import signal
import socket
import sqlite3
import subprocess
import sys
import threading
import time
from contextlib import closing
from pathlib import Path

import numpy as np
import pytest

from tests.acquisition.helpers import ROOT, toothscan
from toothscan.acquisition.store import RunStore
from toothscan.geometry.design import load_design
from toothscan.geometry.planning import contact_line_plan

DESIGN = ROOT / "examples" / "hypoid-6x37.toml"
ENV = {"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"}


def simulate(*args: str) -> tuple[subprocess.Popen, dict[str, str]]:
    """``toothscan simulate`` serving I++ (and what else ``args`` ask for): (process,
    endpoints by kind)."""
    proc = subprocess.Popen([sys.executable, "-m", "toothscan.cli", "simulate", "--design",
                             str(DESIGN), "--seed", "1", "--ipp", "127.0.0.1:0", *args],
                            cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    want = 1 + sum(a.startswith("--") and a in ("--serial", "--modbus-tcp") for a in args)
    data, deadline = b"", time.monotonic() + 30
    while data.count(b"\n") < want:
        ready, _, _ = select.select([proc.stdout], [], [], max(deadline - time.monotonic(), 0))
        chunk = os.read(proc.stdout.fileno(), 4096) if ready else b""
        if not chunk:
            proc.kill()
            raise AssertionError(f"simulate printed no endpoints: {data!r} {proc.stderr.read()}")
        data += chunk
    return proc, dict(line.split(": ", 1) for line in data.decode().splitlines()[:want])


def stop(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGINT)
    proc.communicate(timeout=20)
    assert proc.returncode == 0


@pytest.fixture(scope="module")
def plan_17x31(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("plan") / "plan.json"
    contact_line_plan(load_design(DESIGN), "convex", lines=17, points=31).save(path)
    return path


@pytest.fixture(scope="module")
def plan_6x12(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("plan") / "plan6.json"
    contact_line_plan(load_design(DESIGN), "convex", lines=6, points=12).save(path)
    return path


def stored(db: Path, run_id: str) -> list[tuple[int, np.ndarray]]:
    with RunStore(db, create=False) as store:
        return [(li.line_id, s["idx"]) for li, _, s in store.committed_lines(run_id)]


@pytest.mark.slow
def test_scan_over_ipp_in_both_modes_stores_each_target_once_and_rebuilds_like_serial(
        plan_17x31, tmp_path):
    from toothscan.rebuild import rebuild

    server, endpoints = simulate("--serial", "pty", "--accel", "0", "--no-pacing")
    db = tmp_path / "runs.db"
    urls = {"ipp-point": f"ipp://{endpoints['ipp']}?mode=point",
            "ipp-scan": f"ipp://{endpoints['ipp']}?mode=scan",
            "serial": f"serial://{endpoints['serial']}"}
    runs = {}
    try:
        for name, url in urls.items():
            proc = toothscan("scan", "--plan", str(plan_17x31), "--instrument", url, "--db",
                             str(db), timeout=300)
            assert proc.returncode == 0, proc.stderr
            assert "success: all 17 lines committed; 17 lines, 527 samples" in proc.stdout
            runs[name] = proc.stdout.split("\n")[0]
    finally:
        stop(server)
    for run_id in runs.values():
        lines = stored(db, run_id)
        assert [line_id for line_id, _ in lines] == list(range(17))
        assert all(np.array_equal(idx, np.arange(31)) for _, idx in lines)
    with sqlite3.connect(db) as con:
        assert con.execute("SELECT count(*), count(DISTINCT run || '/' || line_id || '/' || idx)"
                           " FROM samples").fetchone() == (3 * 527, 3 * 527)
    with RunStore(db, create=False) as store:
        built = {name: rebuild(store, run_id).result for name, run_id in runs.items()}
    reference = built["serial"].model
    g = np.linspace(0.05, 0.95, 25)
    uv = np.stack([a.ravel() for a in np.meshgrid(g, g, indexing="ij")], axis=1)
    for name in ("ipp-point", "ipp-scan"):
        surface = built[name].model.points(uv)
        gap = reference.closest(surface, uv).distance
        assert np.sqrt(np.mean(gap**2)) < 0.6e-3 and np.abs(gap).max() < 2.5e-3, name  # noise
        assert abs(built[name].summary["area_ratio"] - built["serial"].summary["area_ratio"]
                   ) < 0.05


def committed(db: Path) -> int:
    if not db.exists():
        return 0
    with closing(sqlite3.connect(db, timeout=5)) as con:
        try:
            return con.execute("SELECT count(*) FROM attempts WHERE status='committed'"
                               ).fetchone()[0]
        except sqlite3.OperationalError:
            return 0


def test_a_run_killed_mid_line_resumes_over_ipp(plan_6x12, tmp_path):
    server, endpoints = simulate("--accel", "20")
    url = f"ipp://{endpoints['ipp']}"
    db = tmp_path / "runs.db"
    try:
        scan = subprocess.Popen([sys.executable, "-m", "toothscan.cli", "scan", "--plan",
                                 str(plan_6x12), "--instrument", url, "--db", str(db)],
                                cwd=ROOT, env=ENV, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE)
        deadline = time.monotonic() + 60
        while committed(db) < 2:
            assert scan.poll() is None and time.monotonic() < deadline, scan.communicate()
            time.sleep(0.01)
        scan.send_signal(signal.SIGKILL)
        scan.communicate(timeout=10)
        with RunStore(db, create=False) as store:
            (run,) = store.runs()
            assert run["status"] == "interrupted" and 2 <= run["n_lines"] < 6
        resumed = toothscan("resume", run["run_id"], "--instrument", url, "--db", str(db),
                            timeout=120)
        assert resumed.returncode == 0, resumed.stderr
        assert "success" in resumed.stdout
    finally:
        stop(server)
    lines = stored(db, run["run_id"])
    assert [line_id for line_id, _ in lines] == list(range(6))
    assert all(np.array_equal(idx, np.arange(12)) for _, idx in lines)
    with RunStore(db, create=False) as store:
        assert len(store.run(run["run_id"])["sessions"]) == 2


def test_instrument_identify_status_home_over_ipp():
    server, endpoints = simulate("--accel", "0")
    url = f"ipp://{endpoints['ipp']}"
    try:
        identify = toothscan("instrument", url, "identify")
        status = toothscan("instrument", url, "status")
        home = toothscan("instrument", url, "home")
        after = toothscan("instrument", url, "status")
    finally:
        stop(server)
    assert identify.returncode == 0, identify.stderr
    assert "model: I++ DME CartCMM" in identify.stdout
    assert "protocol_version: I++ DME 1.4.3" in identify.stdout
    assert "probe_radius: 1.0" in identify.stdout
    assert status.returncode == 0 and "homed: no" in status.stdout, status.stderr
    assert home.returncode == 0 and home.stdout.strip() == "homed", home.stderr
    assert "homed: yes" in after.stdout and "state: idle" in after.stdout


class _Http(http.server.BaseHTTPRequestHandler):
    def log_message(self, *args: object) -> None:
        pass


def _serve(handler) -> tuple[int, threading.Event]:
    """A TCP server on a free port: ``handler(conn)`` per connection, until the event."""
    listener = socket.create_server(("127.0.0.1", 0))
    listener.settimeout(0.1)
    done = threading.Event()

    def loop() -> None:
        while not done.is_set():
            try:
                conn, _ = listener.accept()
            except TimeoutError:
                continue
            with conn:
                handler(conn)
        listener.close()

    threading.Thread(target=loop, daemon=True).start()
    return listener.getsockname()[1], done


def _refusing(conn: socket.socket) -> None:
    conn.recv(1000)
    conn.sendall(b'00001 &\r\n00001 ! Error(3,0008,"StartSession","Protocol error")\r\n'
                 b"00001 %\r\n")
    conn.recv(1000)


def _silent(conn: socket.socket) -> None:
    conn.recv(1000)
    time.sleep(1.5)


@pytest.fixture
def peers():
    """Ports of: an HTTP server, a server answering ! to StartSession, a silent server and
    a closed port."""
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Http)
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    refusing, stop_refusing = _serve(_refusing)
    silent, stop_silent = _serve(_silent)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        closed = s.getsockname()[1]
    yield {"http": httpd.server_address[1], "refusing": refusing, "silent": silent,
           "closed": closed}
    httpd.shutdown()
    stop_refusing.set()
    stop_silent.set()


@pytest.mark.parametrize("url, code, message", [
    ("ipp://127.0.0.1:99999", 2, "port '99999' is not 1..65535"),
    ("ipp://127.0.0.1:1294?colour=red", 2, "unknown option 'colour'"),
    ("ipp://127.0.0.1:1294?mode=fast", 2, "mode='fast' is not one of point, scan"),
    ("ipp://127.0.0.1:1294?timeout=-1", 2, "timeout=-1 outside"),
    ("ipp://?tool=P", 2, "has no host"),
    ("ipp://127.0.0.1:{http}", 2, "malformed reply"),
    ("ipp://127.0.0.1:{closed}?retries=1", 2, "cannot connect"),
    ("ipp://127.0.0.1:{refusing}", 2, "StartSession: error 8: Protocol error"),
    ("ipp://127.0.0.1:{silent}?timeout=0.5", 2, "StartSession: 00001 not acknowledged"),
])
def test_bad_urls_and_servers_get_one_clear_line(peers, plan_6x12, tmp_path, url, code,
                                                 message):
    url = url.format(**peers)
    t0 = time.monotonic()
    proc = toothscan("scan", "--plan", str(plan_6x12), "--instrument", url, "--db",
                     str(tmp_path / "runs.db"), timeout=60)
    assert time.monotonic() - t0 < 20
    assert proc.returncode == code, proc.stderr
    assert message in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    check = toothscan("instrument", url, "identify", timeout=60)
    assert check.returncode in (1, 2) and len(check.stderr.strip().splitlines()) == 1
    assert "Traceback" not in check.stderr
