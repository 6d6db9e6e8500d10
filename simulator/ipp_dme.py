"""The simulated CMM behind the I++ DME server: session and error state, tools and their
properties, coordinate systems, report formats, daemons; the motion commands are in
:mod:`toothscan.simulator.ipp_motion`.

Frames: the simulator's coordinates are the gear frame; the part sits on the simulated CMM
at ``pose`` (a :class:`~toothscan.drivers.ipp_align.PartFrame`: machine = origin + R gear,
default the identity). ``MachineCsy`` is the machine frame; ``PartCsy``,
``MoveableMachineCsy`` and ``MultipleArmCsy`` are each the machine frame transformed by their
``SetCsyTransformation`` (``convention`` 'nist': part = M machine + (X0, Y0, Z0), as NIST's
reference server does; 'origin': part = M (machine - (X0, Y0, Z0))).

State rules (spec §6.2.5, §6.3.1): only StartSession / EndSession outside a session (else
0008); an error of severity 2 or more (and AbortE) leaves the server in its error state, where
everything but ClearAllErrors, GetErrStatusE, GetXtdErrStatus and EndSession gets 0514.
"""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from toothscan.drivers.ipp_align import PartFrame
from toothscan.drivers.ipp_codec import ERRORS, Call, Command, Item, Name, number
from toothscan.simulator.instrument import SimInstrument
from toothscan.simulator.ipp_tools import PropertyError, SimTool, property_path

Emit = Callable[[str], None]
CSYS = ("MachineCsy", "MoveableMachineCsy", "MultipleArmCsy", "PartCsy")
TRANSFORMS = ("PartCsy", "JogDisplayCsy", "JogMoveCsy", "SensorCsy", "MoveableMachineCsy",
              "MultipleArmCsy")
IN_ERROR_STATE = ("ClearAllErrors", "GetErrStatusE", "GetXtdErrStatus", "EndSession")
HIDDEN_TOOLS = ("BaseTool", "UnDefTool")
GET_KEYS = ("X", "Y", "Z", "Tool.A", "Tool.B", "Tool.C")
REPORT_KEYS = (*GET_KEYS, "IJK", "ER", "Q")
NOT_SIMULATED = ("AlignPart", "AlignTool", "CenterPart", "TiltPart", "TiltCenterPart",
                 "LockAxis", "LockPosition", "ReQualify", "ScanOnLine", "ScanOnCircle",
                 "ScanInPlaneEndIsSphere", "ScanInPlaneEndIsPlane", "ScanInPlaneEndIsCyl",
                 "ScanInCylEndIsSphere", "ScanInCylEndIsPlane", "ScanUnknownDensity")


class IppFault(Exception):
    """A command failed with I++ error ``code``; ``cause`` goes into the error's method field."""

    def __init__(self, code: int, cause: str, severity: int | None = None) -> None:
        self.code = code
        self.cause = cause
        self.severity = ERRORS[code][0] if severity is None else severity
        super().__init__(f"{code:04d}: {cause}")


@dataclass
class Daemon:
    """An OnMoveReportE daemon: reports the position every ``interval`` s or ``distance`` mm
    (at most 10 per second)."""

    tag: str
    interval: float | None
    distance: float | None
    keys: tuple[str, ...]
    stop: threading.Event
    thread: threading.Thread | None = None


