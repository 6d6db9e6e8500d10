"""The serial driver against the real simulator over a pseudo-terminal, a TCP port and a
socat pty pair, with and without transport faults; samples checked against its record."""

from __future__ import annotations

import shutil
import subprocess
import threading
import time
from collections import Counter

import numpy as np
import pytest

from toothscan.drivers import open_instrument
from toothscan.drivers.instrument import InstrumentAborted, InstrumentAlarm
from toothscan.simulator.instrument import Timing


@pytest.mark.parametrize("where", ["pty", "socket://127.0.0.1:0"])
def test_every_command_over_a_real_transport(where, make_sim, servers, line_targets,
                                             run_lines):
    sim = make_sim()
    srv = servers(sim)
    endpoint = srv.add_serial(where)
    url = f"serial://{endpoint}" if where == "pty" else endpoint
    with open_instrument(url + "?timeout=1") as inst:
        ident = inst.identify()
        assert (ident.model, ident.protocol_version) == ("toothscan-sim", "toothscan-serial/1")
        assert inst.status().homed is False
        inst.home()
        inst.set_probe(1.0)
        st = inst.status()
        assert st.homed and st.state == "idle" and st.probe_radius == 1.0
        run_lines(inst, sim, range(3))
        c, n = line_targets(7, 5)
        p = inst.probe_point(c[2], n[2])
        assert sim.record[-1][1] == -1
        np.testing.assert_allclose(p, sim.record[-1][3], atol=1e-12)


@pytest.mark.parametrize("where", ["pty", "socket://127.0.0.1:0"])
def test_fault_run_loses_duplicates_and_corrupts_nothing(where, make_sim, servers, run_lines):
    """corrupt 1e-3 and drop 1e-2 per frame, and about one disconnect per line (a line is
    about 9 reply frames: 2 target uploads, acknowledge, 2 sample frames, done)."""
    sim = make_sim("corrupt=1e-3,drop=1e-2,disconnect=0.11", seed=3)
    srv = servers(sim)
    endpoint = srv.add_serial(where)
    url = f"serial://{endpoint}" if where == "pty" else endpoint
    events = []
    inst = open_instrument(url + "?timeout=0.25&retries=8", backoff=0.01)
    inst.fault_listener = events.append  # from the connect on: every disconnect is seen
    with inst:
        inst.home()
        run_lines(inst, sim, range(8))
    assert sim.faults.fired["disconnect"] >= 4
    kinds = Counter(e.kind for e in events)
    assert kinds["disconnect"] + kinds["timeout"] >= sim.faults.fired["disconnect"]


def test_heavy_corruption_and_drops_are_recovered(make_sim, servers, run_lines):
    sim = make_sim("corrupt=0.05,drop=0.05", seed=5)
    srv = servers(sim)
    events = []
    with open_instrument(srv.add_serial("socket://127.0.0.1:0") + "?timeout=0.25&retries=8",
                         backoff=0.0) as inst:
        inst.fault_listener = events.append
        inst.home()
        run_lines(inst, sim, range(10))
    assert sim.faults.fired["corrupt"] >= 3 and sim.faults.fired["drop"] >= 3
    kinds = Counter(e.kind for e in events)
    assert kinds["corrupt"] >= 1 and kinds["gap"] + kinds["timeout"] >= 3


def test_alarm_raises_after_motion_stopped(make_sim, servers, line_targets):
    sim = make_sim()
    srv = servers(sim)
    with open_instrument(srv.add_serial("socket://127.0.0.1:0")) as inst:
        inst.home()
        c, n = line_targets(0, 10)
        c[4] += [0.0, 0.0, 900.0]  # outside the axis travel
        with pytest.raises(InstrumentAlarm) as info:
            list(inst.scan_line(0, c, n))
        assert info.value.code == 101 and "overtravel" in info.value.text
        assert "ScanLine" in str(info.value)
        st = inst.status()
        assert st.state == "alarm" and st.alarm_code == 101
        inst.home()
        assert inst.status().state == "idle"


def test_abort_from_another_thread_stops_the_scan(make_sim, servers, line_targets):
    sim = make_sim(timing=Timing(sample_rate=50.0, scan_speed=1000.0, axis_speed=1e6, accel=1.0))
    srv = servers(sim)
    with open_instrument(f"serial://{srv.add_serial('pty')}") as inst:
        inst.home()
        c, n = line_targets(0, 100)  # 2 s of scanning
        threading.Timer(0.3, inst.abort).start()
        t0 = time.monotonic()
        with pytest.raises(InstrumentAborted):
            list(inst.scan_line(0, c, n))
        assert time.monotonic() - t0 < 1.5
        assert len([r for r in sim.record if r[1] == 0]) < 100
        it = inst.scan_line(1, c, n)
        next(it)
        it.close()  # the caller gives up on the line: the driver aborts it
        time.sleep(0.1)
        assert sim.status().state == "idle"
        inst.home()  # and the instrument takes the next command


@pytest.mark.skipif(shutil.which("socat") is None, reason="socat not installed (apt socat)")
def test_serial_protocol_across_a_socat_pty_pair(make_sim, servers, run_lines, tmp_path):
    a, b = tmp_path / "ttyV0", tmp_path / "ttyV1"
    proc = subprocess.Popen(["socat", f"PTY,link={a},rawer", f"PTY,link={b},rawer"],
                            stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 5
        while not (a.exists() and b.exists()) and time.monotonic() < deadline:
            time.sleep(0.02)
        sim = make_sim()
        srv = servers(sim)
        srv.add_serial(str(a))
        with open_instrument(f"serial://{b}") as inst:
            assert inst.identify().model == "toothscan-sim"
            inst.home()
            run_lines(inst, sim, range(2))
    finally:
        proc.terminate()
        proc.wait(timeout=5)
