"""Byte-level scripts of the Modbus driver: a raw TCP peer checks every request PDU the driver
sends through pymodbus and answers with scripted bytes (PyMeasure ``expected_protocol`` style).
"""

from __future__ import annotations

import socket
import struct
import threading
from contextlib import contextmanager

import numpy as np
import pytest

from toothscan.drivers import modbus_map as mm
from toothscan.drivers.instrument import (
    CommandRejected,
    InstrumentAlarm,
    InstrumentTimeout,
    ProtocolError,
)
from toothscan.drivers.modbus_driver import factory_modbus

SILENT = "silent"  # no answer: the driver must time out, reconnect and retry


def pdu_read(address: int, count: int) -> bytes:
    return struct.pack(">BHH", 4, address, count)


def pdu_regs(fc: int, regs: list[int]) -> bytes:
    return struct.pack(">BB", fc, 2 * len(regs)) + struct.pack(f">{len(regs)}H", *regs)


def pdu_write(address: int, regs: list[int]) -> bytes:
    return struct.pack(">BHHB", 16, address, len(regs), 2 * len(regs)) + struct.pack(
        f">{len(regs)}H", *regs)


def pdu_write_ok(address: int, count: int) -> bytes:
    return struct.pack(">BHH", 16, address, count)


def status_regs(state=0, homed=1, token=0, result=0, error=0, alarm=0, text="",
                line=(0, 0, 0, 0, 0, 0), point=(0, 0, 0, 0)) -> list[int]:
    """Input registers 100..167 as docs/modbus-map.md lays them out."""
    r = [0] * 68
    r[0:3] = [state, homed, alarm]
    raw = text.encode().ljust(32, b"\0")
    r[3:19] = [raw[i] << 8 | raw[i + 1] for i in range(0, 32, 2)]
    r[20:22] = [0x000F, 0x4240]  # probe radius 1.0 mm = 1_000_000 nm
    r[30:33] = [token, result, error]
    line_id, lstate, n, produced, first, last = line
    u32 = lambda v: [v >> 16, v & 0xFFFF]  # noqa: E731
    r[40:54] = u32(line_id) + [lstate, 0] + u32(n) + u32(produced) + u32(first) + u32(last) + \
        u32(first + produced)
    seq, *xyz = point
    r[60:68] = u32(seq) + [v for x in xyz for v in u32(x & 0xFFFFFFFF)]
    return r


class ScriptedPeer:
    """A TCP Modbus peer: checks (unit, PDU) of each request and sends the scripted answer."""

    def __init__(self, script: list[tuple[bytes, bytes | str]]) -> None:
        self.script = list(script)
        self.errors: list[str] = []
        self.connections = 0
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.sock.settimeout(0.1)
        self._stop = False
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        while not self._stop:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                continue
            self.connections += 1
            with conn:
                conn.settimeout(0.1)
                self._talk(conn)

    def _talk(self, conn: socket.socket) -> None:
        buf = b""
        while not self._stop:
            try:
                chunk = conn.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            if not chunk:
                return
            buf += chunk
            while len(buf) >= 7 and len(buf) >= 6 + struct.unpack(">H", buf[4:6])[0]:
                n = 6 + struct.unpack(">H", buf[4:6])[0]
                frame, buf = buf[:n], buf[n:]
                tid, unit, pdu = frame[:2], frame[6], frame[7:]
                if not self.script:
                    self.errors.append(f"unexpected request {pdu.hex()}")
                    return
                expected, answer = self.script.pop(0)
                if pdu != expected or unit != 1:
                    self.errors.append(f"request {pdu.hex()} unit {unit}, expected "
                                       f"{expected.hex()}")
                    return
                if answer == SILENT:
                    return  # close without answering: the driver times out and reconnects
                conn.sendall(tid + struct.pack(">HHB", 0, len(answer) + 1, unit) + answer)

    def close(self) -> None:
        self._stop = True
        self.thread.join(timeout=2)
        self.sock.close()


@contextmanager
def expected_protocol(script: list[tuple[bytes, bytes | str]], retries: int = 2):
    peer = ScriptedPeer(script)
    inst = factory_modbus(f"modbus+tcp://127.0.0.1:{peer.port}?unit=1&timeout=0.2",
                          retries=retries, backoff=0.0, poll=0.0)
    events: list = []
    inst.fault_listener = events.append
    inst.events = events  # type: ignore[attr-defined]
    try:
        yield inst
    finally:
        inst.close()
        peer.close()
    assert peer.errors == [], peer.errors
    assert peer.script == [], f"script not used up: {peer.script[:1]}"


