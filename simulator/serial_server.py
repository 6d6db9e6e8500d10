"""Serves the toothscan serial protocol (docs/serial-protocol.md) for a simulated instrument.

One reader thread parses commands; motion commands (Home, ScanLine, ProbePoint) run on a
worker thread so Abort, Status and LineStatus are answered while the probe moves. Output is
paced at baud/10 bytes/s in both directions (8N1) unless pacing is off. Transport faults of
the :class:`~simulator.faults.FaultConfig` are drawn once per reply frame.
"""

from __future__ import annotations

import queue
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from toothscan.drivers import serial_codec as sc
from toothscan.drivers.serial_driver import PROTOCOL
from toothscan.geometry.errors import BadInput
from toothscan.simulator.faults import FaultConfig
from toothscan.simulator.instrument import SimAborted, SimAlarm, SimInstrument
from toothscan.simulator.server_links import PtyLink, TcpLink, TtyLink

FLUSH_S = 0.02  # a partly filled sample frame leaves after at most this long
CACHE = 64  # commands whose replies are kept for re-sent (same-tag) commands
KEEP_LINES = 16  # scan lines whose samples stay available for Resend

E_CHECKSUM, E_SYNTAX, E_ARG, E_BUSY, E_TARGETS, E_RANGE, E_ABORTED, E_INTERNAL = (
    1, 2, 3, 4, 6, 7, 8, 9)
MAX_RESEND = 0x10000  # samples one Resend may ask for
UNIT_TOLERANCE = 1e-6  # |normal| of a target may differ from 1 by this much


class Pacer:
    """Holds a line to ``rate`` bytes/s (None: no pacing): :meth:`wait` returns when ``n``
    bytes queued after everything before them would have left a real line (their last bit)."""

    def __init__(self, rate: float | None) -> None:
        self.rate = rate
        self._free = 0.0
        self._lock = threading.Lock()

    def wait(self, n: int) -> None:
        if not self.rate:
            return
        with self._lock:
            now = time.monotonic()
            self._free = max(now, self._free) + n / self.rate
            done = self._free
        if done > now:
            time.sleep(done - now)


@dataclass
class _Line:
    """Targets and emitted samples of one scan line, kept for Resend and LineStatus."""

    centres: np.ndarray
    normals: np.ndarray
    loaded: np.ndarray
    state: str = "loaded"
    seq: list[int] = field(default_factory=list)
    index: list[int] = field(default_factory=list)
    xyz: list[np.ndarray] = field(default_factory=list)

    def info(self, line_id: int) -> str:
        n = len(self.seq)
        first, last = (self.seq[0], self.seq[-1]) if n else (0, 0)
        return sc.call("Line", line_id, self.state, n, first % sc.SEQ_MOD, last % sc.SEQ_MOD)


