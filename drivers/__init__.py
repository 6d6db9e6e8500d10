"""toothscan drivers: the Instrument interface, protocol codecs, transports and drivers.

``open_instrument(url)`` creates the driver for an instrument URL; ``register_scheme`` adds
schemes (the in-process ``sim://`` is registered by ``acquisition``).
"""

from toothscan.drivers.modbus_driver import factory_modbus
from toothscan.drivers.serial_driver import factory_serial
from toothscan.drivers.urls import open_instrument, parse_url, register_scheme, schemes

for _scheme in ("serial", "socket", "rfc2217"):
    register_scheme(_scheme, factory_serial)
for _scheme in ("modbus+tcp", "modbus+rtu"):
    register_scheme(_scheme, factory_modbus)

__all__ = ["open_instrument", "parse_url", "register_scheme", "schemes"]