STATUS = pdu_read(100, 68)
CONNECT = (STATUS, pdu_regs(4, status_regs(token=41)))


def test_connect_continues_after_the_instruments_last_token_then_homes():
    script = [CONNECT,
              (pdu_write(0, [mm.CMD_HOME, 42]), pdu_write_ok(0, 2)),
              (STATUS, pdu_regs(4, status_regs(state=1, token=42, result=1))),
              (STATUS, pdu_regs(4, status_regs(token=42, result=2)))]
    with expected_protocol(script) as inst:
        inst.connect()
        inst.home()


def test_identify_reads_the_identity_block():
    ident = [mm.MAGIC, 1] + mm.str_to_regs("acme-gmi", 16) + mm.str_to_regs("2.1", 8) + \
        mm.str_to_regs("SN7", 8) + mm.str_to_regs("toothscan-mb/1", 8) + [0, 4096, 9, 2048]
    script = [CONNECT, (pdu_read(0, 46), pdu_regs(4, ident)),
              (STATUS, pdu_regs(4, status_regs()))]
    with expected_protocol(script) as inst:
        inst.connect()
        i = inst.identify()
    assert (i.model, i.firmware, i.serial_number, i.protocol_version, i.probe_radius) == (
        "acme-gmi", "2.1", "SN7", "toothscan-mb/1", 1.0)


def test_identify_rejects_a_foreign_register_map():
    script = [CONNECT, (pdu_read(0, 46), pdu_regs(4, [0x1234] + [0] * 45))]
    with expected_protocol(script) as inst:
        inst.connect()
        with pytest.raises(ProtocolError, match="not a toothscan register map"):
            inst.identify()


def test_status_decodes_alarm_and_position():
    script = [CONNECT, (STATUS, pdu_regs(4, status_regs(state=3, alarm=102, text="collision")))]
    with expected_protocol(script) as inst:
        inst.connect()
        st = inst.status()
    assert (st.state, st.alarm_code, st.alarm_text, st.probe_radius) == (
        "alarm", 102, "collision", 1.0)


def test_set_probe_writes_radius_in_nm_high_word_first():
    script = [CONNECT, (pdu_write(0, [mm.CMD_SET_PROBE, 42, 0x0016, 0xE360]), pdu_write_ok(0, 4)),
              (STATUS, pdu_regs(4, status_regs(token=42, result=2)))]
    with expected_protocol(script) as inst:
        inst.connect()
        inst.set_probe(1.5)


def test_probe_point_returns_the_point_registers():
    args = mm.target_regs(np.array([[1.0, 2.0, 3.0]]), np.array([[0.0, 0.0, 1.0]]))
    script = [CONNECT, (pdu_write(0, [mm.CMD_PROBE_POINT, 42, *args]), pdu_write_ok(0, 14)),
              (STATUS, pdu_regs(4, status_regs(token=42, result=2,
                                               point=(9, 1_000_000, 2_000_000, -3_000_000))))]
    with expected_protocol(script) as inst:
        inst.connect()
        p = inst.probe_point(np.array([1.0, 2.0, 3.0]), np.array([0.0, 0.0, 1.0]))
    assert p.tolist() == [1.0, 2.0, -3.0]


def test_abort_writes_the_abort_command():
    """ABORT takes no token register (the aborted command keeps its own): the driver writes
    it and does not wait for register 130 to show the ABORT's token."""
    script = [CONNECT, (pdu_write(0, [mm.CMD_ABORT, 42]), pdu_write_ok(0, 2))]
    with expected_protocol(script) as inst:
        inst.connect()
        inst.abort()


def test_connect_aborts_a_motion_left_running_by_an_earlier_session():
    """A scan whose host was killed still runs (busy bit 1 of register 101): connecting
    aborts it and waits until the instrument is free, then reports it."""
    busy = status_regs(homed=3, token=41, result=1)
    script = [(STATUS, pdu_regs(4, busy)),
              (pdu_write(0, [mm.CMD_ABORT, 42]), pdu_write_ok(0, 2)),
              (STATUS, pdu_regs(4, busy)),
              (STATUS, pdu_regs(4, status_regs(token=41, result=3, error=8)))]
    with expected_protocol(script) as inst:
        inst.connect()
    assert [e.kind for e in inst.events] == ["busy"]


