"""The simulator's Modbus servers: read by mbpoll (an independent master), register contents
as docs/modbus-map.md says, faults applied in the server, ports released on stop."""

from __future__ import annotations

import re
import shutil
import socket
import subprocess
from pathlib import Path

import numpy as np
import pytest
from ptys import ptys_held
from pymodbus.client import ModbusTcpClient

from toothscan.geometry.design import load_design
from toothscan.simulator.faults import FaultConfig
from toothscan.simulator.instrument import SimInstrument, Timing
from toothscan.simulator.serve import SimServers

DESIGN = Path(__file__).resolve().parents[2] / "examples" / "hypoid-6x37.toml"
MBPOLL = shutil.which("mbpoll")


@pytest.fixture(scope="module")
def design():
    return load_design(DESIGN)


@pytest.fixture
def sim(design):
    return SimInstrument(design, seed=2, probe_radius=1.5, timing=Timing(accel=None),
                         faults=FaultConfig())


def mbpoll(port: int, table: str, ref: int, count: int, *extra: str) -> list[int]:
    out = subprocess.run([MBPOLL, "-m", "tcp", "-p", str(port), "-a", "1", "-0", "-t", table,
                          "-r", str(ref), "-c", str(count), "-1", "-o", "2", *extra,
                          "127.0.0.1"], capture_output=True, text=True, timeout=20)
    assert out.returncode == 0, out.stdout + out.stderr
    return [int(v) for v in re.findall(r"^\[\d+\]:\s+(-?\d+)", out.stdout, re.M)]


@pytest.mark.skipif(MBPOLL is None, reason="mbpoll not installed (apt mbpoll)")
def test_mbpoll_reads_identity_status_and_holding_registers(sim):
    with SimServers(sim, pacing=False) as srv:
        port = int(srv.add_modbus_tcp("127.0.0.1:0").rsplit(":", 1)[1])
        assert mbpoll(port, "3", 0, 2) == [0x5453, 1]
        model = mbpoll(port, "3", 2, 7)
        text = b"".join(v.to_bytes(2, "big") for v in model).decode()
        assert text.rstrip("\0") == "toothscan-sim"
        assert mbpoll(port, "3:int", 120, 1, "-B") == [1_500_000]  # radius 1.5 mm in nm
        assert mbpoll(port, "3", 100, 2) == [0, 0]  # idle, not homed
        assert mbpoll(port, "4", 0, 3) == [0, 0, 0]


@pytest.mark.skipif(MBPOLL is None, reason="mbpoll not installed (apt mbpoll)")
def test_mbpoll_reads_modbus_rtu_on_the_pseudo_terminal(sim):
    with SimServers(sim, pacing=False) as srv:
        path = srv.add_modbus_rtu("pty")
        out = subprocess.run([MBPOLL, "-m", "rtu", "-b", "115200", "-P", "none", "-a", "1",
                              "-0", "-t", "3", "-r", "0", "-c", "2", "-1", "-o", "2", path],
                             capture_output=True, text=True, timeout=20)
    assert out.returncode == 0, out.stdout + out.stderr
    assert re.findall(r"^\[\d+\]:\s+(\d+)", out.stdout, re.M) == ["21587", "1"]


@pytest.mark.skipif(MBPOLL is None, reason="mbpoll not installed (apt mbpoll)")
def test_mbpoll_writes_a_home_command(sim):
    with SimServers(sim, pacing=False) as srv:
        port = int(srv.add_modbus_tcp("127.0.0.1:0").rsplit(":", 1)[1])
        out = subprocess.run([MBPOLL, "-m", "tcp", "-p", str(port), "-a", "1", "-0", "-t", "4",
                              "-r", "0", "127.0.0.1", "1", "77"], capture_output=True, text=True,
                             timeout=20)
        assert out.returncode == 0, out.stdout + out.stderr
        for _ in range(50):
            if mbpoll(port, "3", 130, 2) == [77, 2]:
                break
        assert mbpoll(port, "3", 100, 2) == [0, 1]  # idle, homed
        assert sim.status().homed


