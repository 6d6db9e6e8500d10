"""Driver for the toothscan Modbus register map (docs/modbus-map.md), TCP or RTU.

Uses a pymodbus >= 3.16.1 sync client with ``retries=0``: retries, backoff and reconnects are
done here so each one is bounded and reported. Commands carry a token, so a write repeated
after a lost response is not executed twice. Samples are read from the ring by sequence
number and checked (sequence, index, ring overrun) before they are handed out.
"""

from __future__ import annotations

import itertools
import logging
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
from pymodbus import FramerType, ModbusException
from pymodbus.client import ModbusSerialClient, ModbusTcpClient
from pymodbus.pdu import ExceptionResponse

from toothscan.drivers import modbus_map as mm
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
from toothscan.drivers.urls import parse_url
from toothscan.geometry.errors import BadInput

E_ABORTED = 8
MOTION_TIMEOUT_S = 120.0
"""Default of the URL option ``motion_timeout``: s for HOME and PROBE_POINT to finish."""
LINE_TIMEOUT_S = 600.0
"""Default of the URL option ``line_timeout``: s for a whole SCAN_LINE."""
logging.getLogger("pymodbus").addHandler(logging.NullHandler())  # no last-resort stderr noise
_EXC_TEXT = {1: "illegal function", 2: "illegal address", 3: "illegal value",
             4: "device failure", 6: "device busy", 10: "gateway path unavailable",
             11: "gateway target did not respond"}
UNIT_EXCEPTIONS = (4, 10, 11)
"""Exceptions that devices and gateways answer to a unit id that is not theirs: named as a
likely unit id mismatch while no request of this connection has been answered."""


