"""docs/ipp-dme.md matches what runs: its URL options, its error mapping, its wire log."""

from __future__ import annotations

import re
from pathlib import Path

from toothscan.drivers.ipp_codec import parse_command, parse_response
from toothscan.drivers.ipp_driver import ALARM_CODES
from toothscan.drivers.ipp_options import OPTIONS

DOC = (Path(__file__).resolve().parents[2] / "docs" / "ipp-dme.md").read_text()


def test_the_url_option_table_lists_every_option():
    section = DOC.split("## URL options")[1].split("\n## ")[0]
    listed = {name for cell in re.findall(r"^\| (`[^|]*`) \|", section, re.M)
              for name in re.findall(r"`([a-z_]+)`", cell)}
    assert listed == set(OPTIONS)


def test_the_error_table_names_the_alarm_codes():
    row = next(line for line in DOC.splitlines() if "`InstrumentAlarm`" in line)
    codes = {int(c) for c in re.findall(r"\b(\d{3,4})\b", row.split("any severity 9")[0])}
    assert codes == set(ALARM_CODES)


def test_the_wire_log_example_is_i_plus_plus():
    lines = re.findall(r"^\S+Z ([<>]) (.*)$", DOC, re.M)
    assert len(lines) == 4
    for direction, text in lines:
        parse_command(text) if direction == ">" else parse_response(text)
