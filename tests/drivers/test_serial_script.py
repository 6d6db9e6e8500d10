"""Byte-level scripts of the serial driver (PyMeasure ``expected_protocol`` style).

Each test lists the exact bytes the driver must write and the bytes the instrument answers;
the script fails on any unexpected, missing or extra write.
"""

from __future__ import annotations

from collections import deque
from contextlib import contextmanager

import numpy as np
import pytest

from toothscan.drivers import serial_codec as sc
from toothscan.drivers.instrument import (
    CommandRejected,
    InstrumentAborted,
    InstrumentAlarm,
    InstrumentTimeout,
    ProtocolError,
)
from toothscan.drivers.serial_driver import SerialInstrument
from toothscan.drivers.transport import LinkDown

DOWN = object()  # in a reply list: the link drops here


def F(tag: int, body: str) -> bytes:
    return sc.encode_frame(tag, body)


def S(tag: int, seq: list[int], index: list[int], xyz: np.ndarray) -> bytes:
    return F(tag, sc.samples_body(np.array(seq), np.array(index), np.asarray(xyz)))


class ScriptedLink:
    """Stands in for the LineTransport: checks every write, plays the scripted replies."""

    def __init__(self, script: list[tuple[bytes, list]]) -> None:
        self.script = list(script)
        self.pending: deque = deque()
        self.opened = 0
        self.is_open = True

    def open(self) -> None:
        self.opened += 1

    def close(self) -> None:
        self.is_open = False

    def write(self, data: bytes) -> None:
        assert self.script, f"unexpected write {data!r}"
        expected, replies = self.script.pop(0)
        assert data == expected, f"wrote {data!r}, expected {expected!r}"
        self.pending.extend(replies)

    def readline(self, timeout: float) -> bytes | None:
        if not self.pending:
            return None
        item = self.pending.popleft()
        if item is DOWN:
            raise LinkDown("scripted disconnect")
        return item


@contextmanager
def expected_protocol(script: list[tuple[bytes, list]], retries: int = 3):
    inst = SerialInstrument("serial:///dev/scripted", ScriptedLink(script), timeout=0.05,
                            retries=retries, backoff=0.0)
    events: list = []
    inst.fault_listener = events.append
    inst.events = events  # type: ignore[attr-defined]
    yield inst
    assert inst.link.script == [], f"script not used up: {inst.link.script[:1]}"


def ok(tag: int, *data: str) -> list[bytes]:
    return [F(tag, "&"), *(F(tag, "# " + d) for d in data), F(tag, "%")]


def test_identify():
    ident = 'Identity("toothscan-sim","0.1.0","toothscan-serial/1","SIM-000001",1.0)'
    with expected_protocol([(F(1, "Identify()"), ok(1, ident))]) as inst:
        i = inst.identify()
    assert (i.model, i.firmware, i.serial_number, i.probe_radius) == (
        "toothscan-sim", "0.1.0", "SIM-000001", 1.0)


def test_identify_rejects_another_protocol():
    ident = 'Identity("x","1","other/9","s",1.0)'
    with expected_protocol([(F(1, "Identify()"), ok(1, ident))]) as inst:
        with pytest.raises(ProtocolError, match="other/9"):
            inst.identify()


def test_status():
    with expected_protocol([(F(1, "Status()"),
                             ok(1, 'Status("alarm",1,1.5,102,"probe collision",1.0,2.0,3.5)'))]
                           ) as inst:
        st = inst.status()
    assert st.state == "alarm" and st.homed and st.probe_radius == 1.5
    assert (st.alarm_code, st.alarm_text, st.position) == (102, "probe collision",
                                                           (1.0, 2.0, 3.5))


def test_home_and_set_probe():
    with expected_protocol([(F(1, "Home()"), ok(1)), (F(2, "SetProbe(1.5)"), ok(2))]) as inst:
        inst.home()
        inst.set_probe(1.5)


def test_probe_point():
    with expected_protocol([(F(1, "ProbePoint(1.0,2.0,3.0,0.0,0.0,1.0)"),
                             ok(1, "Point(7,1.0,2.0,2.0)"))]) as inst:
        p = inst.probe_point(np.array([1.0, 2.0, 3.0]), np.array([0.0, 0.0, 1.0]))
    assert p.tolist() == [1.0, 2.0, 2.0]


def test_abort():
    with expected_protocol([(F(1, "Abort()"), ok(1))]) as inst:
        inst.abort()


