"""Driver for the toothscan serial protocol (docs/serial-protocol.md) over a pyserial URL.

Recovery rules: a command is re-sent with the *same* tag, which the instrument answers from
its reply cache instead of executing again; read-only commands (Identify, Status, LineStatus,
Resend) get a fresh tag per attempt. A corrupt line is discarded; samples missing at the end of
a line are re-requested by sequence range; a dropped link is reopened. Every recovered fault is
reported through :meth:`Instrument.report`.
"""

from __future__ import annotations

import itertools
import random
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

from toothscan.drivers import serial_codec as sc
from toothscan.drivers.instrument import (
    CommandRejected,
    ConnectionLost,
    FaultEvent,
    Identity,
    Instrument,
    InstrumentAborted,
    InstrumentAlarm,
    InstrumentTimeout,
    ProtocolError,
    SampleBatch,
    Status,
)
from toothscan.drivers.transport import LineTransport, Link, LinkDown
from toothscan.geometry.errors import BadInput

PROTOCOL = "toothscan-serial/1"
MOTION_TIMEOUT_S = 120.0
"""Default of the URL option ``motion_timeout``: s for Home and ProbePoint to finish."""
LINE_TIMEOUT_S = 600.0
"""Default of the URL option ``line_timeout``: s for a whole ScanLine."""
ERR_ABORTED = 8
READ_ONLY = {"Identify", "Status", "LineStatus", "Resend", "Sync"}


@dataclass(frozen=True)
class LineReport:
    """Reply of LineStatus / the done reply of ScanLine: sequence range of a line's samples."""

    line_id: int
    state: str  # 'scanning' | 'done' | 'aborted' | 'alarm' | 'unknown'
    n_samples: int
    first_seq: int
    last_seq: int


