"""The protocol documents match what runs: every example frame in docs/serial-protocol.md
validates and decodes as the text says; the register table of docs/modbus-map.md agrees with
drivers/modbus_map.py."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from toothscan.drivers import modbus_map as mm
from toothscan.drivers import serial_codec as sc

DOCS = Path(__file__).resolve().parents[2] / "docs"


def test_serial_doc_examples_validate_and_decode():
    text = (DOCS / "serial-protocol.md").read_text()
    frames = [sc.decode_frame(m.encode()) for m in re.findall(r"(?:host|inst): (\d{5} .*)", text)]
    assert len(frames) == 7
    samples = [f for f in frames if f.body.startswith("# S ")][0]
    seq, index, xyz = sc.parse_samples_body(samples.body)
    assert seq.tolist() == [100, 101] and index.tolist() == [0, 1]
    np.testing.assert_allclose(xyz, [[115.834010, 6.711626, -32.875146],
                                     [115.8996, 6.7996, -32.5004]], atol=1e-9)
    assert sc.encode_frame(12, "Home()").decode().strip() in text


def test_modbus_doc_addresses_match_the_map():
    text = (DOCS / "modbus-map.md").read_text()
    for addr, name in [(mm.IR_MODEL, "model"), (mm.IR_FIRMWARE, "firmware"),
                       (mm.IR_SERIAL, "serial number"), (mm.IR_PROTOCOL, "protocol"),
                       (mm.IR_RADIUS, "probe (ball) radius"), (mm.IR_CMD_TOKEN, "token"),
                       (mm.IR_POINT, "sequence number of the last probed point")]:
        assert re.search(rf"^\| {addr} \|[^\n]*{re.escape(name)}", text, re.M), (addr, name)
    assert mm.PROTOCOL in text and f"{mm.RING_SLOTS}" in text
    assert mm.IR_RING + mm.RING_SLOTS * mm.RECORD_REGS - 1 == 37863 and "37863" in text
    for field, offset in mm.LINE_FIELDS.items():
        assert re.search(rf"^\| {mm.IR_LINE + offset} \|", text, re.M), field