def _line(m: int = 3):
    c = np.array([[10.0, 0.0, 0.0], [10.0, 1.0, 0.0], [10.0, 2.0, 0.0]])[:m]
    n = np.tile([0.0, 0.0, 1.0], (m, 1))
    load = F(1, sc.call("LoadTargets", 5, 0, m, sc.pack_targets(c, n)))
    return c, n, load, c - [0, 0, 0.001]


def test_scan_line_streams_samples_in_order():
    c, n, load, xyz = _line()
    script = [(load, ok(1)),
              (F(2, "ScanLine(5,3)"), [F(2, "&"), S(2, [10, 11], [0, 1], xyz[:2]),
                                      S(2, [12], [2], xyz[2:]), F(2, '% Line(5,"done",3,10,12)')])]
    with expected_protocol(script) as inst:
        batches = list(inst.scan_line(5, c, n))
    assert [b.index.tolist() for b in batches] == [[0, 1], [2]]
    assert np.concatenate([b.seq for b in batches]).tolist() == [10, 11, 12]
    np.testing.assert_allclose(np.concatenate([b.xyz for b in batches]), xyz, atol=1e-9)
    assert inst.events == []


def test_lost_sample_frame_is_re_requested_by_sequence_range():
    c, n, load, xyz = _line()
    script = [(load, ok(1)),
              (F(2, "ScanLine(5,3)"), [F(2, "&"), S(2, [10], [0], xyz[:1]),
                                      S(2, [12], [2], xyz[2:]), F(2, '% Line(5,"done",3,10,12)')]),
              (F(3, "Resend(5,11,11)"), [F(3, "&"), S(3, [11], [1], xyz[1:2]), F(3, "%")])]
    with expected_protocol(script) as inst:
        batches = list(inst.scan_line(5, c, n))
    assert [b.index.tolist() for b in batches] == [[0], [1, 2]]
    assert [(e.kind, e.action) for e in inst.events] == [("gap", "Resend")]


def test_corrupt_and_repeated_frames_are_never_accepted():
    c, n, load, xyz = _line()
    good = S(3, [11], [1], xyz[1:2])
    bad = bytearray(S(2, [11], [1], xyz[1:2] + 1.0))
    bad[10] ^= 0x01
    script = [(load, ok(1)),
              (F(2, "ScanLine(5,3)"), [F(2, "&"), S(2, [10], [0], xyz[:1]), bytes(bad),
                                      S(2, [10], [0], xyz[:1]), S(2, [12], [2], xyz[2:]),
                                      F(2, '% Line(5,"done",3,10,12)')]),
              (F(3, "Resend(5,11,11)"), [F(3, "&"), good, F(3, "%")])]
    with expected_protocol(script) as inst:
        batches = list(inst.scan_line(5, c, n))
    got = np.concatenate([b.xyz for b in batches])
    np.testing.assert_allclose(got, xyz, atol=1e-9)  # the corrupt copy (xyz + 1) never got in
    assert [e.kind for e in inst.events] == ["corrupt", "duplicate", "gap"]


def test_lost_done_reply_is_recovered_with_line_status():
    c, n, load, xyz = _line()
    script = [(load, ok(1)),
              (F(2, "ScanLine(5,3)"), [F(2, "&"), S(2, [10, 11, 12], [0, 1, 2], xyz)]),
              (F(3, "LineStatus(5)"), ok(3, 'Line(5,"done",3,10,12)'))]
    with expected_protocol(script) as inst:
        batches = list(inst.scan_line(5, c, n))
    assert np.concatenate([b.index for b in batches]).tolist() == [0, 1, 2]
    assert [e.kind for e in inst.events] == ["timeout"]


def test_dropped_link_mid_scan_reconnects_and_resumes():
    c, n, load, xyz = _line()
    script = [(load, ok(1)),
              (F(2, "ScanLine(5,3)"), [F(2, "&"), S(2, [10], [0], xyz[:1]), DOWN]),
              (F(3, "LineStatus(5)"), ok(3, 'Line(5,"done",3,10,12)')),
              (F(4, "Resend(5,11,12)"), [F(4, "&"), S(4, [11, 12], [1, 2], xyz[1:]), F(4, "%")])]
    with expected_protocol(script) as inst:
        batches = list(inst.scan_line(5, c, n))
    assert np.concatenate([b.index for b in batches]).tolist() == [0, 1, 2]
    assert inst.link.opened == 1
    assert [e.kind for e in inst.events] == ["disconnect", "timeout", "gap"]