def test_ring_registers_hold_the_samples_as_documented(sim, design):
    from toothscan.geometry.flank import nominal_flank

    flank = nominal_flank(design, member="gear", side="convex")
    p, n = flank.evaluate(np.zeros(5), np.linspace(-0.5, 0.5, 5))
    with SimServers(sim, pacing=False) as srv:
        host, port = srv.add_modbus_tcp("127.0.0.1:0").rsplit(":", 1)
        client = ModbusTcpClient(host, port=int(port), timeout=2, retries=0)
        assert client.connect()
        try:
            client.write_registers(0, [1, 5], device_id=1)  # HOME, token 5
            regs = []
            for j in range(5):
                c = np.rint(np.r_[p[j] + 1.5 * n[j]] * 1e6).astype(int).tolist()
                a = np.rint(n[j] * 1e9).astype(int).tolist()
                for v in c + a:
                    regs += [(v >> 16) & 0xFFFF, v & 0xFFFF]
            for _ in range(200):
                if client.read_input_registers(130, count=2, device_id=1).registers == [5, 2]:
                    break
            client.write_registers(1000, regs, device_id=1)
            client.write_registers(0, [3, 6, 0, 9, 0, 5], device_id=1)  # SCAN_LINE 9, 5 targets
            for _ in range(200):
                line = client.read_input_registers(140, count=14, device_id=1).registers
                if line[2] == 3:
                    break
            assert line[:2] == [0, 9] and line[2] == 3 and line[4:8] == [0, 5, 0, 5]
            first = line[8] << 16 | line[9]
            rec = client.read_input_registers(1000 + 9 * (first % 4096), count=45,
                                              device_id=1).registers
        finally:
            client.close()
    rows = [r for r in sim.record if r[1] == 9]
    for k, (seq, _, index, xyz) in enumerate(rows):
        r = rec[9 * k : 9 * k + 9]
        assert (r[0] << 16 | r[1], r[2]) == (seq, index)
        got = [int.from_bytes(bytes([r[3 + 2 * i] >> 8, r[3 + 2 * i] & 255,
                                     r[4 + 2 * i] >> 8, r[4 + 2 * i] & 255]), "big", signed=True)
               for i in range(3)]
        np.testing.assert_allclose(np.array(got) / 1e6, xyz, atol=5.1e-7)


def test_refused_commands_answer_exception_responses(sim):
    with SimServers(sim, pacing=False) as srv:
        host, port = srv.add_modbus_tcp("127.0.0.1:0").rsplit(":", 1)
        client = ModbusTcpClient(host, port=int(port), timeout=2, retries=0)
        assert client.connect()
        try:
            assert client.write_registers(0, [99, 1], device_id=1).exception_code == 3
            assert client.write_registers(0, [2, 2, 0, 0], device_id=1).exception_code == 3
            assert client.write_registers(1, [2], device_id=1).exception_code == 2
            assert client.read_input_registers(37860, count=10, device_id=1).isError()
        finally:
            client.close()


def test_drop_and_delay_faults_are_applied_in_the_server(design):
    faults = FaultConfig.parse("drop=0.5,delay=0.3,delay_s=0.05", seed=1)
    sim = SimInstrument(design, seed=2, timing=Timing(accel=None), faults=faults)
    with SimServers(sim, faults=faults, pacing=False) as srv:
        host, port = srv.add_modbus_tcp("127.0.0.1:0").rsplit(":", 1)
        answered = 0
        for _ in range(12):
            client = ModbusTcpClient(host, port=int(port), timeout=0.3, retries=0)
            client.connect()
            try:
                answered += not client.read_input_registers(0, count=2, device_id=1).isError()
            except Exception:  # noqa: BLE001 - a dropped reply is a pymodbus exception
                pass
            client.close()
    assert faults.fired["drop"] >= 2 and faults.fired["delay"] >= 1
    assert answered == 12 - faults.fired["drop"]


def test_stop_releases_the_tcp_and_rtu_ports_and_ptys(sim):
    before = ptys_held()
    srv = SimServers(sim, pacing=False)
    tcp = srv.add_modbus_tcp("127.0.0.1:0")
    rtu = srv.add_modbus_rtu("socket://127.0.0.1:0")
    pty = srv.add_modbus_rtu("pty")
    assert Path(pty).exists() and ptys_held() >= before + 4
    srv.stop()
    for endpoint in (tcp, rtu.removeprefix("socket://")):
        host, port = endpoint.rsplit(":", 1)
        with socket.create_server((host, int(port))):  # the port is free again
            pass
    assert ptys_held() == before
