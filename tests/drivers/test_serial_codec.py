"""The serial-protocol codec: framing, CRC, arguments, sample and target records; fuzzed."""

from __future__ import annotations

import base64
import binascii

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from toothscan.drivers import serial_codec as sc
from toothscan.geometry.errors import BadInput


def test_frame_layout_and_crc_are_as_documented():
    frame = sc.encode_frame(12, "Home()")
    assert frame == b"00012 Home()*" + b"%08X" % binascii.crc32(b"00012 Home()") + b"\n"
    assert frame == b"00012 Home()*7EACF80C\n"  # the worked example of docs/serial-protocol.md
    f = sc.decode_frame(frame)
    assert (f.tag, f.body, f.kind) == (12, "Home()", "C")
    assert sc.decode_frame(frame[:-1] + b"\r\n") == f
    assert sc.decode_frame(sc.encode_frame(5, "& ")).kind == "&"


@pytest.mark.parametrize("line, why", [
    (b"00012 Home()*00000000\n", "checksum"),
    (b"00012 Home()\n", "checksum"),
    (b"0012 Home()*" + sc.crc32_hex(b"0012 Home()") + b"\n", "tag"),
    (b"00012Home()*" + sc.crc32_hex(b"00012Home()") + b"\n", "tag"),
    (b"00012 \x01()*" + sc.crc32_hex(b"00012 \x01()") + b"\n", "ASCII"),
    (b"x" * 3000 + b"\n", "longer"),
])
def test_decode_rejects_malformed_lines_with_one_line_message(line, why):
    with pytest.raises(BadInput, match=why) as info:
        sc.decode_frame(line)
    assert "\n" not in str(info.value)


def test_encode_refuses_what_cannot_be_framed():
    for tag, body in [(100000, "A()"), (-1, "A()"), (1, ""), (1, "a*b"), (1, "é"), (1, "x" * 3000)]:
        with pytest.raises(BadInput):
            sc.encode_frame(tag, body)


def test_call_and_parse_call_round_trip():
    body = sc.call("Identity", "toothscan-sim", 1.0, 7, b"\x00\x01\x02")
    assert body == 'Identity("toothscan-sim",1.0,7,AAEC)'
    name, args = sc.parse_call(body)
    assert name == "Identity" and args == ['"toothscan-sim"', "1.0", "7", "AAEC"]
    assert sc.arg_str(args[0], "m") == "toothscan-sim" and sc.arg_float(args[1], "r") == 1.0
    assert sc.parse_call('Error(3,"a, b")')[1] == ["3", '"a, b"']
    assert sc.parse_call("Home()") == ("Home", [])
    for bad in ["Home", "Home(", 'E("x)', "E(1,)", "E(1,,2)", "(1)"]:
        with pytest.raises(BadInput):
            sc.parse_call(bad)
    with pytest.raises(BadInput):
        sc.call("X", 'quote"')
    with pytest.raises(BadInput):
        sc.call("X", float("nan"))


def test_samples_round_trip_on_the_nm_grid():
    rng = np.random.default_rng(0)
    xyz = rng.uniform(-200, 200, (32, 3))
    seq = np.arange(2**32 - 5, 2**32 + 27)
    body = sc.samples_body(seq, np.arange(32), xyz)
    assert len(body) == 4 + 32 * 24  # 18-byte records, 24 base64 characters each
    s, i, p = sc.parse_samples_body(body)
    assert s.tolist() == (seq % 2**32).tolist() and i.tolist() == list(range(32))
    assert np.abs(p - xyz).max() <= 0.5e-6
    assert sc.unwrap_seq(s, 2**32 - 10).tolist() == seq.tolist()
    with pytest.raises(BadInput, match="2147"):
        sc.pack_samples([0], [0], [[3000.0, 0, 0]])


def test_targets_round_trip_and_validation():
    c = np.array([[1.5, -2.25, 100.000001]])
    n = np.array([[0.0, 0.6, 0.8]])
    cq, nq = sc.unpack_targets(sc.pack_targets(c, n))
    assert np.abs(cq - c).max() <= 0.5e-6 and np.abs(nq - n).max() <= 0.5e-9
    with pytest.raises(BadInput):
        sc.pack_targets(c, np.array([[0.0, 0.0, 2.0]]))
    with pytest.raises(BadInput):
        sc.pack_targets(np.array([[np.nan, 0, 0]]), n)


def _valid_frames():
    samples = st.integers(1, 32).map(lambda k: sc.samples_body(
        np.arange(k), np.arange(k), np.linspace(-50, 50, 3 * k).reshape(k, 3)))
    bodies = st.one_of(st.sampled_from(["&", "%", "Home()", 'Error(2,"x")', "% Line(1,2,3,4)"]),
                       samples)
    return st.builds(sc.encode_frame, st.integers(0, 99999), bodies)


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=3000))
def test_random_bytes_never_crash_and_never_validate(data):
    try:
        sc.decode_frame(data)
    except BadInput:
        return
    # a random line can only pass if it happens to carry its own correct CRC-32
    star = data.rstrip(b"\r\n").rfind(b"*")
    assert data.rstrip(b"\r\n")[star + 1 :] == sc.crc32_hex(data.rstrip(b"\r\n")[:star])


@settings(max_examples=400, deadline=None)
@given(_valid_frames(), st.data())
def test_mutated_frames_never_validate(frame, data):
    """Any 1..4 byte changes (or a truncation) of a valid frame are rejected (CRC-32 catches
    every burst of up to 32 bits and, here, every change of up to 4 bytes)."""
    buf = bytearray(frame[:-1])
    if data.draw(st.booleans()):
        pos = data.draw(st.integers(0, len(buf) - 4))
        for k in range(data.draw(st.integers(1, 4))):
            buf[pos + k] ^= data.draw(st.integers(1, 255))
    else:
        buf = buf[: data.draw(st.integers(0, len(buf) - 1))]
    with pytest.raises(BadInput):
        sc.decode_frame(bytes(buf) + b"\n")


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=200))
def test_parse_call_and_arguments_never_crash(text):
    try:
        name, args = sc.parse_call(text)
    except BadInput:
        return
    for a in args:
        for parse in (lambda r: sc.arg_int(r, "a"), lambda r: sc.arg_float(r, "a"),
                      lambda r: sc.arg_str(r, "a"), lambda r: sc.arg_b64(r, "a", 18)):
            try:
                parse(a)
            except BadInput:
                pass


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=400))
def test_sample_frames_with_any_payload_parse_or_fail_cleanly(payload):
    body = "# S " + base64.b64encode(payload).decode()
    try:
        s, i, p = sc.parse_samples_body(body)
    except BadInput:
        assert len(payload) % 18 or not payload
        return
    assert len(s) == len(payload) // 18 and p.shape == (len(s), 3)