def test_lost_acknowledge_is_re_sent_with_the_same_tag():
    """The instrument answers a re-sent tag from its reply cache, so Home runs once."""
    with expected_protocol([(F(1, "Home()"), []), (F(1, "Home()"), ok(1))]) as inst:
        inst.home()
    assert [(e.kind, e.action) for e in inst.events] == [("timeout", "retry 1")]


def test_read_only_commands_retry_with_a_fresh_tag():
    ident = 'Status("idle",1,1.0,0,"",0.0,0.0,0.0)'
    with expected_protocol([(F(1, "Status()"), [F(1, "&")]),
                            (F(2, "Status()"), ok(2, ident))]) as inst:
        assert inst.status().state == "idle"


def test_instrument_checksum_error_makes_the_driver_re_send():
    with expected_protocol([(F(1, "SetProbe(2.0)"), [F(0, '! Error(1,"frame failed validation")')]),
                            (F(1, "SetProbe(2.0)"), ok(1))]) as inst:
        inst.set_probe(2.0)


def test_corrupt_reply_is_discarded_then_re_sent():
    bad = bytearray(F(1, "&"))
    bad[3] ^= 0x20
    with expected_protocol([(F(1, "Home()"), [bytes(bad)]), (F(1, "Home()"), ok(1))]) as inst:
        inst.home()
    assert [e.kind for e in inst.events] == ["corrupt", "timeout"]


def test_no_reply_ends_in_a_typed_timeout_after_bounded_retries():
    with expected_protocol([(F(1, "Home()"), [])] * 3, retries=2) as inst:
        with pytest.raises(InstrumentTimeout, match="Home") as info:
            inst.home()
    assert "serial:///dev/scripted" in str(info.value)


def test_error_reply_raises_command_rejected_with_code():
    with expected_protocol([(F(1, "Home()"), [F(1, "&"), F(1, '! Error(4,"busy")')])]) as inst:
        with pytest.raises(CommandRejected) as info:
            inst.home()
    assert info.value.code == 4 and "busy" in str(info.value) and "Home" in str(info.value)


def test_alarm_mid_scan_raises_after_the_samples_before_it():
    c, n, load, xyz = _line()
    script = [(load, ok(1)),
              (F(2, "ScanLine(5,3)"), [F(2, "&"), S(2, [10], [0], xyz[:1]),
                                      F(2, '! Alarm(102,"probe collision at target 1")')])]
    with expected_protocol(script) as inst:
        got = []
        with pytest.raises(InstrumentAlarm) as info:
            for batch in inst.scan_line(5, c, n):
                got.append(batch)
    assert info.value.code == 102 and "collision" in info.value.text
    assert [b.index.tolist() for b in got] == [[0]]


def test_aborted_scan_raises_instrument_aborted():
    c, n, load, _ = _line()
    script = [(load, ok(1)), (F(2, "ScanLine(5,3)"), [F(2, "&"), F(2, '! Error(8,"aborted")')])]
    with expected_protocol(script) as inst:
        with pytest.raises(InstrumentAborted):
            list(inst.scan_line(5, c, n))


def test_sample_outside_the_line_is_a_protocol_error():
    c, n, load, xyz = _line()
    script = [(load, ok(1)),
              (F(2, "ScanLine(5,3)"), [F(2, "&"), S(2, [10], [7], xyz[:1])])]
    with expected_protocol(script) as inst:
        with pytest.raises(ProtocolError, match="index 7"):
            list(inst.scan_line(5, c, n))


def test_sequence_numbers_wrap_at_two_to_the_32():
    c, n, load, xyz = _line()
    top = 2**32 - 1
    script = [(load, ok(1)),
              (F(2, "ScanLine(5,3)"), [F(2, "&"), S(2, [top], [0], xyz[:1]),
                                      S(2, [1], [2], xyz[2:]),
                                      F(2, f'% Line(5,"done",3,{top},1)')]),
              (F(3, "Resend(5,0,0)"), [F(3, "&"), S(3, [0], [1], xyz[1:2]), F(3, "%")])]
    with expected_protocol(script) as inst:
        batches = list(inst.scan_line(5, c, n))
    assert np.concatenate([b.seq for b in batches]).tolist() == [top, top + 1, top + 2]
    assert np.concatenate([b.index for b in batches]).tolist() == [0, 1, 2]
