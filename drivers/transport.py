"""Line transport: a tty or pseudo-terminal or ``rfc2217://`` port through pyserial, or a
``socket://host:port`` TCP connection (plain sockets: pyserial's socket handler reports at
most one byte waiting, which would make reads byte by byte).

Reads whole LF-terminated lines with a deadline, never blocks past it, and turns every
failure of the link into :class:`LinkDown` so the driver can reconnect.
"""

from __future__ import annotations

import select
import socket
import threading
import time
from typing import Protocol

import serial

from toothscan.drivers.serial_codec import MAX_LINE

POLL_S = 0.02  # pyserial read timeout; the line deadline is enforced on top of it


class LinkDown(Exception):
    """The link failed (peer closed, device gone); reopen it."""


class Link(Protocol):
    """What a line-protocol driver needs of its transport (a port, or a scripted peer)."""

    @property
    def is_open(self) -> bool: ...

    def open(self) -> None:
        """Open (or reopen) the link; LinkDown if it cannot be opened."""

    def close(self) -> None: ...

    def write(self, data: bytes) -> None:
        """Write whole frames; LinkDown if the link failed."""

    def readline(self, timeout: float) -> bytes | None:
        """The next line (LF included), or None after ``timeout`` s without one."""


class LineTransport:
    """A byte link to the instrument that reads and writes lines."""

    def __init__(self, port_url: str, baud: int = 115200) -> None:
        self.port_url = port_url
        self.baud = baud
        self._ser: serial.SerialBase | _SocketPort | None = None
        self._buf = bytearray()
        self._write_lock = threading.Lock()

    @property
    def is_open(self) -> bool:
        return self._ser is not None

    def open(self) -> None:
        """Open the port; LinkDown if it cannot be opened."""
        self.close()
        try:
            if self.port_url.startswith("socket://"):
                self._ser = _SocketPort(self.port_url)
            else:
                self._ser = serial.serial_for_url(
                    self.port_url, baudrate=self.baud, timeout=POLL_S, write_timeout=2.0,
                    exclusive=True,  # a second driver on the same port fails instead of racing
                )
        except (serial.SerialException, OSError, ValueError) as exc:
            raise LinkDown(str(exc)) from exc
        self._buf.clear()

    def close(self) -> None:
        ser, self._ser = self._ser, None
        if ser is not None:
            try:
                ser.close()
            except (serial.SerialException, OSError):
                pass

    def write(self, data: bytes) -> None:
        """Write bytes; safe from several threads (whole frames are never interleaved)."""
        with self._write_lock:
            if self._ser is None:
                raise LinkDown("port is closed")
            try:
                self._ser.write(data)
            except (serial.SerialException, OSError) as exc:
                raise LinkDown(str(exc)) from exc

    def readline(self, timeout: float) -> bytes | None:
        """The next line (LF included) or None when ``timeout`` s pass without one."""
        deadline = time.monotonic() + timeout
        while True:
            nl = self._buf.find(b"\n")
            if nl >= 0:
                line = bytes(self._buf[: nl + 1])
                del self._buf[: nl + 1]
                if len(line) <= MAX_LINE:
                    return line
                continue
            if len(self._buf) > MAX_LINE:  # no terminator in sight: drop the garbage
                self._buf.clear()
            if time.monotonic() >= deadline:
                return None
            self._buf += self._read_some()

    def _read_some(self) -> bytes:
        ser = self._ser
        if ser is None:
            raise LinkDown("port is closed")
        try:
            return ser.read(max(1, ser.in_waiting))
        except (serial.SerialException, OSError, TypeError, AttributeError) as exc:
            raise LinkDown(str(exc)) from exc


class _SocketPort:
    """The part of the pyserial port API the transport uses, over a TCP socket."""

    def __init__(self, url: str) -> None:
        host, _, port = url.removeprefix("socket://").rpartition(":")
        self._sock = socket.create_connection((host.strip("[]"), int(port)), timeout=2.0)
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    @property
    def in_waiting(self) -> int:
        return 4096

    def read(self, n: int) -> bytes:
        ready, _, _ = select.select([self._sock], [], [], POLL_S)
        if not ready:
            return b""
        data = self._sock.recv(n)
        if not data:
            raise OSError("connection closed by the instrument")
        return data

    def write(self, data: bytes) -> None:
        self._sock.sendall(data)

    def close(self) -> None:
        self._sock.close()
