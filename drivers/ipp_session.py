"""The I++ DME transaction layer: a TCP line link, tags, transactions in flight, the wire log.

:class:`IppSession` sends command lines with fresh tags (command tags 00001..99999 and event
tags E0001..E9999, both wrapping, never reusing a tag still in flight), acknowledges them in
order (a normal command is sent only after the previous one was acknowledged, so several can
be in flight) and routes every response line to its transaction.
``E0000`` errors are unsolicited (:attr:`IppSession.unsolicited`); data on the tag of a
finished event transaction is a late event (allowed by the spec, counted and dropped).

A session is all or nothing: a malformed line, an over-long line, a reply on a tag that is
not in flight, a timeout or a dropped link ends it (:attr:`IppSession.failure` says why, as
an :class:`~toothscan.drivers.instrument.InstrumentError` naming the command and the reply);
the driver reconnects with a new session.
"""

from __future__ import annotations

import itertools
import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol, TextIO

from toothscan.drivers.instrument import (
    ConnectionLost,
    InstrumentError,
    InstrumentTimeout,
    ProtocolError,
)
from toothscan.drivers.ipp_codec import (
    MAX_LINE,
    UNSOLICITED,
    IppError,
    Response,
    command_tag,
    decode_line,
    encode,
    event_tag,
    parse_error,
    parse_response,
)
from toothscan.geometry.errors import BadInput

POLL_S = 0.05  # reader poll; every wait has its own deadline on top of it
KEEP_EVENTS = 64  # finished event tags whose late data is accepted


class LinkDown(Exception):
    """The TCP connection failed or was closed by the server."""


class OverlongLine(Exception):
    """The server sent more than MAX_LINE characters without a line end."""


class IppLink(Protocol):
    """What the session needs of its transport (TCP, or a scripted peer in tests)."""

    def open(self) -> None: ...

    def close(self) -> None: ...

    def write(self, data: bytes) -> None: ...

    def readlines(self, timeout: float) -> list[bytes]:
        """The complete lines (CR LF included) received so far, waiting up to ``timeout`` s
        for the first; [] after the timeout."""
        ...


class TcpLink:
    """A TCP connection that reads CR LF lines with a deadline."""

    def __init__(self, host: str, port: int, connect_timeout: float = 5.0) -> None:
        self.host, self.port = host, port
        self.connect_timeout = connect_timeout
        self._sock: socket.socket | None = None
        self._buf = bytearray()
        self._lock = threading.Lock()

    def open(self) -> None:
        self.close()
        try:
            sock = socket.create_connection((self.host, self.port), self.connect_timeout)
        except OSError as exc:
            raise LinkDown(f"cannot connect to {self.host}:{self.port}: "
                           f"{exc.strerror or exc}") from None
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.settimeout(POLL_S)  # bounds each receive; sends have their own deadline
        self._sock = sock
        self._buf.clear()

    def close(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            sock.close()

    def write(self, data: bytes) -> None:
        """Send all of ``data`` within the connect timeout (a peer that reads nothing for
        that long counts as gone)."""
        with self._lock:
            sock = self._sock
            if sock is None:
                raise LinkDown("connection is closed")
            view, deadline = memoryview(data), time.monotonic() + self.connect_timeout
            try:
                while view:
                    if time.monotonic() > deadline:
                        raise LinkDown(f"send stalled for {self.connect_timeout:g} s")
                    try:
                        view = view[sock.send(view):]
                    except TimeoutError:
                        continue
            except OSError as exc:
                raise LinkDown(f"send failed: {exc.strerror or exc}") from None

    def readlines(self, timeout: float) -> list[bytes]:
        """The complete lines received (CR LF included), waiting up to ``timeout`` s."""
        deadline = time.monotonic() + timeout
        while True:
            end = self._buf.rfind(b"\n")
            if end >= 0:
                lines = bytes(self._buf[: end + 1]).splitlines(keepends=True)
                del self._buf[: end + 1]
                if end > MAX_LINE and any(len(line) > MAX_LINE + 2 for line in lines):
                    raise OverlongLine(f"a line of more than {MAX_LINE} characters")
                return lines
            if len(self._buf) > MAX_LINE + 2:
                self._buf.clear()
                raise OverlongLine(f"more than {MAX_LINE} characters without a line end")
            left = deadline - time.monotonic()
            if left <= 0:
                return []
            self._buf += self._recv(min(left, POLL_S))

    def _recv(self, timeout: float) -> bytes:
        """Bytes received within about ``timeout`` s (at most POLL_S), b"" if none."""
        sock = self._sock
        if sock is None:
            raise LinkDown("connection is closed")
        try:
            data = sock.recv(65536)
        except TimeoutError:
            return b""
        except (OSError, ValueError) as exc:
            raise LinkDown(f"receive failed: {exc}") from None
        if not data:
            raise LinkDown("connection closed by the server")
        return data


class WireLog:
    """Every line sent (``>``) and received (``<``) with its UTC time, and link events
    (``#``), one per line, appended to a file (for audits and support cases)."""

    def __init__(self, path: str) -> None:
        try:
            self._file: TextIO = open(path, "a", encoding="ascii", errors="replace",  # noqa: SIM115
                                      buffering=1)
        except OSError as exc:
            raise BadInput(f"wire log {path}: {exc.strerror or exc}") from None
        self.path = path
        self._lock = threading.Lock()

    def write(self, direction: str, text: str) -> None:
        now = time.time()
        stamp = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(now))
        with self._lock:
            if not self._file.closed:
                self._file.write(f"{stamp}.{int(now % 1 * 1e6):06d}Z {direction} {text}\n")

    def close(self) -> None:
        with self._lock:
            self._file.close()


