"""Instrument URLs and the scheme registry behind :func:`open_instrument`.

Built-in schemes (docs/serial-protocol.md, docs/modbus-map.md, docs/ipp-dme.md):

- ``serial:///dev/ttyUSB0?baud=115200`` — serial protocol on a tty or pseudo-terminal;
- ``socket://127.0.0.1:7000``, ``rfc2217://host:port`` — serial protocol over TCP (pyserial URL);
- ``modbus+tcp://127.0.0.1:5020?unit=1`` — Modbus TCP;
- ``modbus+rtu:///dev/ttyUSB1?baud=115200&parity=N`` — Modbus RTU on a tty;
- ``modbus+rtu://socket://127.0.0.1:5021?unit=1`` — Modbus RTU frames carried over TCP;
- ``ipp://127.0.0.1:1294?tool=Probe1&mode=point`` — a CMM's I++ DME server (docs/ipp-dme.md).

Common query options: ``timeout`` (s, per call), ``retries``. Other schemes (``sim://``) are
added by whoever assembles the tool with :func:`register_scheme`. The built-in drivers are
imported when a URL of theirs is opened, not before (pymodbus and pyserial load slowly).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass, field
from urllib.parse import parse_qsl

from toothscan.drivers.instrument import Instrument
from toothscan.geometry.errors import BadInput

Factory = Callable[..., Instrument]
_REGISTRY: dict[str, Factory] = {}
_BUILT_IN = {  # scheme -> (module, factory function), imported on first use
    "serial": ("toothscan.drivers.serial_driver", "factory_serial"),
    "socket": ("toothscan.drivers.serial_driver", "factory_serial"),
    "rfc2217": ("toothscan.drivers.serial_driver", "factory_serial"),
    "modbus+tcp": ("toothscan.drivers.modbus_driver", "factory_modbus"),
    "modbus+rtu": ("toothscan.drivers.modbus_driver", "factory_modbus"),
    "ipp": ("toothscan.drivers.ipp_driver", "factory_ipp"),
}


@dataclass(frozen=True)
class InstrumentURL:
    """A parsed instrument URL: scheme, target (path or host:port) and query options."""

    url: str
    scheme: str
    target: str
    options: dict[str, str] = field(default_factory=dict)

    def host_port(self, default_port: int) -> tuple[str, int]:
        """(host, port) of a ``host:port`` target."""
        host, _, port = self.target.rpartition(":")
        if ":" not in self.target:
            host, port = self.target, str(default_port)
        if not host.strip("[]"):
            raise BadInput(f"instrument URL {self.url!r} has no host")
        if not port.isdigit() or not 0 < int(port) < 65536:
            raise BadInput(f"instrument URL {self.url!r}: port {port!r} is not 1..65535")
        return host.strip("[]"), int(port)

    def number(self, key: str, default: float, lo: float, hi: float) -> float:
        """A numeric query option in lo..hi."""
        raw = self.options.get(key)
        if raw is None:
            return default
        try:
            value = float(raw)
        except ValueError:
            raise BadInput(f"instrument URL {self.url!r}: {key}={raw!r} is not a number") from None
        if not lo <= value <= hi:
            raise BadInput(f"instrument URL {self.url!r}: {key}={raw} outside {lo:g}..{hi:g}")
        return value


def parse_url(url: str) -> InstrumentURL:
    """Split an instrument URL; BadInput if it has no scheme or no target."""
    if not isinstance(url, str) or "://" not in url:
        raise BadInput(f"instrument URL {url!r} has no scheme (expected e.g. serial:///dev/ttyUSB0)")
    scheme, _, rest = url.partition("://")
    scheme = scheme.lower()
    rest, _, query = rest.partition("?")
    try:
        options = dict(parse_qsl(query, keep_blank_values=True, strict_parsing=bool(query)))
    except ValueError:
        raise BadInput(f"instrument URL {url!r}: query {query!r} is malformed") from None
    return InstrumentURL(url, scheme, rest, options)


def register_scheme(scheme: str, factory: Factory) -> None:
    """Make ``scheme://...`` URLs open with ``factory(url, **opts)``."""
    _REGISTRY[scheme.lower()] = factory


def schemes() -> list[str]:
    """Known URL schemes (built-in and registered), sorted."""
    return sorted(set(_REGISTRY) | set(_BUILT_IN))


def open_instrument(url: str, **opts: object) -> Instrument:
    """Create (not yet connected) the instrument driver for ``url``."""
    parsed = parse_url(url)
    factory = _REGISTRY.get(parsed.scheme)
    if factory is None and parsed.scheme in _BUILT_IN:
        module, name = _BUILT_IN[parsed.scheme]
        factory = getattr(importlib.import_module(module), name)
    if factory is None:
        raise BadInput(
            f"instrument URL {url!r}: unknown scheme {parsed.scheme!r} "
            f"(known: {', '.join(schemes())})"
        )
    return factory(url, **opts)
