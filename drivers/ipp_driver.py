"""Driver for coordinate measuring machines with an I++ DME server (docs/ipp-dme.md).

``ipp://HOST:PORT?tool=Probe1&mode=point`` (options in :mod:`toothscan.drivers.ipp_options`).
A session: ``StartSession``, ``GetDMEVersion``, ``GetMachineClass``, the tool (``FindTool``,
``ChangeTool``, the radius from ``GetProp(Tool.AvrRadius())``), speeds (``SetProp``), the
report formats (``OnPtMeasReport`` / ``OnScanReport``) and the part alignment
(``SetCsyTransformation(PartCsy, ...)``, ``SetCoordSystem(PartCsy)``, checked by reading the
position in both systems); lines are measured by :mod:`toothscan.drivers.ipp_measure`.

Errors: a response error of severity 2 or more puts the server in its error state; the driver
sends ``ClearAllErrors()`` (and ``GetErrorInfo`` for an error number the server defines) and
raises (:func:`exception_for`): ``0006`` transaction aborted as
:class:`InstrumentAborted`, machine errors (limits, collision, emergency stop, severity 9) as
:class:`InstrumentAlarm`, everything else (surface not found, bad argument, ...) as
:class:`CommandRejected`. Warnings (severity 0, 1) are reported as fault events. A broken
session (timeout, malformed or over-long line, unknown tag, lost connection) raises the
session's error; the next call reconnects and runs ``StartSession`` again.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator

import numpy as np

from toothscan.drivers.instrument import (
    CommandRejected,
    ConnectionLost,
    FaultEvent,
    Identity,
    Instrument,
    InstrumentAborted,
    InstrumentAlarm,
    InstrumentError,
    ProtocolError,
    SampleBatch,
    Status,
)
from toothscan.drivers.ipp_align import CONVENTIONS, CsyTransform, csy_arguments
from toothscan.drivers.ipp_codec import (
    ERRORS,
    Call,
    IppError,
    Name,
    call,
    number,
    parse_items,
    props,
)
from toothscan.drivers.ipp_options import IppOptions, parse_options
from toothscan.drivers.ipp_session import IppLink, IppSession, TcpLink, Transaction, WireLog
from toothscan.geometry.errors import BadInput

ALARM_CODES = frozenset({500, 503, 1000, 1002, 1004, 1005, 1008, 1009, 1500, 1501, 2000,
                         2500, 2501, 2502, 2503, 2504})
"""Errors that mean the machine stopped for a reason a re-scan does not fix."""
NOT_MEASURING = ("NoTool", "UnDefTool", "BaseTool")
RADIUS_TOLERANCE = 1e-6  # mm
ALIGN_TOLERANCE = 1e-3  # mm
BACKOFF_S = 0.1


def version_tuple(text: str) -> tuple[int, ...]:
    """'1.4.3' -> (1, 4, 3); unknown parts count as 0."""
    parts = []
    for piece in text.split("."):
        digits = "".join(c for c in piece if c.isdigit())
        parts.append(int(digits) if digits else 0)
    return tuple(parts)


def exception_for(url: str, command: str, err: IppError) -> InstrumentError:
    """The driver exception for a server error of severity 2 or more."""
    if err.code == 6:
        return InstrumentAborted(url, command, str(err), "transaction aborted")
    if err.severity >= 9 or err.code in ALARM_CODES:
        return InstrumentAlarm(url, command, str(err), err.code, err.text)
    return CommandRejected(url, command, str(err), err.code, err.text)


class IppInstrument(Instrument):
    """An I++ DME server as a toothscan instrument (see the module doc).

    ``link_factory`` makes the transport of each session (default TCP to host:port).
    One thread measures at a time; :meth:`abort` may be called from any thread.
    """

    def __init__(self, url: str, host: str, port: int, options: IppOptions,
                 link_factory: Callable[[], IppLink] | None = None) -> None:
        self.url = url
        self.host, self.port = host, port
        self.options = options
        self.link_factory = link_factory or (lambda: TcpLink(host, port, options.timeout))
        self.session: IppSession | None = None
        self.version = ""
        self.machine_class = ""
        self.tool = ""
        self.radius = 0.0
        self.convention = CONVENTIONS[0]
        self.seq = 0  # I++ has no sample numbers: the driver numbers samples as they arrive
        self.last_error: IppError | None = None
        self._log: WireLog | None = None
        self._abort_tr: Transaction | None = None
        self._needs_clear = False
        self._aligned = True
        self._homed = False
        self._lock = threading.RLock()

    # --- the Instrument interface ---------------------------------------------------------

    def connect(self) -> None:
        """Open a session (retried with backoff while the server refuses or is busy)."""
        with self._lock:
            self.close()
            if self.options.log and self._log is None:
                self._log = WireLog(self.options.log)
            error: InstrumentError | None = None
            for attempt in range(self.options.retries + 1):
                if attempt:
                    time.sleep(BACKOFF_S * 2 ** (attempt - 1))
                try:
                    self._start_session()
                    return
                except (ConnectionLost, _Busy) as exc:
                    error = exc
                    self._drop_session()
                except BaseException:  # a refused session or a bad choice: let go of it
                    self.close()
                    raise
            assert error is not None
            raise error

    def close(self) -> None:
        with self._lock:
            session = self.session
            if session is not None and session.alive:
                try:
                    if self._abort_tr is not None and not self._abort_tr.done:
                        session.wait(self._abort_tr, min(self.options.motion_timeout, 5.0))
                    session.call("EndSession()", timeout=min(self.options.timeout, 2.0))
                except InstrumentError:
                    pass
            self._abort_tr = None
            self._needs_clear = False
            self._drop_session()
            if self._log is not None:
                self._log.close()
                self._log = None

    def identify(self) -> Identity:
        self.ready()
        return Identity(model=f"I++ DME {self.machine_class or 'server'}",
                        firmware=f"DME {self.version}", protocol_version=f"I++ DME {self.version}",
                        serial_number=f"{self.host}:{self.port} tool {self.tool}",
                        probe_radius=self.radius)

    def home(self) -> None:
        """Home the machine unless it is homed already; then check the part alignment."""
        self.ready()
        if not self._is_homed():
            self.command("Home()", self.options.motion_timeout)
        if not self._aligned:
            self._verify_alignment()

    def set_probe(self, radius: float) -> None:
        """I++ tools have a calibrated radius: check it instead (BadInput if it differs)."""
        self.ready()
        if not abs(radius - self.radius) <= RADIUS_TOLERANCE:
            raise BadInput(f"{self.url}: tool {self.tool!r} has radius {self.radius:g} mm, not "
                           f"{radius:g} mm: choose the tool with tool=NAME")

    def probe_point(self, probe_centre: np.ndarray, normal: np.ndarray) -> np.ndarray:
        from toothscan.drivers.ipp_measure import probe_one

        self.ready()
        return probe_one(self, np.asarray(probe_centre, float), np.asarray(normal, float))

    def scan_line(self, line_id: int, probe_centres: np.ndarray, normals: np.ndarray
                  ) -> Iterator[SampleBatch]:
        from toothscan.drivers.ipp_measure import scan_curve, scan_points

        centres = np.asarray(probe_centres, dtype=float).reshape(-1, 3)
        norms = np.asarray(normals, dtype=float).reshape(-1, 3)
        if len(centres) == 0 or len(norms) != len(centres):
            raise BadInput(f"line {line_id}: need targets with one normal each, got "
                           f"{len(centres)} and {len(norms)}")
        if not (np.isfinite(centres).all() and np.isfinite(norms).all()
                and np.abs(centres).max() < 1e6 and (np.linalg.norm(norms, axis=1) > 0).all()):
            raise BadInput(f"line {line_id}: targets must be finite (|x| < 1e6 mm) with "
                           "normals of non-zero length")
        self.ready()
        if not self._aligned:
            self._verify_alignment()
        scan = scan_curve if self.options.mode == "scan" else scan_points
        yield from scan(self, int(line_id), centres,
                        norms / np.linalg.norm(norms, axis=1)[:, None])

    def status(self) -> Status:
        self.ready()
        tr = self.session_call("GetErrStatusE()", event=True)
        in_error = self.values(tr, "GetErrStatusE", ("ErrStatus",))["ErrStatus"][0] != 0
        busy = any(t.name not in ("GetErrStatusE",) for t in self.session.in_flight())
        if in_error:  # only GetErrStatusE is answered now: the rest as last known
            err = self.last_error or IppError(3, 1000, "", "Machine in error state")
            return Status("alarm", self._homed, self.radius, err.code, err.text)
        homed = self._is_homed()
        pos = self._position()
        return Status("moving" if busy else "idle", homed, self.radius,
                      position=tuple(float(v) for v in pos))  # type: ignore[arg-type]

    def abort(self) -> None:
        """``AbortE()`` on the fast queue; the measuring thread sees its commands aborted."""
        session = self.session
        if session is None or not session.alive:
            return
        self._abort_tr = session.start("AbortE()", event=True)
        self._needs_clear = True

    # --- commands (also used by ipp_measure) --------------------------------------------------

    def session_call(self, text: str, timeout: float | None = None, event: bool = False
                     ) -> Transaction:
        """Run one command to completion; no error handling (see :meth:`command`)."""
        assert self.session is not None
        return self.session.call(text, event=event, timeout=timeout or self.options.timeout)

    def command(self, text: str, timeout: float | None = None, event: bool = False
                ) -> Transaction:
        """Run one command and raise for its errors (after ClearAllErrors)."""
        tr = self.session_call(text, timeout, event)
        self.check(tr)
        return tr

    def check(self, tr: Transaction, line_id: int | None = None, what: str = "") -> None:
        """Report warnings; for an error of severity >= 2 (or an unsolicited one) clear the
        server's error state and raise."""
        errors = tr.errors + self._unsolicited()
        severe = [e for e in errors if e.severity >= 2]
        for err in errors:
            if err.severity < 2:
                self.report(FaultEvent("warning", tr.name, f"{err}{what}", "continued", line_id,
                                       {"code": err.code, "severity": err.severity}))
        if not severe:
            return
        err = next((e for e in severe if e.code != 6), severe[0])
        self.last_error = err
        if err.code != 6:
            self.report(FaultEvent("server-error", tr.name, f"{err}{what}",
                                   "ClearAllErrors; the command failed", line_id,
                                   {"code": err.code, "severity": err.severity,
                                    "method": err.method}))
        try:
            self.clear_errors()
            err = self._explained(err)
        except InstrumentError:  # the session ended: the next StartSession clears anyway
            pass
        raise exception_for(self.url, tr.name, err)

    def _explained(self, err: IppError) -> IppError:
        """A server-defined error (not in the spec's table) with the server's own text from
        ``GetErrorInfo``."""
        if err.code in ERRORS:
            return err
        tr = self.session_call(call("GetErrorInfo", err.code))
        if tr.errors or not tr.data:
            self.clear_errors()
            return err
        items = parse_items_safe(self, "GetErrorInfo", tr.data[0])
        info = str(items[0]) if items and isinstance(items[0], str) else tr.data[0]
        return IppError(err.severity, err.code, err.method, f"{err.text} ({info})")

    def clear_errors(self) -> None:
        """Leave the server's error state (after an AbortE: once the AbortE is complete)."""
        abort, self._abort_tr = self._abort_tr, None
        if abort is not None and not abort.done:
            self.session.wait(abort, self.options.motion_timeout)
        self._needs_clear = False
        self.session_call("ClearAllErrors()")

    def next_seq(self, n: int) -> np.ndarray:
        seq = np.arange(self.seq, self.seq + n, dtype=np.int64)
        self.seq += n
        return seq

    # --- session set-up -----------------------------------------------------------------------

    def ready(self) -> None:
        """A live session with the server out of its error state (reconnecting if needed)."""
        if self.session is None or not self.session.alive:
            self.connect()
        if self._needs_clear:
            self.clear_errors()

    def _drop_session(self) -> None:
        session, self.session = self.session, None
        if session is not None:
            session.close()

    def _start_session(self) -> None:
        session = IppSession(self.link_factory(), self.url, self.options.timeout, self._log)
        self.session = session
        session.open()
        try:
            tr = session.call("StartSession()")
        except ConnectionLost:
            self._raise_if_busy()
            raise
        self._raise_if_busy()
        self.check(tr)
        self._needs_clear = False
        self.version = self._dme_version()
        if self.options.mode == "scan" and version_tuple(self.version) < (1, 4, 3):
            raise BadInput(f"{self.url}: mode=scan needs ScanOnCurve (I++ DME 1.4.3); the "
                           f"server speaks {self.version}: use mode=point")
        self.machine_class = self._machine_class()
        self._choose_tool()
        self.radius = self._tool_radius()
        self._set_speeds()
        self._set_reports()
        self._set_alignment()

    def _raise_if_busy(self) -> None:
        busy = [e for e in self.session.unsolicited if e.code == 8]
        if busy:
            raise _Busy(self.url, "StartSession", str(busy[0]),
                        "the server is controlled by another client")

    def _dme_version(self) -> str:
        tr = self.session_call("GetDMEVersion()")
        if tr.errors:  # a server older than 1.4 (0501 unsupported command)
            self.clear_errors()
            return "1.3"
        return str(self.values(tr, "GetDMEVersion", ("DMEVersion",))["DMEVersion"][0])

    def _machine_class(self) -> str:
        tr = self.command("GetMachineClass()")
        value = self.values(tr, "GetMachineClass", ("GetMachineClass",))["GetMachineClass"]
        return str(value[0]) if value else ""

    def _choose_tool(self) -> None:
        wanted = self.options.tool
        if wanted:
            tr = self.session_call(call("FindTool", wanted))
            if tr.errors:
                self.clear_errors()
                raise BadInput(f"{self.url}: tool {wanted!r} not found (the server's tools: "
                               f"{', '.join(self._tools()) or 'none'})")
            # also when it is active: the server knows whether a change needs motion
            self.command(call("ChangeTool", wanted), self.options.motion_timeout)
        active = self._tool_name()
        if active in NOT_MEASURING or (wanted and active != wanted):
            raise BadInput(f"{self.url}: the active tool is {active!r}: give tool=NAME (the "
                           f"server's tools: {', '.join(self._tools()) or 'none'})")
        self.tool = active

    def _tool_name(self) -> str:
        tr = self.command("GetProp(Tool.Name())")
        return str(self.values(tr, "GetProp", ("Tool.Name",))["Tool.Name"][0])

    def _tools(self) -> list[str]:
        tr = self.command("EnumTools()")
        return [str(item) for body in tr.data for item in parse_items(body)]

    def _tool_radius(self) -> float:
        given = self.options.radius
        if version_tuple(self.version) >= (1, 4, 3):
            tr = self.session_call("GetProp(Tool.AvrRadius())")
            if not tr.errors:
                radius = float(self.values(tr, "GetProp", ("Tool.AvrRadius",))
                               ["Tool.AvrRadius"][0])
                if given is not None and abs(given - radius) > RADIUS_TOLERANCE:
                    raise BadInput(f"{self.url}: tool {self.tool!r} has radius {radius:g} mm, "
                                   f"not radius={given:g}")
                return radius
            self.clear_errors()
        if given is None:
            raise BadInput(f"{self.url}: the server (I++ DME {self.version}) does not report "
                           "the tool radius: give the calibrated ball radius as radius=R")
        return given

    def _set_speeds(self) -> None:
        o = self.options
        for prop, value in (("Tool.PtMeasPar.Speed", o.probe_speed),
                            ("Tool.GoToPar.Speed", o.move_speed),
                            ("Tool.ScanPar.Speed", o.scan_speed if o.mode == "scan" else None)):
            if value is not None:
                self.command(call("SetProp", Call(prop, (value,))))

    def _set_reports(self) -> None:
        names = self.report_names()
        self.command(call("OnPtMeasReport", *props(*names)))
        if self.options.mode == "scan":
            self.command(call("OnScanReport", *props(*names)))
            self.command("ScanOnCurveDensity(Dis(1), Angle(10), AtNominals(1))")

    def _set_alignment(self) -> None:
        frame = self.options.frame
        if frame.is_identity:
            self.command(call("SetCoordSystem", Name("MachineCsy")))
            self._aligned = True
            return
        self._send_alignment(self.convention)
        self._aligned = False
        try:
            self._verify_alignment()
        except CommandRejected:  # e.g. no position before homing: check after Home
            pass

    def _send_alignment(self, convention: str) -> None:
        args = csy_arguments(self.options.frame, convention)
        self.command(call("SetCsyTransformation", Name("PartCsy"), *args))
        self.command(call("SetCoordSystem", Name("PartCsy")))

    def _verify_alignment(self) -> None:
        """Read the position in PartCsy and in MachineCsy: PartCsy must be the gear frame.
        A server that applies the other reading of the spec's translation gets the
        arguments of that reading (checked again)."""
        frame = self.options.frame
        for _ in CONVENTIONS:
            part = self._position()
            self.command(call("SetCoordSystem", Name("MachineCsy")))
            machine = self._position()
            self.command(call("SetCoordSystem", Name("PartCsy")))
            if np.abs(part - frame.to_gear(machine)).max() <= ALIGN_TOLERANCE:
                self._aligned = True
                return
            other = next(c for c in CONVENTIONS if c != self.convention)
            sent = CsyTransform.from_arguments(csy_arguments(frame, self.convention), other)
            if np.abs(part - sent.from_machine(machine)).max() > ALIGN_TOLERANCE:
                break
            self.convention = other
            self._send_alignment(other)
        raise ProtocolError(self.url, "SetCsyTransformation", f"PartCsy position {part}",
                            f"the server's PartCsy is not the gear frame given (machine "
                            f"position {machine}): check the part alignment")

    # --- small queries --------------------------------------------------------------------------

    def _is_homed(self) -> bool:
        tr = self.command("IsHomed()")
        self._homed = self.values(tr, "IsHomed", ("IsHomed",))["IsHomed"][0] != 0
        return self._homed

    def _position(self) -> np.ndarray:
        tr = self.command("Get(X(), Y(), Z())")
        v = self.values(tr, "Get", ("X", "Y", "Z"))
        return np.array([v["X"][0], v["Y"][0], v["Z"][0]], dtype=float)

    def values(self, tr: Transaction, command: str, names: tuple[str, ...]
                ) -> dict[str, tuple]:
        """The data of a transaction as name -> arguments; exactly ``names``, in order."""
        items = [item for body in tr.data for item in parse_items_safe(self, command, body)]
        got = tuple(item.name if isinstance(item, Call) else "" for item in items)
        if got != names:
            raise ProtocolError(self.url, command, "; ".join(tr.data)[:200],
                                f"expected data {', '.join(n + '()' for n in names)}")
        return {item.name: item.args for item in items}  # type: ignore[union-attr]

    def report_names(self) -> tuple[str, ...]:
        """What a point report holds: X, Y, Z, IJK (and ER for surface reports)."""
        return ("X", "Y", "Z", "IJK") + (("ER",) if self.options.report == "surface" else ())

    def _unsolicited(self) -> list[IppError]:
        session = self.session
        if session is None or not session.unsolicited:
            return []
        errors, session.unsolicited = session.unsolicited, []
        return errors


class _Busy(ConnectionLost):
    """The server refused the session: another client controls it."""


def parse_items_safe(inst: IppInstrument, command: str, body: str) -> list:
    """parse_items, with a ProtocolError naming the command and the reply."""
    try:
        return parse_items(body)
    except BadInput as exc:
        raise ProtocolError(inst.url, command, body[:200], f"malformed data: {exc}") from None


def coordinates(values: np.ndarray) -> str:
    """``X(x), Y(y), Z(z)`` of one point."""
    x, y, z = (number(v) for v in values)
    return f"X({x}), Y({y}), Z({z})"


def factory_ipp(url: str, **opts: object) -> IppInstrument:
    """``ipp://HOST:PORT?options`` (see :mod:`toothscan.drivers.ipp_options`)."""
    host, port, options = parse_options(url)
    link_factory = opts.pop("link_factory", None)
    if opts:
        raise BadInput(f"instrument {url!r}: unknown driver option {sorted(opts)[0]!r}")
    return IppInstrument(url, host, port, options, link_factory)