def _scan_script(records: list[int], state_after: int = 3) -> list:
    c = np.array([[10.0, 0.0, 0.0], [10.0, 1.0, 0.0]])
    n = np.tile([0.0, 0.0, 1.0], (2, 1))
    return c, n, [
        CONNECT,
        (pdu_write(1000, mm.target_regs(c, n)), pdu_write_ok(1000, 24)),
        (pdu_write(0, [mm.CMD_SCAN_LINE, 42, 0, 5, 0, 2]), pdu_write_ok(0, 6)),
        (STATUS, pdu_regs(4, status_regs(token=42, result=1, line=(5, 2, 2, 0, 0, 0)))),
        (STATUS, pdu_regs(4, status_regs(token=42, result=2, line=(5, state_after, 2, 2, 70, 71)))),
        (pdu_read(1000 + 70 * 9, 18), pdu_regs(4, records)),
    ]


def test_scan_line_uploads_targets_and_reads_the_ring():
    records = mm.record_regs(70, 0, np.array([10.0, 0.0, -0.5])) + \
        mm.record_regs(71, 1, np.array([10.0, 1.0, -0.5]))
    c, n, script = _scan_script(records)
    with expected_protocol(script) as inst:
        inst.connect()
        batches = list(inst.scan_line(5, c, n))
    assert [b.seq.tolist() for b in batches] == [[70, 71]]
    assert batches[0].index.tolist() == [0, 1]
    np.testing.assert_allclose(batches[0].xyz, [[10.0, 0.0, -0.5], [10.0, 1.0, -0.5]])


def test_ring_record_with_the_wrong_sequence_number_is_refused():
    """Re-read (a late answer could be in the way), then refused: the slot was overwritten."""
    records = mm.record_regs(70, 0, np.zeros(3)) + mm.record_regs(4166, 1, np.zeros(3))
    c, n, script = _scan_script(records)
    script += [script[-1]] * 2  # 3 tries in all
    with expected_protocol(script) as inst:
        inst.connect()
        with pytest.raises(ProtocolError, match="ring records"):
            list(inst.scan_line(5, c, n))


def test_alarm_during_the_scan_raises_after_its_samples():
    records = mm.record_regs(70, 0, np.zeros(3)) + mm.record_regs(71, 1, np.zeros(3))
    c, n, script = _scan_script(records, state_after=5)
    script[4] = (STATUS, pdu_regs(4, status_regs(state=3, alarm=101, text="overtravel", token=42,
                                                 result=3, error=101,
                                                 line=(5, 5, 2, 2, 70, 71))))
    with expected_protocol(script) as inst:
        inst.connect()
        got = []
        with pytest.raises(InstrumentAlarm) as info:
            for b in inst.scan_line(5, c, n):
                got.append(b)
    assert info.value.code == 101 and len(got) == 1


def test_exception_response_raises_command_rejected():
    script = [CONNECT, (pdu_write(0, [mm.CMD_HOME, 42]), bytes([0x90, 0x06]))]
    with expected_protocol(script) as inst:
        inst.connect()
        with pytest.raises(CommandRejected) as info:
            inst.home()
    assert info.value.code == 6 and "busy" in str(info.value)


def test_lost_response_reconnects_and_repeats_the_same_token():
    """The repeated write carries the same token, so the instrument does not run it twice."""
    script = [CONNECT, (pdu_write(0, [mm.CMD_HOME, 42]), SILENT),
              (pdu_write(0, [mm.CMD_HOME, 42]), pdu_write_ok(0, 2)),
              (STATUS, pdu_regs(4, status_regs(token=42, result=2)))]
    with expected_protocol(script) as inst:
        inst.connect()
        inst.home()
    assert [e.kind for e in inst.events] == ["timeout"]


def test_dead_instrument_ends_in_a_typed_timeout():
    script = [CONNECT] + [(STATUS, SILENT)] * 3
    with expected_protocol(script, retries=2) as inst:
        inst.connect()
        with pytest.raises(InstrumentTimeout, match="status"):
            inst.status()