class ModbusInstrument(Instrument):
    """An instrument behind the toothscan register map.

    ``make_client``: creates a fresh pymodbus sync client (called again on reconnect);
    ``timeout`` s per request; ``retries`` per request with ``backoff`` s doubling;
    ``poll`` s between status polls while waiting.
    """

    def __init__(self, url: str, make_client: Callable[[], Any], unit: int = 1,
                 timeout: float = 1.0, retries: int = 3, backoff: float = 0.05,
                 poll: float = 0.002, motion_timeout: float = MOTION_TIMEOUT_S,
                 line_timeout: float = LINE_TIMEOUT_S) -> None:
        self.url = url
        self.make_client = make_client
        self.unit = unit
        self.timeout = timeout
        self.retries = retries
        self.backoff = backoff
        self.poll = poll
        self.motion_timeout = motion_timeout
        self.line_timeout = line_timeout
        self.client: Any = None
        self._tokens = itertools.cycle(range(1, 0x10000))
        self._lock = threading.RLock()
        self._answered = False  # a request of this unit id has had a normal answer

    # --- link -------------------------------------------------------------------------------

    def connect(self) -> None:
        """Connect, continue the tokens after the instrument's last one, and abort a motion
        still running from an earlier session (a host that was killed), waiting for it."""
        self._open("connect")
        regs = self._status_regs("connect")
        last = regs[mm.S_COMMAND][0]  # go on after its last token
        self._tokens = itertools.chain(range(last % 0xFFFF + 1, 0x10000),
                                       itertools.cycle(range(1, 0x10000)))
        if regs[mm.S_FLAGS] & mm.FLAG_BUSY:
            self.abort()
            deadline = time.monotonic() + self.motion_timeout
            while self._status_regs("connect")[mm.S_FLAGS] & mm.FLAG_BUSY:
                if time.monotonic() > deadline:
                    raise InstrumentTimeout(self.url, "connect", "busy",
                                            "motion did not stop after ABORT")
                time.sleep(max(self.poll, 0.01))
            self.report(FaultEvent("busy", "connect", "a command of an earlier session was "
                                   "running", "aborted it"))

    def close(self) -> None:
        if self.client is not None:
            self.client.close()
            self.client = None

    def _open(self, command: str) -> None:
        for attempt in range(self.retries + 1):
            self.close()
            self.client = self.make_client()
            if self.client.connect():
                return
            time.sleep(self.backoff * 2**attempt)
        raise ConnectionLost(self.url, command, "", "could not connect")

    def _request(self, command: str, fn: str, address: int,
                 valid: Callable[[Any], str] | None = None, **kw: Any) -> Any:
        """One request with bounded retries; exception responses raise CommandRejected.

        ``valid(response)`` returns "" or why a well-formed response does not belong to this
        request (e.g. a late answer to an earlier one on a serial line); that is retried too.
        """
        why = ""
        for attempt in range(self.retries + 1):
            kind = "timeout"
            with self._lock:
                if self.client is None:
                    self._open(command)
                try:
                    rr = getattr(self.client, fn)(address, device_id=self.unit, **kw)
                    why = str(rr)[:120]
                except ModbusException as exc:
                    rr, why = None, str(exc).splitlines()[0][:120]
            if rr is not None and isinstance(rr, ExceptionResponse):
                code = rr.exception_code
                raise CommandRejected(self.url, command, f"exception {code}", code,
                                      self._exception_text(code))
            if rr is not None and not rr.isError():
                bad = valid(rr) if valid else ""
                if not bad:
                    self._answered = True
                    return rr
                kind, why = "corrupt", bad
            self.report(FaultEvent(kind, command, why, f"reconnect, retry {attempt + 1}"))
            time.sleep(self.backoff * 2**attempt)
            with self._lock:
                try:
                    self._open(command)
                except ConnectionLost:
                    continue
        raise InstrumentTimeout(self.url, command, why, f"no valid response after "
                                f"{self.retries + 1} tries")

    def _exception_text(self, code: int) -> str:
        text = _EXC_TEXT.get(code, "exception response")
        if code in UNIT_EXCEPTIONS and not self._answered:
            return (f"{text}, the answer to the first request for unit id {self.unit}: most "
                    f"likely no device has unit id {self.unit} (check ?unit= in the URL)")
        return text

    def _read(self, command: str, address: int, count: int,
              valid: Callable[[list[int]], str] | None = None) -> list[int]:
        """Read input registers; a response of the wrong size or failing ``valid`` is retried."""

        def check(rr: Any) -> str:
            if len(rr.registers) != count:
                return f"{len(rr.registers)} registers, expected {count}"
            return valid(list(rr.registers)) if valid else ""

        rr = self._request(command, "read_input_registers", address, valid=check, count=count)
        return list(rr.registers)

    def _write(self, command: str, address: int, values: list[int]) -> None:
        """Write holding registers; an answer for another address or count is retried."""

        def check(rr: Any) -> str:
            got = (getattr(rr, "address", None), getattr(rr, "count", None))
            return "" if got == (address, len(values)) else f"write answer for {got}"

        self._request(command, "write_registers", address, valid=check, values=values)

    # --- interface ------------------------------------------------------------------------

    def identify(self) -> Identity:
        r = self._read("identify", mm.IR_MAGIC, mm.IDENTITY_REGS)
        if r[mm.IR_MAGIC] != mm.MAGIC or r[mm.IR_VERSION] != mm.MAP_VERSION:
            raise ProtocolError(self.url, "identify", f"magic {r[0]:#06x} version {r[1]}",
                                "not a toothscan register map version 1")
        st = self.status()
        return Identity(
            model=mm.regs_to_str(r[mm.IR_MODEL : mm.IR_FIRMWARE]),
            firmware=mm.regs_to_str(r[mm.IR_FIRMWARE : mm.IR_SERIAL]),
            protocol_version=mm.regs_to_str(r[mm.IR_PROTOCOL : mm.IR_RING_SLOTS]),
            serial_number=mm.regs_to_str(r[mm.IR_SERIAL : mm.IR_PROTOCOL]),
            probe_radius=st.probe_radius,
        )

    def _status_regs(self, command: str = "status") -> list[int]:
        return self._read(command, mm.STATUS_BASE, mm.STATUS_REGS)

    def status(self) -> Status:
        return _status(self._status_regs())

    def home(self) -> None:
        self._command("home", mm.CMD_HOME, [], wait=True)

    def set_probe(self, radius: float) -> None:
        if not (np.isfinite(radius) and 0.0 < radius < 100.0):
            raise BadInput(f"probe radius {radius!r} mm outside (0, 100)")
        self._command("set_probe", mm.CMD_SET_PROBE, mm.mm_to_regs([radius]), wait=True)

    def probe_point(self, probe_centre: np.ndarray, normal: np.ndarray) -> np.ndarray:
        args = mm.target_regs(np.reshape(probe_centre, (1, 3)), np.reshape(normal, (1, 3)))
        regs = self._command("probe_point", mm.CMD_PROBE_POINT, args, wait=True)
        return mm.regs_to_mm(regs[mm.S_POINT][2:])

    def abort(self) -> None:
        """Write ABORT. It is accepted at any time and does not take the token registers: the
        aborted command keeps its token in 130 and ends with result 3, error 8."""
        self._write("abort", mm.HR_COMMAND, [mm.CMD_ABORT, next(self._tokens)])

    def scan_line(self, line_id: int, probe_centres: np.ndarray, normals: np.ndarray
                  ) -> Iterator[SampleBatch]:
        c = np.asarray(probe_centres, dtype=float).reshape(-1, 3)
        n = np.asarray(normals, dtype=float).reshape(-1, 3)
        m = len(c)
        if not 1 <= m <= mm.MAX_TARGETS or len(n) != m:
            raise BadInput(f"line {line_id}: need 1..{mm.MAX_TARGETS} targets with one "
                           f"normal each, got {m}")
        step = mm.TARGETS_PER_WRITE
        for k in range(0, m, step):
            self._write("scan_line", mm.HR_TARGETS + k * mm.TARGET_REGS,
                        mm.target_regs(c[k : k + step], n[k : k + step]))
        self._command("scan_line", mm.CMD_SCAN_LINE,
                      mm.u32_to_regs(line_id) + mm.u32_to_regs(m), wait=False, check=False)
        try:
            yield from self._stream(int(line_id), m)
        except GeneratorExit:  # the caller stopped reading mid-line: stop the probe too
            self.abort()
            raise

    # --- internals ------------------------------------------------------------------------

    def _command(self, command: str, code: int, args: list[int], wait: bool,
                 check: bool = True) -> list[int]:
        """Write [code, token, args] to HR 0; with ``wait`` poll until it finished."""
        token = next(self._tokens)
        write = [code, token, *args]
        self._write(command, mm.HR_COMMAND, write)
        deadline = time.monotonic() + self.motion_timeout
        mismatches = 0
        while True:
            regs = self._status_regs(command)
            tok, result, err = regs[mm.S_COMMAND]
            if tok != token:  # a stale status answer, or the write went astray: check again
                mismatches += 1
                if mismatches > 2 * self.retries + 1:
                    raise ProtocolError(self.url, command, f"token {tok}",
                                        f"instrument did not take command token {token}")
                if mismatches % 2 == 0:
                    self._write(command, mm.HR_COMMAND, write)  # same token: runs at most once
                continue
            if result == mm.RESULT_ERROR and check:
                self._raise_error(command, regs, err)
            if result == mm.RESULT_DONE or not wait:
                return regs
            if time.monotonic() > deadline:
                raise InstrumentTimeout(self.url, command, "running", "motion did not finish")
            time.sleep(self.poll)

    def _raise_error(self, command: str, regs: list[int], err: int) -> None:
        st = _status(regs)
        if st.state == "alarm":
            raise InstrumentAlarm(self.url, command, f"alarm {st.alarm_code}", st.alarm_code,
                                  st.alarm_text)
        if err == E_ABORTED:
            raise InstrumentAborted(self.url, command, "error 8", "aborted")
        raise CommandRejected(self.url, command, f"error {err}", err, "command failed")

    def _stream(self, line_id: int, m: int) -> Iterator[SampleBatch]:
        got = 0  # samples handed out so far; they are index 0..got-1
        deadline = time.monotonic() + self.line_timeout
        while True:
            regs = self._status_regs("scan_line")
            ln = _line(regs)
            if ln["line_id"] != line_id:
                raise ProtocolError(self.url, "scan_line", f"line {ln['line_id']}",
                                    f"instrument is not scanning line {line_id}")
            produced, state = ln["produced"], mm.LINE_STATES[min(ln["state"], 6)]
            if produced - got > mm.RING_SLOTS:
                raise ProtocolError(self.url, "scan_line", f"{produced - got} behind",
                                    "sample ring overrun: samples lost")
            while got < produced:
                k = min(produced - got, mm.RECORDS_PER_READ,
                        mm.RING_SLOTS - (ln["first_seq"] + got) % mm.RING_SLOTS)
                batch = self._records(line_id, ln["first_seq"] + got, got, k, m)
                got += k
                yield batch
            if state == "done":
                if got != m:
                    raise ProtocolError(self.url, "scan_line", f"{got} samples",
                                        f"line {line_id} ended with {got} of {m} samples")
                return
            if state in ("alarm", "aborted", "failed"):
                self._raise_error("scan_line", regs, regs[mm.S_COMMAND][2])
            if time.monotonic() > deadline:
                raise InstrumentTimeout(self.url, "scan_line", state, f"line {line_id} not done "
                                        f"within line_timeout={self.line_timeout:g} s")
            if produced == got:
                time.sleep(self.poll)

    def _records(self, line_id: int, seq0: int, index0: int, k: int, m: int) -> SampleBatch:
        """Ring records seq0..seq0+k-1, checked to be index0.. of this line (re-read if not;
        a slot that keeps holding another sample was overwritten: ProtocolError)."""
        want = (seq0 + np.arange(k)) % (1 << 32)

        def check(regs: list[int]) -> str:
            seq, index, _ = mm.regs_to_records(regs)
            if np.array_equal(seq, want) and np.array_equal(index, index0 + np.arange(k)):
                return ""
            return f"ring holds seq {seq[:2].tolist()}.. index {index[:2].tolist()}.."

        if index0 + k > m:
            raise ProtocolError(self.url, "scan_line", f"{index0 + k} samples",
                                f"line {line_id} has only {m} targets")
        try:
            regs = self._read("scan_line", mm.slot_address(seq0), k * mm.RECORD_REGS, check)
        except InstrumentTimeout as exc:
            raise ProtocolError(self.url, "scan_line", exc.reply,
                                f"ring records do not hold seq {seq0}..{seq0 + k - 1} for "
                                f"index {index0}.. (overwritten: samples lost)") from None
        _, index, xyz = mm.regs_to_records(regs)
        return SampleBatch(line_id, seq0 + np.arange(k, dtype=np.int64),
                           index.astype(np.int32), xyz)