class SerialInstrument(Instrument):
    """An instrument speaking the toothscan serial protocol over ``link`` (a
    :class:`~toothscan.drivers.transport.LineTransport` on a port, or any :class:`Link`).

    ``timeout``: s to wait for any reply line; ``retries``: re-sends per command;
    ``backoff``: first retry delay, s, doubled each retry; ``motion_timeout``: s for Home and
    ProbePoint to finish; ``line_timeout``: s for a whole scan line.
    """

    def __init__(
        self,
        url: str,
        link: Link,
        timeout: float = 2.0,
        retries: int = 3,
        backoff: float = 0.05,
        motion_timeout: float = MOTION_TIMEOUT_S,
        line_timeout: float = LINE_TIMEOUT_S,
    ) -> None:
        self.url = url
        self.link = link
        self.timeout = timeout
        self.retries = retries
        self.backoff = backoff
        self.motion_timeout = motion_timeout
        self.line_timeout = line_timeout
        self._tags = itertools.cycle(range(1, 100000))
        self._tag_lock = threading.Lock()
        self._io_lock = threading.Lock()
        self._seq_hint: int | None = None  # highest full sequence number seen

    # --- interface ------------------------------------------------------------------------

    def connect(self) -> None:
        """Open the port and start a session (Sync clears the instrument's reply cache). A
        motion still running from an earlier session (a host that was killed) is aborted and
        waited for, so the new session starts with the instrument idle."""
        try:
            self.link.open()
        except LinkDown:
            self._reconnect("connect", "could not open port")
        self._command("Sync", random.randrange(1 << 30))
        state = self.status().state
        if state in ("moving", "scanning"):
            self._command("Abort")
            self._wait_idle("connect")
            self.report(FaultEvent("busy", "connect", f"instrument was {state} (a command of "
                                   "an earlier session)", "aborted it"))

    def _wait_idle(self, command: str) -> None:
        """Poll Status until no motion runs (at most motion_timeout s)."""
        deadline = time.monotonic() + self.motion_timeout
        while self.status().state in ("moving", "scanning"):
            if time.monotonic() > deadline:
                raise InstrumentTimeout(self.url, command, "", "motion did not stop after Abort")
            time.sleep(min(0.05, self.timeout))

    def close(self) -> None:
        self.link.close()

    def identify(self) -> Identity:
        args = self._data_call("Identify", "Identity", 5)
        with self._decoding("Identify", args):
            ident = Identity(
                model=sc.arg_str(args[0], "model"),
                firmware=sc.arg_str(args[1], "firmware"),
                protocol_version=sc.arg_str(args[2], "protocol"),
                serial_number=sc.arg_str(args[3], "serial number"),
                probe_radius=sc.arg_float(args[4], "probe radius"),
            )
        if ident.protocol_version != PROTOCOL:
            raise ProtocolError(self.url, "Identify", ident.protocol_version,
                                f"protocol {ident.protocol_version!r} is not {PROTOCOL!r}")
        return ident

    def status(self) -> Status:
        a = self._data_call("Status", "Status", 8)
        with self._decoding("Status", a):
            return Status(
                state=sc.arg_str(a[0], "state"),
                homed=sc.arg_int(a[1], "homed", 0, 1) == 1,
                probe_radius=sc.arg_float(a[2], "probe radius"),
                alarm_code=sc.arg_int(a[3], "alarm code", 0, 65535),
                alarm_text=sc.arg_str(a[4], "alarm text"),
                position=(sc.arg_float(a[5], "x"), sc.arg_float(a[6], "y"),
                          sc.arg_float(a[7], "z")),
            )

    @contextmanager
    def _decoding(self, command: str, reply: object) -> Iterator[None]:
        """A reply that does not decode is a ProtocolError (the engine re-scans), never
        BadInput (which would blame the user's input)."""
        try:
            yield
        except BadInput as exc:
            raise ProtocolError(self.url, command, str(reply)[:80], str(exc)) from None

    def home(self) -> None:
        self._command("Home", wait=self.motion_timeout)

    def set_probe(self, radius: float) -> None:
        if not (np.isfinite(radius) and 0.0 < radius < 100.0):
            raise BadInput(f"probe radius {radius!r} mm outside (0, 100)")
        self._command("SetProbe", float(radius))

    def probe_point(self, probe_centre: np.ndarray, normal: np.ndarray) -> np.ndarray:
        c, n = sc.quantize_targets(np.reshape(probe_centre, (1, 3)), np.reshape(normal, (1, 3)))
        frames = self._command("ProbePoint", *c[0], *n[0], wait=self.motion_timeout,
                               data_reply=True)
        name, args = self._one_data(frames, "ProbePoint", "Point", 4)
        with self._decoding("ProbePoint", args):
            return np.array([sc.arg_float(a, "coordinate") for a in args[1:]])

    def abort(self) -> None:
        if self._io_lock.acquire(blocking=False):
            try:
                self._command("Abort")
            finally:
                self._io_lock.release()
        else:  # a scan is reading the line: send only; it sees its command end 'aborted'
            try:
                self.link.write(sc.encode_frame(self._next_tag(), "Abort()"))
            except LinkDown as exc:
                raise ConnectionLost(self.url, "Abort", str(exc), "link down") from exc

    def scan_line(
        self, line_id: int, probe_centres: np.ndarray, normals: np.ndarray
    ) -> Iterator[SampleBatch]:
        centres = np.asarray(probe_centres, dtype=float).reshape(-1, 3)
        norms = np.asarray(normals, dtype=float).reshape(-1, 3)
        m = len(centres)
        if m == 0 or m > 0x10000 or len(norms) != m:
            raise BadInput(f"line {line_id}: need 1..65536 targets with one normal each, got {m}")
        with self._io_lock:
            try:
                yield from self._scan(int(line_id), centres, norms)
            except GeneratorExit:  # the caller stopped reading mid-line: stop the probe too
                self._send(sc.encode_frame(self._next_tag(), "Abort()"), "Abort")
                raise

    # --- scanning ---------------------------------------------------------------------------

    def _scan(self, line_id: int, centres: np.ndarray, norms: np.ndarray) -> Iterator[SampleBatch]:
        m = len(centres)
        step = sc.MAX_TARGETS_PER_FRAME
        for first in range(0, m, step):
            payload = sc.pack_targets(centres[first : first + step], norms[first : first + step])
            self._command("LoadTargets", line_id, first, m, payload)
        acc = _Accumulator(m, line_id, self)
        tag, _ = self._start("ScanLine", (line_id, m))
        deadline = time.monotonic() + self.line_timeout
        # every frame of a line is a sample frame, its done, or a reply to an Abort: more
        # than this many frames means the instrument is not scanning this line as asked
        budget = 4 * (m // sc.MAX_SAMPLES_PER_FRAME + 1) + 64
        info: LineReport | None = None
        while info is None:
            if time.monotonic() > deadline:
                raise InstrumentTimeout(self.url, "ScanLine", "", f"line {line_id} not done "
                                        f"within line_timeout={self.line_timeout:g} s")
            frame = self._next_frame("ScanLine", line_id)
            if frame is None:
                info = self._resync(line_id)
                continue
            budget -= 1
            if budget < 0:
                raise ProtocolError(self.url, "ScanLine", frame.body[:40],
                                    f"line {line_id}: far more frames than its {m} samples")
            if frame.tag != tag:
                continue
            if frame.body.startswith("# S "):
                with self._decoding("ScanLine", frame.body[:40]):
                    acc.add(*sc.parse_samples_body(frame.body))
                if batch := acc.ready():
                    yield batch
            elif frame.kind == "%":
                info = self._line_info(frame.body[1:].strip(), "ScanLine")
            elif frame.kind == "!":
                self._raise_reply("ScanLine", frame)
        self._check_report(info, line_id, m)
        self._recover(acc, info)
        if batch := acc.ready():
            yield batch
        acc.check_complete(info)

    def _check_report(self, info: LineReport, line_id: int, m: int) -> None:
        """The done reply must describe this line: m samples with consecutive sequence
        numbers (so every later loop is bounded by m, never by numbers the peer sends)."""
        if (info.line_id, info.n_samples, info.last_seq - info.first_seq + 1) != (line_id, m, m):
            raise ProtocolError(
                self.url, "ScanLine", f"Line({info.line_id},{info.state},{info.n_samples},"
                f"{info.first_seq},{info.last_seq})",
                f"done reply does not describe line {line_id} of {m} samples with consecutive "
                "sequence numbers")

    def _resync(self, line_id: int) -> LineReport | None:
        """No frame for a while: ask where the line is; returns its info once it is done."""
        info = self._line_status(line_id)
        self.report(FaultEvent("timeout", "ScanLine", f"no frame for {self.timeout:g} s",
                               f"LineStatus: {info.state}", line_id))
        if info.state == "done":
            return info
        if info.state == "alarm":
            st = self.status()
            raise InstrumentAlarm(self.url, "ScanLine", "LineStatus alarm", st.alarm_code,
                                  st.alarm_text)
        if info.state == "aborted":
            raise InstrumentAborted(self.url, "ScanLine", "LineStatus aborted", "aborted")
        if info.state not in ("scanning", "loaded"):  # loaded: acknowledged, not yet started
            raise ProtocolError(self.url, "ScanLine", info.state, f"line {line_id} not running")
        return None

    def _recover(self, acc: _Accumulator, info: LineReport) -> None:
        """Re-request missing sequence ranges until the line is whole (bounded)."""
        for _ in range(self.retries + 1):
            ranges = acc.missing(info)
            if not ranges:
                return
            for lo, hi in ranges:
                self.report(FaultEvent("gap", "ScanLine", f"samples seq {lo}..{hi} missing",
                                       "Resend", info.line_id))
                for frame in self._command("Resend", info.line_id, lo % sc.SEQ_MOD,
                                           hi % sc.SEQ_MOD):
                    if frame.body.startswith("# S "):
                        with self._decoding("Resend", frame.body[:40]):
                            acc.add(*sc.parse_samples_body(frame.body))

    def _line_status(self, line_id: int) -> LineReport:
        frames = self._command("LineStatus", line_id, data_reply=True)
        for f in frames:
            if f.kind == "#":
                return self._line_info(f.body[1:].strip(), "LineStatus")
        raise ProtocolError(self.url, "LineStatus", "", "no Line data reply")

    def _line_info(self, text: str, command: str) -> LineReport:
        try:
            name, a = sc.parse_call(text)
            sc.expect_args(a, 5, "Line")
            if name != "Line":
                raise BadInput(f"expected Line(...), got {name}")
            first = sc.arg_int(a[3], "first seq")
            last = sc.arg_int(a[4], "last seq")
            full = self._unwrap(np.array([first, last]))
            return LineReport(sc.arg_int(a[0], "line"), sc.arg_str(a[1], "state"),
                            sc.arg_int(a[2], "n"), int(full[0]), int(full[1]))
        except BadInput as exc:
            raise ProtocolError(self.url, command, text, str(exc)) from None

    def _unwrap(self, seq32: np.ndarray) -> np.ndarray:
        """Sequence numbers mod 2**32 -> full numbers, nearest to the highest seen so far."""
        if self._seq_hint is None:
            return np.asarray(seq32, dtype=np.int64)
        return sc.unwrap_seq(seq32, self._seq_hint)

    # --- commands ---------------------------------------------------------------------------

    def _next_tag(self) -> int:
        with self._tag_lock:
            return next(self._tags)

    def _data_call(self, command: str, name: str, n: int) -> list[str]:
        return self._one_data(self._command(command, data_reply=True), command, name, n)[1]

    def _one_data(self, frames: list[sc.Frame], command: str, name: str, n: int):
        for f in frames:
            if f.kind == "#":
                try:
                    got, args = sc.parse_call(f.body[1:].strip())
                    sc.expect_args(args, n, name)
                    if got == name:
                        return got, args
                except BadInput as exc:
                    raise ProtocolError(self.url, command, f.body, str(exc)) from None
        raise ProtocolError(self.url, command, "", f"no {name}(...) data reply")

    def _start(self, command: str, args: tuple) -> tuple[int, str]:
        """Send ``command`` until it is acknowledged; returns (tag, text)."""
        text = sc.call(command, *args)
        tag = self._next_tag()
        frame = sc.encode_frame(tag, text)
        for attempt in range(self.retries + 1):
            self._send(frame, command)
            end = time.monotonic() + self.timeout
            while (left := end - time.monotonic()) > 0:
                reply = self._next_frame(command, None, left)
                if reply is None:
                    break
                if reply.tag == tag and reply.kind == "&":
                    return tag, text
                if reply.tag in (tag, 0) and reply.kind == "!":
                    if self._retryable(reply):
                        break
                    self._raise_reply(command, reply)
            self._retry_wait(command, attempt, "no acknowledge")
        raise InstrumentTimeout(self.url, command, "", "no acknowledge after retries")

    def _command(self, command: str, *args: object, wait: float | None = None,
                 data_reply: bool = False) -> list[sc.Frame]:
        """Run a command to its done reply; returns its data frames. With ``data_reply`` a
        done without a data reply (the data frame was lost) counts as a failed try."""
        text = sc.call(command, *args)
        same_tag = command not in READ_ONLY
        tag = self._next_tag()
        total = wait or self.timeout
        deadline = time.monotonic() + total + self.timeout * (self.retries + 1)
        failures = 0
        while True:
            if failures and not same_tag:
                tag = self._next_tag()
            self._send(sc.encode_frame(tag, text), command)
            data: list[sc.Frame] = []
            acked = False
            end = time.monotonic() + (total if wait else self.timeout)
            while (left := min(end, deadline) - time.monotonic()) > 0:
                reply = self._next_frame(command, None, min(left, self.timeout))
                if reply is None:
                    break
                if reply.tag not in (tag, 0):
                    continue
                if reply.kind == "&":
                    acked = True
                elif reply.kind == "#":
                    data.append(reply)
                elif reply.kind == "%":
                    if data or not data_reply:
                        return data
                    break
                elif reply.kind == "!":
                    if not self._retryable(reply):
                        self._raise_reply(command, reply)
                    break
            if acked and wait and time.monotonic() < deadline:
                continue  # still moving: ask again (same tag -> the cached acknowledge)
            failures += 1
            if failures > self.retries or time.monotonic() > deadline:
                raise InstrumentTimeout(self.url, command, "", "no done reply after retries")
            self._retry_wait(command, failures - 1, "no reply" if not acked else "no done")

    def _retryable(self, reply: sc.Frame) -> bool:
        """Error 1 (the instrument saw a corrupt command) is answered by re-sending."""
        try:
            name, a = sc.parse_call(reply.body[1:].strip())
            return name == "Error" and a[0] == "1"
        except (BadInput, IndexError):
            return False

    def _raise_reply(self, command: str, reply: sc.Frame) -> None:
        try:
            name, a = sc.parse_call(reply.body[1:].strip())
            sc.expect_args(a, 2, name)
            code, text = sc.arg_int(a[0], "code", 0, 65535), sc.arg_str(a[1], "text")
        except BadInput as exc:
            raise ProtocolError(self.url, command, reply.body, str(exc)) from None
        if name == "Alarm":
            raise InstrumentAlarm(self.url, command, reply.body, code, text)
        if code == ERR_ABORTED:
            raise InstrumentAborted(self.url, command, reply.body, "aborted")
        raise CommandRejected(self.url, command, reply.body, code, text)

    def _retry_wait(self, command: str, attempt: int, why: str) -> None:
        self.report(FaultEvent("timeout", command, why, f"retry {attempt + 1}"))
        time.sleep(self.backoff * 2**attempt)

    # --- link -------------------------------------------------------------------------------

    def _send(self, frame: bytes, command: str) -> None:
        for _ in range(2):
            try:
                self.link.write(frame)
                return
            except LinkDown as exc:
                self._reconnect(command, str(exc))
        raise ConnectionLost(self.url, command, "", "write failed after reconnect")

    def _next_frame(self, command: str, line_id: int | None, timeout: float | None = None):
        """Next valid frame, or None after ``timeout`` s (default self.timeout) or a reconnect."""
        end = time.monotonic() + (self.timeout if timeout is None else timeout)
        while (left := end - time.monotonic()) > 0:
            try:
                line = self.link.readline(left)
            except LinkDown as exc:
                self._reconnect(command, str(exc), line_id)
                return None
            if line is None:
                return None
            try:
                return sc.decode_frame(line)
            except BadInput as exc:
                self.report(FaultEvent("corrupt", command, str(exc), "discarded line", line_id))
        return None

    def _reconnect(self, command: str, why: str, line_id: int | None = None) -> None:
        for attempt in range(self.retries + 1):
            time.sleep(self.backoff * 2**attempt)
            try:
                self.link.open()
            except LinkDown:
                continue
            self.report(FaultEvent("disconnect", command, why, "reconnected", line_id))
            return
        raise ConnectionLost(self.url, command, why, "could not reconnect")


class _Accumulator:
    """Samples of one scan line by sequence number; hands them out in target order."""

    def __init__(self, m: int, line_id: int, owner: SerialInstrument) -> None:
        self.m = m
        self.line_id = line_id
        self.owner = owner
        self.by_seq: dict[int, tuple[int, np.ndarray]] = {}
        self.by_index: dict[int, int] = {}
        self.next_index = 0
        self.duplicates = 0

    def add(self, seq32: np.ndarray, index: np.ndarray, xyz: np.ndarray) -> None:
        seq = self.owner._unwrap(seq32)
        for s, i, p in zip(seq.tolist(), index.tolist(), xyz, strict=True):
            if i >= self.m:
                raise ProtocolError(self.owner.url, "ScanLine", f"index {i}",
                                    f"sample index {i} outside line of {self.m}")
            if s in self.by_seq or i in self.by_index:
                self.duplicates += 1
                if self.duplicates > self.m + 64:
                    raise ProtocolError(self.owner.url, "ScanLine", f"seq {s} index {i}",
                                        f"{self.duplicates} repeated samples in a line of "
                                        f"{self.m}")
                self.owner.report(FaultEvent("duplicate", "ScanLine",
                                             f"sample seq {s} index {i} seen before",
                                             "dropped", self.line_id))
                continue
            self.by_seq[s] = (i, p)
            self.by_index[i] = s
            self.owner._seq_hint = max(self.owner._seq_hint or 0, s)

    def ready(self) -> SampleBatch | None:
        start = self.next_index
        while self.next_index in self.by_index:
            self.next_index += 1
        if self.next_index == start:
            return None
        idx = np.arange(start, self.next_index, dtype=np.int32)
        seq = np.array([self.by_index[i] for i in idx.tolist()], dtype=np.int64)
        xyz = np.array([self.by_seq[s][1] for s in seq.tolist()], dtype=float).reshape(-1, 3)
        return SampleBatch(self.line_id, seq, idx, xyz)

    def missing(self, info: LineReport) -> list[tuple[int, int]]:
        """Contiguous (lo, hi) seq ranges of the line not yet received (the report is one of
        m consecutive numbers: see SerialInstrument._check_report)."""
        ranges: list[tuple[int, int]] = []
        for s in range(info.first_seq, info.first_seq + self.m):
            if s in self.by_seq:
                continue
            if ranges and ranges[-1][1] == s - 1:
                ranges[-1] = (ranges[-1][0], s)
            else:
                ranges.append((s, s))
        return ranges

    def check_complete(self, info: LineReport) -> None:
        if info.n_samples != self.m or self.next_index != self.m or self.missing(info):
            raise ProtocolError(
                self.owner.url, "ScanLine", f"{len(self.by_seq)} of {self.m} samples",
                f"line {self.line_id} incomplete after re-requests")


def factory_serial(url: str, **opts: object) -> SerialInstrument:
    """``serial:///dev/tty...?baud=`` and pyserial URLs (``socket://``, ``rfc2217://``)."""
    from toothscan.drivers.urls import parse_url

    u = parse_url(url)
    baud = int(u.number("baud", 115200, 50, 4_000_000))
    if u.scheme == "serial":
        if not u.target.startswith("/"):
            raise BadInput(f"instrument URL {url!r}: serial:// needs an absolute device path")
        port = u.target
    else:
        u.host_port(7000)
        port = f"{u.scheme}://{u.target}"
    kw = {"timeout": u.number("timeout", 2.0, 0.01, 600),
          "retries": int(u.number("retries", 3, 0, 20)),
          "motion_timeout": u.number("motion_timeout", MOTION_TIMEOUT_S, 1, 3600),
          "line_timeout": u.number("line_timeout", LINE_TIMEOUT_S, 1, 86400)}
    kw.update(opts)  # type: ignore[arg-type]
    try:
        return SerialInstrument(url, LineTransport(port, baud), **kw)  # type: ignore[arg-type]
    except TypeError as exc:
        raise BadInput(f"instrument {url!r}: {exc}") from None