class SimDme:
    """The state machine of one simulated CMM (shared by the clients that come and go)."""

    def __init__(self, inst: SimInstrument, *, pose: PartFrame | None = None,
                 report: str = "centre", version: str = "1.4.3", convention: str = "nist",
                 machine_class: str = "CartCMM") -> None:
        from toothscan.simulator.ipp_motion import MOTION

        self.inst = inst
        self.pose = pose or PartFrame.identity()
        self.report = report
        self.version = version
        self.version_tuple = tuple(int(p) for p in version.split("."))
        self.convention = convention
        self.machine_class = machine_class
        radius = inst.status().probe_radius
        self.tools = {name: SimTool(name, r) for name, r in (
            ("BaseTool", None), ("UnDefTool", None), ("NoTool", None), ("RefTool", radius),
            ("Probe1", radius))}
        self.active = "Probe1"
        self.found = "UnDefTool"
        self.csy = "MachineCsy"
        self.transforms: dict[str, tuple[float, ...]] = dict.fromkeys(TRANSFORMS, (0.0,) * 6)
        self.user_enabled = False
        self.in_session = False
        self.state = "ok"  # 'ok' | 'erred' | 'aborted'
        self.pt_report: tuple[str, ...] = ("X", "Y", "Z")
        self.scan_report: tuple[str, ...] = ("X", "Y", "Z", "Q")
        self.density = {"Dis": 1.0, "Angle": 10.0, "AtNominals": 0.0}
        self.daemons: dict[str, Daemon] = {}
        self.lines = 0
        self.lock = threading.RLock()
        self.handlers: dict[str, Callable[[tuple[Item, ...], Emit], None]] = {
            "StartSession": self._start_session, "EndSession": self._end_session,
            "ClearAllErrors": self._clear, "GetErrorInfo": self._error_info,
            "GetDMEVersion": self._version, "GetMachineClass": self._machine,
            "GetErrStatusE": self._err_status, "GetXtdErrStatus": self._xtd_status,
            "IsHomed": self._is_homed, "EnableUser": self._enable_user,
            "DisableUser": self._disable_user, "IsUserEnabled": self._is_user_enabled,
            "EnumTools": self._enum_tools, "ChangeTool": self._change_tool,
            "SetTool": self._set_tool, "FindTool": self._find_tool,
            "GetChangeToolAction": self._change_action, "GetProp": self._get_prop,
            "GetPropE": self._get_prop, "SetProp": self._set_prop,
            "EnumProp": self._enum_prop, "EnumAllProp": self._enum_all_prop,
            "SetCoordSystem": self._set_csy, "GetCoordSystem": self._get_csy,
            "SetCsyTransformation": self._set_transform,
            "GetCsyTransformation": self._get_transform,
            "OnPtMeasReport": self._on_ptmeas_report, "OnScanReport": self._on_scan_report,
            "StopDaemon": self._stop_daemon, "StopAllDaemons": self._stop_all,
            "ScanOnLineHint": self._hint(2), "ScanOnCircleHint": self._hint(2),
            "ScanUnknownHint": self._hint(1),
        }
        for name, handler in MOTION.items():
            self.handlers[name] = handler.__get__(self)  # bind the motion commands
        if self.version_tuple < (1, 4, 3):
            for name in ("ScanOnCurve", "ScanOnCurveHint", "ScanOnCurveDensity"):
                self.handlers.pop(name, None)

    # --- dispatch ---------------------------------------------------------------------------

    def run(self, cmd: Command, emit: Emit) -> None:
        """Run one command (data through ``emit``); IppFault for an error response."""
        self.admit(cmd)
        handler = self.handlers.get(cmd.name)
        if handler is None:
            why = "not simulated" if cmd.name in NOT_SIMULATED else "unknown command"
            raise IppFault(501, f"{cmd.name}: {why} (I++ DME {self.version})")
        handler(cmd.args, emit)

    def admit(self, cmd: Command) -> None:
        """The state rules: IppFault if ``cmd`` may not run now."""
        name = cmd.name
        if cmd.is_event != name.endswith("E"):
            raise IppFault(1, f"{name}: {'non-' * cmd.is_event}event command with "
                              f"{'an event' if cmd.is_event else 'a command'} tag")
        if not self.in_session and name not in ("StartSession", "EndSession"):
            raise IppFault(8, f"{name}: no session (StartSession first)")
        if (self.state != "ok" and name not in IN_ERROR_STATE
                and name not in ("StartSession", "AbortE")):
            raise IppFault(514, f"{name}: in error state")

    def fail(self, severity: int, aborted: bool = False) -> None:
        """An error was answered: severity >= 2 (or an abort) enters the error state."""
        if aborted:
            self.state = "aborted"
        elif severity >= 2:
            self.state = "erred"

    def close_session(self) -> None:
        """The client went away: stop the daemons, end the session."""
        self._stop_daemons()
        self.in_session = False

    # --- frames -----------------------------------------------------------------------------

    def _transform(self):
        from toothscan.drivers.ipp_align import CsyTransform

        if self.csy == "MachineCsy":
            return None
        return CsyTransform.from_arguments(self.transforms[self.csy], self.convention)

    def to_gear(self, p: np.ndarray) -> np.ndarray:
        t = self._transform()
        return self.pose.to_gear(p if t is None else t.to_machine(p))

    def from_gear(self, g: np.ndarray) -> np.ndarray:
        m, t = self.pose.to_machine(g), self._transform()
        return m if t is None else t.from_machine(m)

    def dir_to_gear(self, v: np.ndarray) -> np.ndarray:
        t = self._transform()
        return (v if t is None else t.direction_to_machine(v)) @ self.pose.rotation

    def dir_from_gear(self, v: np.ndarray) -> np.ndarray:
        m, t = v @ self.pose.rotation.T, self._transform()
        return m if t is None else t.direction_from_machine(m)

    def position(self) -> np.ndarray:
        """The tool centre in the selected coordinate system."""
        return self.from_gear(np.array(self.inst.status().position))

    # --- session and errors -------------------------------------------------------------------

    def _start_session(self, args, emit) -> None:
        _no_args(args, "StartSession")
        if self.in_session:
            raise IppFault(8, "StartSession: a session is active (EndSession first)")
        self.in_session = True
        self.state = "ok"
        self.pt_report, self.scan_report = ("X", "Y", "Z"), ("X", "Y", "Z", "Q")
        self.density = {"Dis": 1.0, "Angle": 10.0, "AtNominals": 0.0}

    def _end_session(self, args, emit) -> None:
        _no_args(args, "EndSession")
        self.close_session()

    def _clear(self, args, emit) -> None:
        _no_args(args, "ClearAllErrors")
        self.state = "ok"

    def _error_info(self, args, emit) -> None:
        if len(args) != 1 or not isinstance(args[0], float) or args[0] != int(args[0]):
            raise IppFault(502, "GetErrorInfo: expects one error number")
        if int(args[0]) not in ERRORS:
            raise IppFault(509, f"GetErrorInfo: no error {int(args[0]):04d}")
        emit(f'"{ERRORS[int(args[0])][1]}"')

    def _version(self, args, emit) -> None:
        _no_args(args, "GetDMEVersion")
        emit(f'DMEVersion("{self.version}")')

    def _machine(self, args, emit) -> None:
        _no_args(args, "GetMachineClass")
        emit(f'GetMachineClass("{self.machine_class}")')

    def _err_status(self, args, emit) -> None:
        _no_args(args, "GetErrStatusE")
        emit(f"ErrStatus({int(self.state != 'ok')})")

    def _xtd_status(self, args, emit) -> None:
        _no_args(args, "GetXtdErrStatus")
        emit(f"IsHomed({int(self.inst.status().homed)})")
        emit(f"IsUserEnabled({int(self.user_enabled)})")

    def _is_homed(self, args, emit) -> None:
        _no_args(args, "IsHomed")
        emit(f"IsHomed({int(self.inst.status().homed)})")

    def _enable_user(self, args, emit) -> None:
        _no_args(args, "EnableUser")
        self.user_enabled = True

    def _disable_user(self, args, emit) -> None:
        _no_args(args, "DisableUser")
        self.user_enabled = False

    def _is_user_enabled(self, args, emit) -> None:
        _no_args(args, "IsUserEnabled")
        emit(f"IsUserEnabled({int(self.user_enabled)})")

    def _hint(self, n: int):
        def hint(args, emit) -> None:
            if len(args) != n or not all(isinstance(a, float) for a in args):
                raise IppFault(502, f"hint: expects {n} numbers")
            if args[-1] <= 0:
                raise IppFault(509, "hint: values must be greater than zero")
        return hint

    # --- tools and properties -----------------------------------------------------------------

    def tool(self, head: str = "Tool") -> SimTool:
        tool = self.tools[self.active if head == "Tool" else self.found]
        if tool.name == "UnDefTool":
            raise IppFault(1503, f"{head}: no tool defined")
        return tool

    def _tool_arg(self, args, command: str) -> str:
        if len(args) != 1:
            raise IppFault(502, f"{command}: expects one tool name")
        if not isinstance(args[0], str) or isinstance(args[0], Name):
            raise IppFault(509, f"{command}: the tool name must be a string")
        return args[0]

    def _enum_tools(self, args, emit) -> None:
        _no_args(args, "EnumTools")
        for name in self.tools:
            if name not in HIDDEN_TOOLS:
                emit(f'"{name}"')

    def _change_tool(self, args, emit) -> None:
        self._set_tool(args, emit, "ChangeTool")

    def _set_tool(self, args, emit, command: str = "SetTool") -> None:
        name = self._tool_arg(args, command)
        if name not in self.tools:
            raise IppFault(1502, f"{command}: no tool {name}")
        if name in HIDDEN_TOOLS:
            raise IppFault(1503, f"{command}: {name} cannot be activated")
        tool = self.tools[name]
        tool.reset()
        if tool.radius is not None:
            self.inst.set_probe(tool.radius)
        self.active = name

    def _find_tool(self, args, emit) -> None:
        name = self._tool_arg(args, "FindTool")
        if name not in self.tools or name == "UnDefTool":
            self.found = "UnDefTool"
            raise IppFault(1502, f"FindTool: no tool {name}")
        self.found = name

    def _change_action(self, args, emit) -> None:
        name = self._tool_arg(args, "GetChangeToolAction")
        if name not in self.tools or name in HIDDEN_TOOLS:
            raise IppFault(1502, f"GetChangeToolAction: no tool {name}")
        emit("ChangeToolAction(Switch, X(0), Y(0), Z(0))")

    def _get_prop(self, args, emit) -> None:
        if not args:
            raise IppFault(502, "GetProp: expects properties")
        values = []
        for item in args:
            head, path, values_in = self._prop(item)
            if values_in:
                raise IppFault(502, f"GetProp: {item.name}() takes no value")  # type: ignore
            values.append(self._call_prop(self.tool(head).get, head, path, self.version_tuple))
        emit(", ".join(values))

    def _set_prop(self, args, emit) -> None:
        if not args:
            raise IppFault(502, "SetProp: expects properties with values")
        warning: IppFault | None = None
        for item in args:
            head, path, value = self._prop(item)
            if len(value) != 1 or not isinstance(value[0], float):
                raise IppFault(502, f"SetProp: {item.name}(...) needs one number")  # type: ignore
            tool = self.tool(head)
            try:
                self._call_prop(tool.set, path, value[0], self.version_tuple)
            except IppFault as fault:
                if fault.code != 504:
                    raise
                warning = warning or fault
            if head == "Tool" and path[1:2] == ["Speed"] and path[0] in ("GoToPar", "ScanPar"):
                key = "axis_speed" if path[0] == "GoToPar" else "scan_speed"
                speed = tool.blocks[path[0]]["Speed"].act
                self.inst.timing = dataclasses.replace(self.inst.timing, **{key: speed})
        if warning is not None:
            raise warning

    def _enum_prop(self, args, emit, everything: bool = False) -> None:
        if len(args) != 1 or not isinstance(args[0], Call) or args[0].args:
            raise IppFault(502, "EnumProp: expects one property block, e.g. Tool.PtMeasPar()")
        head, _, rest = args[0].name.partition(".")
        if head not in ("Tool", "FoundTool"):
            raise IppFault(509, "EnumProp: the first part must be Tool or FoundTool")
        tool = self.tool(head)
        path = rest.split(".") if rest else []
        for line in self._call_prop(tool.enumerate, path, everything, self.version_tuple):
            emit(line)

    def _enum_all_prop(self, args, emit) -> None:
        self._enum_prop(args, emit, everything=True)

    def _prop(self, item: Item) -> tuple[str, list[str], tuple]:
        return self._call_prop(property_path, item)

    @staticmethod
    def _call_prop(fn, *args):
        try:
            return fn(*args)
        except PropertyError as exc:
            raise IppFault(exc.code, exc.detail) from None

    # --- coordinate systems and reports --------------------------------------------------------

    def _set_csy(self, args, emit) -> None:
        if len(args) != 1 or not isinstance(args[0], Name) or args[0] not in CSYS:
            raise IppFault(509, f"SetCoordSystem: expects one of {', '.join(CSYS)}")
        self.csy = str(args[0])

    def _get_csy(self, args, emit) -> None:
        _no_args(args, "GetCoordSystem")
        emit(f"CoordSystem({self.csy})")

    def _set_transform(self, args, emit) -> None:
        if len(args) != 7 or not all(isinstance(a, float) for a in args[1:]):
            raise IppFault(502, "SetCsyTransformation: expects a system and 6 numbers")
        if not isinstance(args[0], Name) or args[0] not in TRANSFORMS:
            raise IppFault(509, f"SetCsyTransformation: expects one of {', '.join(TRANSFORMS)}")
        if not 0.0 <= args[4] <= 180.0:
            raise IppFault(1007, "SetCsyTransformation: theta outside 0..180")
        self.transforms[str(args[0])] = tuple(float(a) for a in args[1:])  # type: ignore

    def _get_transform(self, args, emit) -> None:
        if len(args) != 1 or not isinstance(args[0], Name) or args[0] not in TRANSFORMS:
            raise IppFault(509, f"GetCsyTransformation: expects one of {', '.join(TRANSFORMS)}")
        values = self.transforms[str(args[0])]
        emit(f"GetCsyTransformation({', '.join(number(v) for v in values)})")

    def _on_ptmeas_report(self, args, emit) -> None:
        self.pt_report = _report_keys(args, "OnPtMeasReport")

    def _on_scan_report(self, args, emit) -> None:
        self.scan_report = _report_keys(args, "OnScanReport")

    # --- daemons --------------------------------------------------------------------------------

    def start_daemon(self, daemon: Daemon) -> None:
        if self.daemons:
            raise IppFault(515, "OnMoveReportE: stop the running daemon first")
        self.daemons[daemon.tag] = daemon

    def _stop_daemon(self, args, emit) -> None:
        if len(args) != 1 or not isinstance(args[0], Name) or not args[0].startswith("E"):
            raise IppFault(509, "StopDaemon: expects the event tag of a daemon")
        daemon = self.daemons.pop(str(args[0]), None)
        if daemon is None:
            raise IppFault(513, f"StopDaemon: no daemon {args[0]}")
        _stop(daemon)

    def _stop_all(self, args, emit) -> None:
        _no_args(args, "StopAllDaemons")
        if not self.daemons:
            raise IppFault(512, "StopAllDaemons: no daemons")
        self._stop_daemons()

    def _stop_daemons(self) -> None:
        daemons, self.daemons = list(self.daemons.values()), {}
        for daemon in daemons:
            _stop(daemon)


def _stop(daemon: Daemon) -> None:
    daemon.stop.set()
    if daemon.thread is not None and daemon.thread is not threading.current_thread():
        daemon.thread.join(timeout=2)


def _no_args(args: tuple, command: str) -> None:
    if args:
        raise IppFault(502, f"{command}: takes no arguments")


def _report_keys(args: tuple, command: str) -> tuple[str, ...]:
    keys = []
    for item in args:
        if not isinstance(item, Call) or item.args or item.name not in REPORT_KEYS:
            raise IppFault(502 if not isinstance(item, Call) or item.args else 510,
                           f"{command}: expects some of {', '.join(k + '()' for k in REPORT_KEYS)}")
        if item.name in keys:
            raise IppFault(502, f"{command}: {item.name}() twice")
        keys.append(item.name)
    if not keys:
        raise IppFault(502, f"{command}: the report may not be empty")
    return tuple(keys)
