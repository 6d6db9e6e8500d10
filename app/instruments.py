"""Instrument URLs as the tool knows them: the drivers' schemes plus ``sim://``."""

from __future__ import annotations

import os

from toothscan.acquisition.engine import identify
from toothscan.drivers.instrument import Instrument, InstrumentError
from toothscan.drivers.urls import open_instrument as open_driver
from toothscan.drivers.urls import register_scheme
from toothscan.geometry.errors import BadInput


def open_instrument(url: str) -> Instrument:
    """The (unconnected) instrument for ``url``; BadInput for an unknown scheme or bad options."""
    from toothscan.simulator.url import open_sim

    register_scheme("sim", open_sim)
    return open_driver(url)


DEVICE_SCHEMES = ("serial", "modbus+rtu")
"""URL schemes whose path is a local serial device (``serial:///dev/ttyUSB0``)."""


def device_path(url: str) -> str | None:
    """The local device a serial URL names (None for a socket or another scheme)."""
    scheme, sep, rest = url.partition("://")
    if not sep or scheme.lower() not in DEVICE_SCHEMES:
        return None
    path = rest.split("?", 1)[0]
    return path if path.startswith("/") else None


def connect_instrument(url: str) -> Instrument:
    """Open and connect; BadInput if the instrument cannot be reached (a serial device that
    does not exist is named as such)."""
    instrument = open_instrument(url)
    path = device_path(url)
    if path is not None and not os.path.exists(path):
        instrument.close()
        raise BadInput(f"cannot reach instrument {url}: no such device {path}")
    try:
        instrument.connect()
    except (InstrumentError, OSError) as exc:
        instrument.close()
        raise BadInput(f"cannot reach instrument {url}: {exc}") from None
    try:
        identify(instrument)
    except BadInput:
        instrument.close()
        raise
    return instrument
