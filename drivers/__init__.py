"""toothscan drivers: the Instrument interface, protocol codecs, transports and drivers.

``open_instrument(url)`` creates the driver for an instrument URL (docs/serial-protocol.md,
docs/modbus-map.md); ``register_scheme`` adds schemes (the in-process ``sim://`` is
registered by the application shell, which assembles the tool).
"""

from toothscan.drivers.urls import open_instrument, parse_url, register_scheme, schemes

__all__ = ["open_instrument", "parse_url", "register_scheme", "schemes"]