@dataclass
class Transaction:
    """One command and what came back for it: data bodies and errors, in order."""

    tag: str
    text: str
    acked: bool = False
    done: bool = False
    data: list[str] = field(default_factory=list)
    errors: list[IppError] = field(default_factory=list)

    @property
    def name(self) -> str:
        return self.text.split("(", 1)[0].strip()

    @property
    def last_reply(self) -> str:
        if self.errors:
            return str(self.errors[-1])
        if self.data:
            return f"# {self.data[-1][:120]}"
        return "&" if self.acked else ""


class IppSession:
    """One I++ session over ``link`` (see the module doc); ``url`` names the instrument in
    errors, ``timeout`` (s) bounds every acknowledge; command tags start at ``first_tag``."""

    def __init__(self, link: IppLink, url: str, timeout: float = 5.0,
                 log: WireLog | None = None, first_tag: int = 1) -> None:
        self.link = link
        self.url = url
        self.timeout = timeout
        self.log = log
        self.failure: InstrumentError | None = None
        self.unsolicited: list[IppError] = []
        self.late_events = 0
        self._open: dict[str, Transaction] = {}
        self._finished_events: deque[str] = deque(maxlen=KEEP_EVENTS)
        self._cond = threading.Condition()
        self._normal = threading.Lock()
        self._reading = threading.Lock()
        self._tags = itertools.chain(range(first_tag, 100000), itertools.cycle(range(1, 100000)))
        self._etags = itertools.cycle(range(1, 10000))
        self._running = False

    # --- life cycle -----------------------------------------------------------------------

    def open(self) -> None:
        """Connect; ConnectionLost if the server cannot be reached."""
        try:
            self.link.open()
        except LinkDown as exc:
            raise ConnectionLost(self.url, "connect", "", str(exc)) from None
        self._note(f"connected to {self.url}")
        self._running = True

    def close(self) -> None:
        self._running = False
        with self._reading:
            self.link.close()
        with self._cond:
            if self.failure is None:
                self.failure = ConnectionLost(self.url, "close", "", "session closed")
            self._cond.notify_all()
        self._note("closed")

    @property
    def alive(self) -> bool:
        return self._running and self.failure is None

    # --- transactions -----------------------------------------------------------------------

    def start(self, text: str, *, event: bool = False, timeout: float | None = None
              ) -> Transaction:
        """Send one command and wait for its acknowledge (or its end); returns the
        transaction. Normal commands go one after another (each after the previous one's
        acknowledge); event commands (fast queue) may be sent at any time."""
        if event:
            return self._send_and_ack(text, True, timeout)
        with self._normal:
            return self._send_and_ack(text, False, timeout)

    def wait(self, tr: Transaction, timeout: float, data_from: int | None = None) -> None:
        """Until ``tr`` is complete (or, with ``data_from``, has more than that many data
        lines); InstrumentTimeout after ``timeout`` s, the session's failure if it ends."""
        self._pump(lambda: tr.done or (data_from is not None and len(tr.data) > data_from),
                   time.monotonic() + timeout,
                   lambda: InstrumentTimeout(self.url, tr.name, tr.last_reply,
                                             f"{tr.tag} not complete within {timeout:g} s"))

    def call(self, text: str, *, event: bool = False, timeout: float | None = None
             ) -> Transaction:
        """Send a command and wait until it is complete: the acknowledge within the session
        timeout, the completion within ``timeout`` s (default the session timeout)."""
        tr = self.start(text, event=event)
        self.wait(tr, timeout or self.timeout)
        return tr

    def in_flight(self) -> list[Transaction]:
        with self._cond:
            return list(self._open.values())

    # --- internals --------------------------------------------------------------------------

    def _send_and_ack(self, text: str, event: bool, timeout: float | None) -> Transaction:
        limit = self.timeout if timeout is None else timeout
        with self._cond:
            self._raise_failure()
            tag = self._fresh_tag(event)
            tr = Transaction(tag, text)
            self._open[tag] = tr
        try:
            line = encode(tag, text)
        except BadInput as exc:
            with self._cond:
                del self._open[tag]
            raise ProtocolError(self.url, tr.name, "", f"cannot send: {exc}") from None
        self._note(text, ">", tag)
        try:
            self.link.write(line)
        except LinkDown as exc:
            self._fail(ConnectionLost(self.url, tr.name, "", str(exc)))
            self._raise_failure()
        self._pump(lambda: tr.acked or tr.done, time.monotonic() + limit,
                   lambda: InstrumentTimeout(self.url, tr.name, tr.last_reply,
                                             f"{tag} not acknowledged within {limit:g} s"))
        return tr

    def _pump(self, ready: Callable[[], bool], deadline: float,
              timeout: Callable[[], InstrumentError]) -> None:
        """Until ``ready()``: read and route lines (or, while another thread reads, wait for
        it); the session's failure, or ``timeout()`` after ``deadline``."""
        while True:
            with self._cond:
                if ready():
                    return
                self._raise_failure()
            left = deadline - time.monotonic()
            if left <= 0:
                self._fail(timeout())
                self._raise_failure()
            if self._reading.acquire(blocking=False):
                try:
                    self._read(min(left, POLL_S))
                finally:
                    self._reading.release()
                continue
            with self._cond:
                if not ready() and self.failure is None:
                    self._cond.wait(min(left, POLL_S))

    def _fresh_tag(self, event: bool) -> str:
        """The next tag of its kind that is not in flight (called with the lock held)."""
        counter, fmt = (self._etags, event_tag) if event else (self._tags, command_tag)
        for _ in range(10000):
            tag = fmt(next(counter))
            if tag not in self._open and tag not in self._finished_events:
                return tag
        raise ProtocolError(self.url, "tags", "", "every tag is in flight")

    def _raise_failure(self) -> None:
        if self.failure is not None:
            raise self.failure

    def _fail(self, error: InstrumentError) -> None:
        with self._cond:
            if self.failure is None:
                self.failure = error
                self._note(f"session failed: {error}")
            self._running = False
            self._cond.notify_all()

    def _current(self) -> str:
        """The command the oldest transaction in flight runs (for error messages)."""
        with self._cond:
            first = next(iter(self._open.values()), None)
        return first.name if first else "(no command in flight)"

    def _read(self, timeout: float) -> None:
        """Read what arrives within ``timeout`` s and route it (the caller is the reader)."""
        if not self._running:
            return
        try:
            lines = self.link.readlines(timeout)
        except LinkDown as exc:
            self._fail(ConnectionLost(self.url, self._current(), "", str(exc)))
            return
        except OverlongLine as exc:
            self._fail(ProtocolError(self.url, self._current(), "(over-long line)",
                                     f"over-long reply: {exc}"))
            return
        if lines:
            self._handle(lines)

    def _handle(self, lines: list[bytes]) -> bool:
        """Parse and route lines that arrived together (one wake-up for the waiters); False
        when one of them ended the session."""
        error: InstrumentError | None = None
        with self._cond:
            for raw in lines:
                try:
                    response = parse_response(decode_line(raw))
                except BadInput as exc:
                    text = raw.decode("ascii", "replace").rstrip("\r\n")
                    self._note(text, "<")
                    first = next(iter(self._open.values()), None)
                    error = ProtocolError(self.url, first.name if first else "(no command)",
                                          text[:200], f"malformed reply: {exc}")
                    break
                self._note(response.line, "<")
                error = self._dispatch(response)
                if error is not None:
                    break
            self._cond.notify_all()
        if error is not None:
            self._fail(error)
            return False
        return True

    def _dispatch(self, r: Response) -> InstrumentError | None:
        """Route one response (lock held); returns the error that ends the session, if any."""
        if r.tag == UNSOLICITED:
            if r.kind == "!":
                return self._record_error(r, self.unsolicited.append)
            return None  # a server event (key press, manual point): not used by the driver
        tr = self._open.get(r.tag)
        if tr is None:
            if r.tag in self._finished_events and r.kind == "#":
                self.late_events += 1
                return None
            first = next(iter(self._open.values()), None)
            return ProtocolError(self.url, first.name if first else "(no command in flight)",
                                 r.line[:200], f"reply on tag {r.tag}, which is not in flight")
        if r.kind == "&":
            if tr.acked:
                return ProtocolError(self.url, tr.name, r.line, "acknowledged twice")
            tr.acked = True
        elif r.kind == "#":
            if not tr.acked:
                return ProtocolError(self.url, tr.name, r.line[:200], "data before acknowledge")
            tr.data.append(r.body)
        elif r.kind == "!":
            return self._record_error(r, tr.errors.append, tr.name)
        else:
            tr.done = True
            del self._open[r.tag]
            if r.tag.startswith("E"):
                self._finished_events.append(r.tag)
        return None

    def _record_error(self, r: Response, sink: Callable[[IppError], None],
                      command: str = "(unsolicited)") -> InstrumentError | None:
        try:
            sink(parse_error(r.body))
        except BadInput as exc:
            return ProtocolError(self.url, command, r.line[:200], f"malformed error: {exc}")
        return None

    def _note(self, text: str, direction: str = "#", tag: str = "") -> None:
        if self.log is not None:
            self.log.write(direction, f"{tag} {text}" if tag else text)
