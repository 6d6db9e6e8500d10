"""The simulator's serial-protocol server, byte for byte over a real pseudo-terminal and TCP:
replies, the reply cache, error replies, pacing, faults, and a clean stop mid-scan."""

from __future__ import annotations

import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import serial
from ptys import ptys_held

from toothscan.drivers import serial_codec as sc
from toothscan.geometry.design import load_design
from toothscan.geometry.errors import BadInput
from toothscan.geometry.flank import nominal_flank
from toothscan.simulator.faults import FaultConfig
from toothscan.simulator.instrument import SimInstrument, Timing
from toothscan.simulator.serve import SimServers

DESIGN = Path(__file__).resolve().parents[2] / "examples" / "hypoid-6x37.toml"


@pytest.fixture(scope="module")
def design():
    return load_design(DESIGN)


@pytest.fixture(scope="module")
def targets(design):
    flank = nominal_flank(design, member="gear", side="convex")

    def make(m: int) -> tuple[np.ndarray, np.ndarray]:
        p, n = flank.evaluate(np.zeros(m), np.linspace(-0.8, 0.8, m))
        return p + n, n

    return make


def make_sim(design, faults: str = "", **timing) -> SimInstrument:
    return SimInstrument(design, seed=1, faults=FaultConfig.parse(faults, seed=1),
                         timing=Timing(**({"accel": None} | timing)))


class Port:
    """A raw pyserial client: write frames, read lines."""

    def __init__(self, url: str) -> None:
        self.ser = serial.serial_for_url(url, baudrate=115200, timeout=0.05)

    def send(self, tag: int, body: str) -> None:
        self.ser.write(sc.encode_frame(tag, body))

    def lines(self, n: int, timeout: float = 3.0) -> list[bytes]:
        out: list[bytes] = []
        buf = b""
        end = time.monotonic() + timeout
        while len(out) < n and time.monotonic() < end:
            buf += self.ser.read(4096)
            while b"\n" in buf and len(out) < n:
                line, buf = buf.split(b"\n", 1)
                out.append(line + b"\n")
        return out

    def close(self) -> None:
        self.ser.close()


@pytest.fixture
def pty_server(design):
    made = []

    def start(sim=None, **kw):
        sim = sim or make_sim(design)
        srv = SimServers(sim, faults=sim.faults, **({"pacing": False} | kw))
        port = Port(srv.add_serial("pty"))
        made.append((srv, port))
        return sim, srv, port

    yield start
    for srv, port in made:
        port.close()
        srv.stop()


def test_identify_replies_byte_for_byte(pty_server):
    _, _, port = pty_server()
    port.send(1, "Identify()")
    assert port.lines(3) == [
        sc.encode_frame(1, "&"),
        sc.encode_frame(1, '# Identity("toothscan-sim","0.1.0","toothscan-serial/1",'
                           '"SIM-000001",1.0)'),
        sc.encode_frame(1, "%")]


def test_same_tag_is_answered_from_the_cache_not_run_again(pty_server, targets):
    sim, _, port = pty_server()
    port.send(1, "Home()")
    assert port.lines(2)[-1] == sc.encode_frame(1, "%")
    c, n = targets(3)
    body = sc.call("ProbePoint", *c[1], *n[1])
    port.send(2, body)
    first = port.lines(3)
    assert sc.decode_frame(first[1]).body.startswith("# Point(")
    count = len(sim.record)
    port.send(2, body)
    assert port.lines(3) == first and len(sim.record) == count
    port.send(3, body)  # a new tag runs again
    assert len(port.lines(3)) == 3 and len(sim.record) == count + 1


@pytest.mark.parametrize("line, reply", [
    (b"00004 Home()*00000000\n", '00000 ! Error(1,"frame failed validation")'),
    (sc.encode_frame(4, "Fly()"), "00004 ! Error(2,"),
    (sc.encode_frame(4, "SetProbe(abc)"), "00004 ! Error(3,"),
    (sc.encode_frame(4, "SetProbe(50.0)"), "00004 ! Error(3,"),
    (sc.encode_frame(4, "ScanLine(3,10)"), "00004 ! Error(6,"),
    (sc.encode_frame(4, "Resend(3,0,5)"), "00004 ! Error(7,"),
    (sc.encode_frame(4, "LoadTargets(3,0,1,AAAA)"), "00004 ! Error(3,"),
])
def test_error_replies(pty_server, line, reply):
    _, _, port = pty_server()
    port.ser.write(line)
    got = [ln for ln in port.lines(2, timeout=0.3) if b"!" in ln]
    assert got and got[0].decode().startswith(reply)
    sc.decode_frame(got[0])


