"""The Modbus driver against the real simulator over Modbus TCP and Modbus RTU (pseudo-terminal
and RTU-over-TCP), with and without transport faults; samples checked against its record."""

from __future__ import annotations

import threading
import time
from collections import Counter

import numpy as np
import pytest

from toothscan.drivers import open_instrument
from toothscan.drivers.instrument import CommandRejected, InstrumentAborted, InstrumentAlarm
from toothscan.simulator.instrument import Timing


def url_for(srv, kind: str) -> str:
    if kind == "tcp":
        return f"modbus+tcp://{srv.add_modbus_tcp('127.0.0.1:0')}?unit=1"
    if kind == "rtu-socket":
        return f"modbus+rtu://{srv.add_modbus_rtu('socket://127.0.0.1:0')}?unit=1"
    return f"modbus+rtu://{srv.add_modbus_rtu('pty')}?baud=115200&unit=1"


@pytest.mark.parametrize("kind", ["tcp", "rtu-socket", "rtu-pty"])
def test_every_command_over_modbus(kind, make_sim, servers, line_targets, run_lines):
    sim = make_sim()
    srv = servers(sim)
    with open_instrument(url_for(srv, kind)) as inst:
        ident = inst.identify()
        assert (ident.model, ident.protocol_version, ident.serial_number) == (
            "toothscan-sim", "toothscan-mb/1", "SIM-000001")
        assert not inst.status().homed
        inst.home()
        inst.set_probe(1.25)
        st = inst.status()
        assert st.homed and st.state == "idle" and st.probe_radius == 1.25
        inst.set_probe(1.0)
        run_lines(inst, sim, range(3))
        c, n = line_targets(4, 5)
        p = inst.probe_point(c[1], n[1])
        assert sim.record[-1][1] == -1
        np.testing.assert_allclose(p, sim.record[-1][3], atol=5.1e-7)


@pytest.mark.parametrize("kind, faults", [
    ("tcp", "drop=1e-2,disconnect=0.08,delay=0.02,delay_s=0.3"),
    ("rtu-socket", "corrupt=1e-3,drop=1e-2,disconnect=0.08"),
])
def test_fault_run_loses_duplicates_and_corrupts_nothing(kind, faults, make_sim, servers,
                                                         run_lines):
    sim = make_sim(faults, seed=4)
    srv = servers(sim)
    events = []
    url = url_for(srv, kind).replace("unit=1", "unit=1&timeout=0.25&retries=8")
    with open_instrument(url, backoff=0.01) as inst:
        inst.fault_listener = events.append
        inst.home()
        run_lines(inst, sim, range(8))
    fired = sim.faults.fired
    assert fired["disconnect"] >= 4
    assert Counter(e.kind for e in events)["timeout"] >= fired["disconnect"]


def test_heavy_rtu_corruption_is_caught_by_the_crc(make_sim, servers, run_lines):
    sim = make_sim("corrupt=0.05", seed=6)
    srv = servers(sim)
    url = url_for(srv, "rtu-socket").replace("unit=1", "unit=1&timeout=0.25&retries=8")
    with open_instrument(url, backoff=0.0) as inst:
        inst.home()
        run_lines(inst, sim, range(6))
    assert sim.faults.fired["corrupt"] >= 3


def test_alarm_and_busy_over_modbus(make_sim, servers, line_targets):
    sim = make_sim()
    srv = servers(sim)
    with open_instrument(url_for(srv, "tcp")) as inst:
        c, n = line_targets(0, 10)
        with pytest.raises(InstrumentAlarm) as info:  # not homed
            list(inst.scan_line(0, c, n))
        assert info.value.code == 100 and inst.status().state == "alarm"
        inst.home()
        c[3] += [0.0, 0.0, 900.0]
        with pytest.raises(InstrumentAlarm) as info:
            list(inst.scan_line(0, c, n))
        assert info.value.code == 101 and "overtravel" in info.value.text
        with pytest.raises(CommandRejected):  # 0 mm radius: illegal value
            inst._command("set_probe", 2, [0, 0], wait=True)


def test_abort_from_another_thread_and_abandoned_scans_stop_the_probe(make_sim, servers,
                                                                      line_targets):
    sim = make_sim(timing=Timing(sample_rate=50.0, scan_speed=1000.0, axis_speed=1e6, accel=1.0))
    srv = servers(sim)
    with open_instrument(url_for(srv, "tcp")) as inst:
        inst.home()
        c, n = line_targets(0, 100)  # 2 s of scanning
        threading.Timer(0.3, inst.abort).start()
        with pytest.raises(InstrumentAborted):
            list(inst.scan_line(0, c, n))
        assert len([r for r in sim.record if r[1] == 0]) < 100
        it = inst.scan_line(1, c, n)
        next(it)
        it.close()  # the caller gives up on the line: the driver aborts it
        time.sleep(0.1)
        assert sim.status().state == "idle"
        inst.home()  # and the instrument takes the next command


@pytest.mark.parametrize("kind", ["serial", "tcp"])
def test_stuck_probe_alarm_keeps_the_samples_before_it(kind, make_sim, servers, line_targets):
    """The stuck probe repeats its point for 3 samples, then its watchdog alarms (104): the
    samples sent before the alarm arrive once each, in order, as the simulator recorded."""
    sim = make_sim("stuck=0.05", seed=7)
    srv = servers(sim)
    url = f"serial://{srv.add_serial('pty')}" if kind == "serial" else url_for(srv, "tcp")
    with open_instrument(url) as inst:
        inst.home()
        c, n = line_targets(0, 40)
        got = []
        with pytest.raises(InstrumentAlarm) as info:
            for b in inst.scan_line(0, c, n):
                got.append(b)
    assert info.value.code == 104 and "stuck" in info.value.text
    rec = [r for r in sim.record if r[1] == 0]
    assert got  # seed 7: the probe sticks part-way along the line
    idx = np.concatenate([b.index for b in got])
    assert idx.tolist() == list(range(len(idx))) and len(idx) <= len(rec)
    assert np.concatenate([b.seq for b in got]).tolist() == [r[0] for r in rec[:len(idx)]]
