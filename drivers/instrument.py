"""The ``Instrument`` interface every driver implements, and the types that cross it.

Coordinates are mm in the gear frame of the plan; normals are unit vectors out of the
material. Every call has a timeout; every failure is an :class:`InstrumentError` subclass
naming the instrument, the command and what came back.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Identity:
    """What the instrument says it is; ``probe_radius`` mm. ``design_hash`` names the design
    of the part the instrument holds where it knows it (the simulator), else ''."""

    model: str
    firmware: str
    protocol_version: str
    serial_number: str
    probe_radius: float
    design_hash: str = ""

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


@dataclass(frozen=True)
class Status:
    """Instrument state 'idle', 'moving', 'scanning' or 'alarm'; alarm code and text in alarm."""

    state: str
    homed: bool
    probe_radius: float
    alarm_code: int = 0
    alarm_text: str = ""
    position: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass
class SampleBatch:
    """Validated probe-centre samples of one line, in target order, each exactly once.

    ``seq``: the instrument's sample sequence numbers (int64); ``index``: target index within
    the line (int32); ``xyz``: probe-centre coordinates, mm, gear frame, shape (k, 3).
    """

    line_id: int
    seq: np.ndarray
    index: np.ndarray
    xyz: np.ndarray

    def __len__(self) -> int:
        return len(self.seq)


@dataclass(frozen=True)
class FaultEvent:
    """A fault the driver met and what it did about it (retry, reconnect, re-request)."""

    kind: str  # 'timeout', 'corrupt', 'gap', 'duplicate', 'disconnect', 'alarm', ...
    command: str
    detail: str
    action: str
    line_id: int | None = None
    extra: dict[str, Any] = field(default_factory=dict)


class InstrumentError(Exception):
    """A failure talking to an instrument: names the instrument, the command and the reply."""

    def __init__(self, instrument: str, command: str, reply: str, message: str = "") -> None:
        self.instrument = instrument
        self.command = command
        self.reply = reply
        text = message or "failed"
        super().__init__(f"{instrument}: {command}: {text} (reply: {reply!r})")


class InstrumentTimeout(InstrumentError):
    """No valid reply within the timeout after the bounded retries."""


class ConnectionLost(InstrumentError):
    """The connection dropped and could not be re-established within the retry budget."""


class ProtocolError(InstrumentError):
    """Replies kept failing validation (checksum, framing, sequence) after the retries."""


class InstrumentAlarm(InstrumentError):
    """The instrument raised an alarm (overtravel, probe collision, stuck probe); motion stopped."""

    def __init__(self, instrument: str, command: str, reply: str, code: int, text: str) -> None:
        self.code = code
        self.text = text
        super().__init__(instrument, command, reply, f"alarm {code}: {text}")


class CommandRejected(InstrumentError):
    """The instrument refused the command with an error code (busy, not homed, bad argument)."""

    def __init__(self, instrument: str, command: str, reply: str, code: int, text: str) -> None:
        self.code = code
        self.text = text
        super().__init__(instrument, command, reply, f"error {code}: {text}")


class InstrumentAborted(InstrumentError):
    """The command stopped because :meth:`Instrument.abort` was called; motion stopped."""


class Instrument(ABC):
    """A gear measuring instrument with a ball probe.

    ``fault_listener`` (if set) is called with a :class:`FaultEvent` for every fault the driver
    recovers from, so the run engine can record it.
    """

    url: str = ""
    fault_listener: Callable[[FaultEvent], None] | None = None

    @abstractmethod
    def connect(self) -> None: ...

    @abstractmethod
    def identify(self) -> Identity: ...

    @abstractmethod
    def home(self) -> None: ...

    @abstractmethod
    def set_probe(self, radius: float) -> None:
        """Set the ball radius, mm."""

    @abstractmethod
    def scan_line(
        self, line_id: int, probe_centres: np.ndarray, normals: np.ndarray
    ) -> Iterator[SampleBatch]:
        """Scan one line: probe-centre targets (m, 3) and approach normals (m, 3) in.

        Yields validated batches as samples arrive; together they hold every target index
        0..m-1 exactly once, in order. Raises InstrumentAlarm after motion stopped.
        """

    @abstractmethod
    def probe_point(self, probe_centre: np.ndarray, normal: np.ndarray) -> np.ndarray:
        """Probe one point; returns the measured ball centre (3,), mm."""

    @abstractmethod
    def status(self) -> Status: ...

    @abstractmethod
    def abort(self) -> None:
        """Stop motion now; safe to call from another thread."""

    @abstractmethod
    def close(self) -> None: ...

    def report(self, event: FaultEvent) -> None:
        if self.fault_listener is not None:
            self.fault_listener(event)

    def __enter__(self) -> Instrument:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