def test_busy_while_scanning_and_status_answered_meanwhile(pty_server, design, targets):
    sim = make_sim(design, sample_rate=40.0, scan_speed=1e3, axis_speed=1e6, accel=1.0)
    _, _, port = pty_server(sim)
    c, n = targets(20)
    port.send(1, "Home()")
    port.lines(2)
    port.send(2, sc.call("LoadTargets", 3, 0, 20, sc.pack_targets(c, n)))
    port.lines(2)
    port.send(3, "ScanLine(3,20)")
    assert port.lines(1) == [sc.encode_frame(3, "&")]
    port.send(4, "Home()")
    port.send(5, "Status()")
    got = port.lines(4)
    assert sc.decode_frame(got[0]).body.startswith("! Error(4,")
    assert any(sc.decode_frame(g).body.startswith('# Status("scanning"') for g in got)


def test_pacing_holds_output_to_baud_over_ten(pty_server, design, targets):
    sim, srv, port = pty_server(make_sim(design), pacing=True, baud=115200)
    c, n = targets(96)
    port.send(1, "Home()")
    port.lines(2)
    port.send(2, sc.call("LoadTargets", 0, 0, 96, sc.pack_targets(c[:32], n[:32])))
    port.send(3, sc.call("LoadTargets", 0, 32, 96, sc.pack_targets(c[32:64], n[32:64])))
    port.send(4, sc.call("LoadTargets", 0, 64, 96, sc.pack_targets(c[64:], n[64:])))
    port.lines(6)
    before = srv.serial[0].bytes_out
    t0 = time.monotonic()
    port.send(5, "ScanLine(0,96)")
    lines = port.lines(5)
    dt = time.monotonic() - t0
    sent = srv.serial[0].bytes_out - before
    assert len(lines) == 5 and sent == sum(len(x) for x in lines) and sent > 2300
    assert sent / 11520 * 0.9 < dt < sent / 11520 * 1.5 + 0.1


def test_corrupt_and_drop_faults_are_applied_per_frame(pty_server, design):
    sim = make_sim(design, "corrupt=1")
    _, _, port = pty_server(sim)
    port.send(1, "Identify()")
    got = port.lines(3)
    assert len(got) >= 2
    for line in got:
        with pytest.raises(BadInput):
            sc.decode_frame(line)
    assert sim.faults.fired["corrupt"] >= 3
    sim2 = make_sim(design, "drop=1")
    _, _, port2 = pty_server(sim2)
    port2.send(1, "Identify()")
    assert port2.lines(1, timeout=0.5) == [] and sim2.faults.fired["drop"] == 3


def test_tcp_disconnect_fault_closes_the_connection(design):
    sim = make_sim(design, "disconnect=1")
    with SimServers(sim, faults=sim.faults, pacing=False) as srv:
        host, port = srv.add_serial("socket://127.0.0.1:0").removeprefix("socket://").split(":")
        with socket.create_connection((host, int(port)), timeout=2) as s:
            s.sendall(sc.encode_frame(1, "Identify()"))
            assert s.recv(100) == b""  # closed by the server instead of answering
    assert sim.faults.fired["disconnect"] >= 1


def test_stop_mid_scan_releases_pty_port_and_threads(design, targets):
    sim = make_sim(design, sample_rate=20.0, scan_speed=1e3, axis_speed=1e6, accel=1.0)
    ptys_before = ptys_held()
    srv = SimServers(sim, pacing=True)
    path = srv.add_serial("pty")
    tcp = srv.add_serial("socket://127.0.0.1:0").removeprefix("socket://")
    port = Port(path)
    c, n = targets(40)
    port.send(1, "Home()")
    port.lines(2)
    port.send(2, sc.call("LoadTargets", 0, 0, 40, sc.pack_targets(c[:32], n[:32])))
    port.send(3, sc.call("LoadTargets", 0, 32, 40, sc.pack_targets(c[32:], n[32:])))
    port.lines(4)
    port.send(4, "ScanLine(0,40)")
    assert port.lines(1) == [sc.encode_frame(4, "&")]
    time.sleep(0.2)
    assert sim.status().state == "scanning"
    t0 = time.monotonic()
    srv.stop()
    assert time.monotonic() - t0 < 3
    port.close()
    assert ptys_held() == ptys_before  # the master and slave fds are closed
    host, p = tcp.split(":")
    with socket.create_server((host, int(p))):
        pass
    assert not [t for t in threading.enumerate() if t.name.startswith("serial-")]
    assert len([r for r in sim.record if r[1] == 0]) < 40