def _status(regs: list[int]) -> Status:
    code = regs[mm.S_STATE]
    return Status(
        state=mm.STATES[code] if code < len(mm.STATES) else "alarm",
        homed=bool(regs[mm.S_FLAGS] & 1),
        probe_radius=float(mm.regs_to_mm(regs[mm.S_RADIUS])[0]),
        alarm_code=regs[mm.S_ALARM_CODE], alarm_text=mm.regs_to_str(regs[mm.S_ALARM_TEXT]),
        position=tuple(float(v) for v in mm.regs_to_mm(regs[mm.S_POSITION])),  # type: ignore[arg-type]
    )


def _line(regs: list[int]) -> dict[str, int]:
    b = regs[mm.S_LINE]
    out = {name: int(mm.regs_to_u32(b[o : o + 2])[0]) for name, o in mm.LINE_FIELDS.items()}
    out["state"] = b[2]
    return out


def factory_modbus(url: str, **opts: Any) -> ModbusInstrument:
    """``modbus+tcp://host:port?unit=1`` and ``modbus+rtu://PORT?baud=&parity=&unit=``."""
    u = parse_url(url)
    unit = int(u.number("unit", 1, 0, 247))
    timeout = u.number("timeout", 1.0, 0.01, 600)
    kw: dict[str, Any] = {"timeout": timeout, "retries": int(u.number("retries", 3, 0, 20)),
                          "motion_timeout": u.number("motion_timeout", MOTION_TIMEOUT_S, 1, 3600),
                          "line_timeout": u.number("line_timeout", LINE_TIMEOUT_S, 1, 86400)}
    if u.scheme == "modbus+tcp":
        host, port = u.host_port(502)

        def make() -> Any:
            return ModbusTcpClient(host, port=port, timeout=timeout, retries=0)
    elif u.scheme == "modbus+rtu":
        target = u.target
        if target.startswith("socket://"):
            parse_url(target).host_port(502)
        elif not target.startswith("/"):
            raise BadInput(f"instrument URL {url!r}: modbus+rtu needs a device path or "
                           "socket://host:port")
        baud = int(u.number("baud", 115200, 50, 4_000_000))
        parity = u.options.get("parity", "N").upper()
        if parity not in ("N", "E", "O"):
            raise BadInput(f"instrument URL {url!r}: parity={parity!r} is not N, E or O")

        if target.startswith("socket://"):  # RTU frames over TCP
            host, port = parse_url(target).host_port(502)

            def make() -> Any:
                return ModbusTcpClient(host, port=port, framer=FramerType.RTU,
                                       timeout=timeout, retries=0)
        else:

            def make() -> Any:
                return ModbusSerialClient(target, framer=FramerType.RTU, baudrate=baud,
                                          parity=parity, timeout=timeout, retries=0)
    else:
        raise BadInput(f"instrument URL {url!r}: not a modbus+tcp or modbus+rtu URL")
    kw.update(opts)
    try:
        return ModbusInstrument(url, make, unit=unit, **kw)
    except TypeError as exc:
        raise BadInput(f"instrument {url!r}: {exc}") from None
