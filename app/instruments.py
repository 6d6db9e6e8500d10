"""Instrument URLs as the tool knows them: the drivers' schemes plus ``sim://``."""

from __future__ import annotations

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


def connect_instrument(url: str) -> Instrument:
    """Open and connect; BadInput if the instrument cannot be reached."""
    instrument = open_instrument(url)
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
