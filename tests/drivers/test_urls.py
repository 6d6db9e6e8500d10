"""Instrument URLs: parsing, the scheme registry, and one-line BadInput for bad URLs."""

from __future__ import annotations

import pytest

from toothscan.drivers import open_instrument, parse_url, register_scheme, schemes
from toothscan.drivers.modbus_driver import ModbusInstrument
from toothscan.drivers.serial_driver import SerialInstrument
from toothscan.geometry.errors import BadInput


def test_builtin_schemes_open_the_right_driver():
    s = open_instrument("serial:///dev/pts/5?baud=57600&timeout=0.5&retries=2")
    assert isinstance(s, SerialInstrument) and s.link.port_url == "/dev/pts/5"
    assert (s.link.baud, s.timeout, s.retries) == (57600, 0.5, 2)
    assert open_instrument("socket://127.0.0.1:7000").link.port_url == "socket://127.0.0.1:7000"
    m = open_instrument("modbus+tcp://127.0.0.1:5020?unit=3")
    assert isinstance(m, ModbusInstrument) and m.unit == 3
    assert m.make_client().comm_params.port == 5020
    rtu = open_instrument("modbus+rtu://socket://127.0.0.1:5021")
    assert rtu.make_client().comm_params.port == 5021
    assert open_instrument("modbus+rtu:///dev/pts/6?baud=9600&parity=E").make_client(
    ).comm_params.parity == "E"
    assert {"serial", "socket", "rfc2217", "modbus+tcp", "modbus+rtu"} <= set(schemes())


def test_register_scheme_adds_a_factory():
    made = []
    register_scheme("fake", lambda url, **opts: made.append((url, opts)) or "instrument")
    assert open_instrument("fake://x?y=1", speed=2) == "instrument"
    assert made == [("fake://x?y=1", {"speed": 2})]
    assert parse_url("FAKE://host:1?a=b").options == {"a": "b"}


@pytest.mark.parametrize("url, message", [
    ("nope://x", "unknown scheme 'nope'"),
    ("/dev/ttyUSB0", "has no scheme"),
    ("serial://dev/tty", "absolute device path"),
    ("serial:///dev/tty?baud=fast", "baud='fast' is not a number"),
    ("serial:///dev/tty?baud=10", "baud=10 outside"),
    ("modbus+tcp://127.0.0.1:99999", "port '99999'"),
    ("modbus+tcp://:502", "has no host"),
    ("modbus+tcp://127.0.0.1:502?unit=300", "unit=300 outside"),
    ("modbus+rtu://dev", "device path or socket"),
    ("modbus+rtu:///dev/x?parity=Q", "parity='Q'"),
    ("socket://127.0.0.1:7000?timeout=-1", "timeout=-1 outside"),
])
def test_bad_urls_raise_one_line_bad_input(url, message):
    with pytest.raises(BadInput, match=message.replace("(", r"\(").replace("?", r"\?")) as info:
        open_instrument(url)
    assert "\n" not in str(info.value)