class SerialProtocolServer:
    """The serial protocol over one link (a pseudo-terminal, a TCP port or a tty)."""

    def __init__(self, instrument: SimInstrument, link: PtyLink | TcpLink | TtyLink,
                 faults: FaultConfig | None = None,
                 baud: int = 115200, pacing: bool = True) -> None:
        self.inst = instrument
        self.link = link
        self.faults = faults
        self.pacer_out = Pacer(baud / 10 if pacing else None)
        self.pacer_in = Pacer(baud / 10 if pacing else None)
        self.bytes_out = 0
        self.payload_out = 0  # characters of base64 sample records sent
        self._send_lock = threading.Lock()
        self._cache: OrderedDict[int, tuple[str, list[str]]] = OrderedDict()
        self._cache_lock = threading.Lock()
        self._lines: OrderedDict[int, _Line] = OrderedDict()
        self._busy = threading.Lock()
        self._worker: threading.Thread | None = None
        self._running = False
        self._reader: threading.Thread | None = None

    @property
    def endpoint(self) -> str:
        return self.link.endpoint

    def start(self) -> SerialProtocolServer:
        self._running = True
        self._reader = threading.Thread(target=self._read_loop, name="serial-server", daemon=True)
        self._reader.start()
        return self

    def stop(self) -> None:
        """Stop motion, the threads and release the link (pty or port)."""
        self._running = False
        try:
            self.inst.abort()
        except Exception:  # noqa: BLE001 - shutting down whatever state the instrument is in
            pass
        for t in (self._reader, self._worker):
            if t is not None and t is not threading.current_thread():
                t.join(timeout=5)
        self.link.close()

    # --- output ---------------------------------------------------------------------------

    def send(self, tag: int, body: str) -> None:
        """Send one reply frame (recorded for same-tag replays unless it carries samples)."""
        if not body.startswith("# S"):
            with self._cache_lock:
                if tag in self._cache:
                    self._cache[tag][1].append(body)
        self._emit(sc.encode_frame(tag, body), len(body) - 4 if body.startswith("# S ") else 0)

    def _emit(self, frame: bytes, payload: int) -> None:
        f = self.faults
        with self._send_lock:
            if f is not None:
                if f.draw("drop"):
                    return
                if f.draw("delay"):
                    time.sleep(f.delay_s)
                if f.draw("disconnect"):
                    self.link.drop_connection()
                    return
                if f.draw("corrupt"):
                    buf = bytearray(frame)
                    buf[f.choice("corrupt", len(buf))] ^= 1 + f.choice("corrupt", 255)
                    frame = bytes(buf)
            self.pacer_out.wait(len(frame))
            self.link.write(frame)
            self.bytes_out += len(frame)
            self.payload_out += payload

    # --- input ----------------------------------------------------------------------------

    def _read_loop(self) -> None:
        buf = bytearray()
        while self._running:
            buf += self.link.read(0.05)
            while (nl := buf.find(b"\n")) >= 0:
                line = bytes(buf[: nl + 1])
                del buf[: nl + 1]
                self.pacer_in.wait(len(line))
                self._handle(line)
            if len(buf) > sc.MAX_LINE:
                buf.clear()

    def _handle(self, line: bytes) -> None:
        try:
            frame = sc.decode_frame(line)
        except BadInput:
            self.send(0, sc.call("! Error", E_CHECKSUM, "frame failed validation"))
            return
        tag, text = frame.tag, frame.body
        if tag == 0:  # the host numbers its commands 1..99999; 00000 is the instrument's
            self.send(0, sc.call("! Error", E_ARG, "tag 00000 is not a command tag"))
            return
        with self._cache_lock:
            cached = self._cache.get(tag)
            if cached is not None and cached[0] == text:
                replay = list(cached[1])
            else:
                replay = None
                self._cache[tag] = (text, [])
                while len(self._cache) > CACHE:
                    self._cache.popitem(last=False)
        if replay is not None:  # a re-sent command: answer from the cache, do not re-execute
            for body in replay:
                self._emit(sc.encode_frame(tag, body), 0)
            return
        try:
            name, args = sc.parse_call(text)
        except BadInput as exc:
            self.send(tag, sc.call("! Error", E_SYNTAX, _clean(f"not a command: {exc}")))
            return
        handler = self._handlers().get(name)
        if handler is None:
            self.send(tag, sc.call("! Error", E_SYNTAX, _clean(f"unknown command {name}")))
            return
        try:
            handler(tag, args)
        except BadInput as exc:
            self.send(tag, sc.call("! Error", E_ARG, _clean(str(exc))))

    def _handlers(self) -> dict[str, Callable[[int, list[str]], None]]:
        return {
            "Identify": self._identify, "Status": self._status, "Home": self._home,
            "SetProbe": self._set_probe, "LoadTargets": self._load_targets,
            "ScanLine": self._scan_line, "Resend": self._resend,
            "LineStatus": self._line_status, "ProbePoint": self._probe_point,
            "Abort": self._abort, "Sync": self._sync,
        }

    # --- commands -------------------------------------------------------------------------

    def _identify(self, tag: int, args: list[str]) -> None:
        sc.expect_args(args, 0, "Identify")
        i = self.inst.identify()
        self._reply(tag, sc.call("# Identity", _clean(i.model), _clean(i.firmware), PROTOCOL,
                                 _clean(i.serial_number), float(i.probe_radius)))

    def _status(self, tag: int, args: list[str]) -> None:
        sc.expect_args(args, 0, "Status")
        s = self.inst.status()
        self._reply(tag, sc.call("# Status", s.state, int(s.homed), float(s.probe_radius),
                                 int(s.alarm_code), _clean(s.alarm_text),
                                 *(float(v) for v in s.position)))

    def _set_probe(self, tag: int, args: list[str]) -> None:
        sc.expect_args(args, 1, "SetProbe")
        radius = sc.arg_float(args[0], "radius")
        if self._busy.locked():
            self.send(tag, sc.call("! Error", E_BUSY, "busy: a motion command is running"))
            return
        self.send(tag, "&")
        try:
            self.inst.set_probe(radius)
        except (ValueError, BadInput) as exc:
            self.send(tag, sc.call("! Error", E_ARG, _clean(str(exc))))
            return
        self.send(tag, "%")

    def _line_status(self, tag: int, args: list[str]) -> None:
        sc.expect_args(args, 1, "LineStatus")
        line_id = sc.arg_int(args[0], "line")
        rec = self._lines.get(line_id)
        body = rec.info(line_id) if rec else sc.call("Line", line_id, "unknown", 0, 0, 0)
        self._reply(tag, "# " + body)

    def _load_targets(self, tag: int, args: list[str]) -> None:
        sc.expect_args(args, 4, "LoadTargets")
        line_id = sc.arg_int(args[0], "line")
        first = sc.arg_int(args[1], "first", 0, 0xFFFF)
        total = sc.arg_int(args[2], "total", 1, 0x10000)
        centres, normals = sc.unpack_targets(sc.arg_b64(args[3], "targets", 24))
        if len(centres) > sc.MAX_TARGETS_PER_FRAME:
            raise BadInput(f"{len(centres)} target records: at most "
                           f"{sc.MAX_TARGETS_PER_FRAME} per LoadTargets")
        if first % sc.MAX_TARGETS_PER_FRAME:
            raise BadInput(f"first {first}: targets go in chunks starting at multiples of "
                           f"{sc.MAX_TARGETS_PER_FRAME}")
        if first + len(centres) > total:
            raise BadInput(f"targets {first}..{first + len(centres) - 1} beyond total {total}")
        _check_unit(normals, first)
        rec = self._lines.get(line_id)
        if rec is None or len(rec.centres) != total or rec.state != "loaded":
            rec = _Line(np.zeros((total, 3)), np.zeros((total, 3)), np.zeros(total, bool))
            self._lines[line_id] = rec
            self._lines.move_to_end(line_id)
            while len(self._lines) > KEEP_LINES:
                self._lines.popitem(last=False)
        rec.centres[first : first + len(centres)] = centres
        rec.normals[first : first + len(centres)] = normals
        rec.loaded[first : first + len(centres)] = True
        self.send(tag, "&")
        self.send(tag, "%")

    def _home(self, tag: int, args: list[str]) -> None:
        sc.expect_args(args, 0, "Home")
        self._motion(tag, lambda: (self.inst.home_axes(), ["%"])[1])

    def _probe_point(self, tag: int, args: list[str]) -> None:
        sc.expect_args(args, 6, "ProbePoint")
        v = np.array([sc.arg_float(a, "coordinate") for a in args])
        _check_unit(v[None, 3:], 0)

        def run() -> list[str]:
            seq, xyz = self.inst.probe_sample(v[:3], v[3:])
            return [sc.call("# Point", int(seq) % sc.SEQ_MOD, *(float(c) for c in xyz)), "%"]

        self._motion(tag, run)

    def _scan_line(self, tag: int, args: list[str]) -> None:
        sc.expect_args(args, 2, "ScanLine")
        line_id = sc.arg_int(args[0], "line")
        m = sc.arg_int(args[1], "count", 1, 0x10000)
        rec = self._lines.get(line_id)
        if rec is None or len(rec.centres) != m or not rec.loaded.all() or rec.state != "loaded":
            self.send(tag, sc.call("! Error", E_TARGETS, f"line {line_id}: {m} targets not loaded"))
            return
        self._motion(tag, lambda: self._stream(tag, line_id, rec))

    def _stream(self, tag: int, line_id: int, rec: _Line) -> list[str]:
        """Run the scan on a producer thread; send its samples in frames of up to 32."""
        rec.state = "scanning"
        samples: queue.Queue = queue.Queue()

        def produce() -> None:
            try:
                for item in self.inst.scan_samples(line_id, rec.centres, rec.normals):
                    samples.put(item)
            except BaseException as exc:  # noqa: BLE001 - handed to the sender
                samples.put(exc)
            samples.put(None)

        producer = threading.Thread(target=produce, name="serial-scan", daemon=True)
        producer.start()
        end: object = None
        done = False
        while not done:
            batch: list[tuple[int, int, np.ndarray]] = []
            deadline = None
            while len(batch) < sc.MAX_SAMPLES_PER_FRAME:
                try:
                    item = samples.get(timeout=None if deadline is None
                                       else max(0.0, deadline - time.monotonic()))
                except queue.Empty:
                    break
                if item is None or isinstance(item, BaseException):
                    end, done = item, True
                    break
                seq, index, xyz = item
                rec.seq.append(int(seq))
                rec.index.append(int(index))
                rec.xyz.append(np.asarray(xyz, dtype=float))
                batch.append(item)
                deadline = deadline or time.monotonic() + FLUSH_S
            if batch:
                s, i, p = zip(*batch, strict=True)
                self.send(tag, sc.samples_body(np.array(s), np.array(i), np.array(p)))
        producer.join(timeout=5)
        if end is not None:
            rec.state = ("alarm" if isinstance(end, SimAlarm)
                         else "aborted" if isinstance(end, SimAborted) else "failed")
            raise end  # type: ignore[misc]
        rec.state = "done"
        return ["% " + rec.info(line_id)]

    def _resend(self, tag: int, args: list[str]) -> None:
        sc.expect_args(args, 3, "Resend")
        line_id = sc.arg_int(args[0], "line")
        lo, hi = sc.arg_int(args[1], "from"), sc.arg_int(args[2], "to")
        count = (hi - lo) % sc.SEQ_MOD + 1  # from..to in sequence order, modulo 2**32
        if count > MAX_RESEND:
            raise BadInput(f"from {lo} to {hi}: {count} samples, at most {MAX_RESEND} "
                           "(from must not be after to)")
        rec = self._lines.get(line_id)
        seqs = [s % sc.SEQ_MOD for s in rec.seq] if rec else []
        pos = {s: k for k, s in enumerate(seqs)}
        if count > len(pos):
            self.send(tag, sc.call("! Error", E_RANGE, f"seq {lo}..{hi} not buffered for line"))
            return
        want = [(lo + k) % sc.SEQ_MOD for k in range(count)]
        if any(s not in pos for s in want):
            self.send(tag, sc.call("! Error", E_RANGE, f"seq {lo}..{hi} not buffered for line"))
            return
        self.send(tag, "&")
        step = sc.MAX_SAMPLES_PER_FRAME
        for k in range(0, len(want), step):
            ks = [pos[s] for s in want[k : k + step]]
            self.send(tag, sc.samples_body(np.array([rec.seq[j] for j in ks]),
                                           np.array([rec.index[j] for j in ks]),
                                           np.array([rec.xyz[j] for j in ks])))
        self.send(tag, "%")

    def _sync(self, tag: int, args: list[str]) -> None:
        """Start of a session: forget the replies of earlier sessions' tags."""
        sc.expect_args(args, 1, "Sync")
        sc.arg_int(args[0], "nonce")
        with self._cache_lock:
            entry = self._cache.pop(tag)
            self._cache.clear()
            self._cache[tag] = entry
        self.send(tag, "&")
        self.send(tag, "%")

    def _abort(self, tag: int, args: list[str]) -> None:
        sc.expect_args(args, 0, "Abort")
        self.send(tag, "&")
        self.inst.abort()
        worker = self._worker
        if worker is not None:
            worker.join(timeout=5)
        self.send(tag, "%")

    # --- helpers --------------------------------------------------------------------------

    def _reply(self, tag: int, data: str) -> None:
        self.send(tag, "&")
        self.send(tag, data)
        self.send(tag, "%")

    def _motion(self, tag: int, fn: Callable[[], list[str]]) -> None:
        """Run a motion command on the worker thread, one at a time (else error 4 busy); its
        final replies go out once the instrument is free for the next command."""
        if not self._busy.acquire(blocking=False):
            self.send(tag, sc.call("! Error", E_BUSY, "busy: a motion command is running"))
            return
        self.send(tag, "&")

        def run() -> None:
            try:
                final = fn()
            except Exception as exc:  # noqa: BLE001 - every failure becomes an error reply
                final = [_error_body(exc)]
            self._busy.release()
            for body in final:
                self.send(tag, body)

        self._worker = threading.Thread(target=run, name="serial-motion", daemon=True)
        self._worker.start()


def _error_body(exc: Exception) -> str:
    """``! Alarm(code,text)`` for an instrument alarm, else an error reply."""
    if isinstance(exc, SimAlarm):
        return sc.call("! Alarm", exc.code, _clean(exc.text))
    if isinstance(exc, SimAborted):
        return sc.call("! Error", E_ABORTED, "aborted")
    if isinstance(exc, ValueError | BadInput):
        return sc.call("! Error", E_ARG, _clean(str(exc)))
    return sc.call("! Error", E_INTERNAL, _clean(f"{type(exc).__name__}: {exc}"))


def _check_unit(normals: np.ndarray, first: int) -> None:
    """BadInput unless every approach normal is a unit vector."""
    norm = np.linalg.norm(normals, axis=1)
    bad = np.flatnonzero(np.abs(norm - 1.0) > UNIT_TOLERANCE)
    if bad.size:
        j = int(bad[0])
        raise BadInput(f"normal of target {first + j} has length {norm[j]:.6g}, expected 1")


def _clean(text: str) -> str:
    """Text safe inside a quoted argument: printable ASCII, no quote or backslash, ≤ 80 chars."""
    out = "".join(c if c.isascii() and c.isprintable() and c not in '"\\*' else "?" for c in text)
    return out[:80]
