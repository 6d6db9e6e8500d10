"""The motion commands of the simulated CMM (I++ DME): Get, GoTo, PtMeas, OnMoveReportE and
ScanOnCurve with its hint and density, on the simulator's machine-level calls
(``move_axes``, ``probe_sample``, ``scan_samples``, see :mod:`toothscan.simulator.instrument`).

PtMeas(X, Y, Z, IJK) takes the nominal surface point and its normal; the ball starts
before the point + radius along the normal and the server reports the ball centre
(``report='centre'``, the spec's reading: X, Y, Z are the centre of the tool) or the surface
point centre - radius * IJK (``report='surface'``), with IJK the approach normal. ScanOnCurve
measures the nominals themselves with ``AtNominals(1)``, else points at most ``Dis`` apart
along the curve; its data lines hold up to :data:`POINTS_PER_LINE` points.

Simulator alarms become I++ errors (:data:`ALARM_ERRORS`): 100 not homed -> 0507, 101
overtravel -> 2500, 102 collision -> 2504, 103 no contact -> 1006 surface not found, 104
stuck probe -> 2502; an abort -> 0006.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from toothscan.drivers.ipp_codec import Call, Name, number
from toothscan.geometry.errors import BadInput
from toothscan.simulator.instrument import SimAborted, SimAlarm
from toothscan.simulator.ipp_dme import GET_KEYS, Daemon, IppFault, SimDme

ALARM_ERRORS = {100: 507, 101: 2500, 102: 2504, 103: 1006, 104: 2502}
POINTS_PER_LINE = 32
FLUSH_S = 0.02
MIN_INTERVAL_S = 0.1  # OnMoveReportE: at most 10 reports per second


def sim_call(dme: SimDme, command: str, fn):
    """Run a machine-level call, its alarms as IppFault."""
    try:
        return fn()
    except SimAlarm as exc:
        raise IppFault(ALARM_ERRORS.get(exc.code, 511), f"{command}: {exc.text}") from None
    except SimAborted:
        raise IppFault(6, f"{command}: aborted") from None
    except BadInput as exc:
        raise IppFault(509, f"{command}: {exc}") from None


def axes(args: tuple, command: str, allowed: dict[str, int]) -> dict[str, list[float]]:
    """Arguments like X(1), IJK(0,0,1): name -> numbers, each name once."""
    out: dict[str, list[float]] = {}
    for item in args:
        if not isinstance(item, Call) or item.name not in allowed:
            raise IppFault(502, f"{command}: unexpected argument")
        if item.name in out:
            raise IppFault(502, f"{command}: {item.name} twice")
        if len(item.args) != allowed[item.name] or not all(isinstance(a, float)
                                                            for a in item.args):
            raise IppFault(509, f"{command}: {item.name} needs {allowed[item.name]} number(s)")
        out[item.name] = list(item.args)  # type: ignore[arg-type]
    if not out:
        raise IppFault(502, f"{command}: expects arguments")
    return out


def measuring_radius(dme: SimDme, command: str) -> float:
    tool = dme.tool()
    if tool.radius is None:
        raise IppFault(1503, f"{command}: {tool.name} cannot measure")
    return tool.radius


def _get(dme: SimDme, args, emit) -> None:
    keys = []
    for item in args:
        if not isinstance(item, Call) or item.args or item.name not in GET_KEYS:
            if isinstance(item, Call) and item.name == "R":
                raise IppFault(509, f"Get: {dme.machine_class} has no rotary table")
            raise IppFault(502, f"Get: expects some of {', '.join(k + '()' for k in GET_KEYS)}")
        if item.name in keys:
            raise IppFault(502, f"Get: {item.name}() twice")
        keys.append(item.name)
    if not keys:
        raise IppFault(502, "Get: expects X(), Y(), Z() ...")
    dme.tool()
    p = dme.position()
    values = {"X": p[0], "Y": p[1], "Z": p[2]}
    emit(", ".join(f"{k}({number(values.get(k, 0.0))})" for k in keys))


def _home(dme: SimDme, args, emit) -> None:
    if args:
        raise IppFault(502, "Home: takes no arguments")
    sim_call(dme, "Home", dme.inst.home_axes)


def _goto(dme: SimDme, args, emit) -> None:
    given = axes(args, "GoTo", {"X": 1, "Y": 1, "Z": 1})
    dme.tool()
    target = dme.position()
    for i, key in enumerate("XYZ"):
        if key in given:
            target[i] = given[key][0]
    sim_call(dme, "GoTo", lambda: dme.inst.move_axes(dme.to_gear(target)))


def _ptmeas(dme: SimDme, args, emit) -> None:
    given = axes(args, "PtMeas", {"X": 1, "Y": 1, "Z": 1, "IJK": 3})
    if set(given) == {"IJK"}:
        raise IppFault(502, "PtMeas: IJK without a coordinate")
    radius = measuring_radius(dme, "PtMeas")
    current = dme.position()
    nominal = current.copy()
    for i, key in enumerate("XYZ"):
        if key in given:
            nominal[i] = given[key][0]
    ijk = np.array(given["IJK"]) if "IJK" in given else current - nominal
    if np.linalg.norm(ijk) < 1e-12:
        raise IppFault(1010, "PtMeas: the approach vector has no length")
    normal = dme.dir_to_gear(ijk / np.linalg.norm(ijk))
    target = dme.to_gear(nominal) + radius * normal
    _, centre = sim_call(dme, "PtMeas", lambda: dme.inst.probe_sample(target, normal))
    emit(", ".join(report_items(dme, dme.pt_report, centre[None], normal[None], radius)[0]))


def report_items(dme: SimDme, keys: tuple[str, ...], centres: np.ndarray, normals: np.ndarray,
                 radius: float) -> list[list[str]]:
    """``X(..)``, ``IJK(..)``, ... per point, in the csy, as the report format asks."""
    c, n = dme.from_gear(centres), dme.dir_from_gear(normals)
    if dme.report == "surface":
        c = c - radius * n
    rows = []
    for p, v in zip(c, n, strict=True):
        values = {"X": [p[0]], "Y": [p[1]], "Z": [p[2]], "IJK": list(v), "ER": [radius],
                  "Q": [0.0], "Tool.A": [0.0], "Tool.B": [0.0], "Tool.C": [0.0]}
        rows.append([f"{k}({', '.join(number(x) for x in values[k])})" for k in keys])
    return rows


def scan_values(dme: SimDme, centres: np.ndarray, normals: np.ndarray, radius: float
                ) -> np.ndarray:
    """The numbers of a scan report (one row per point) in the OnScanReport order."""
    c, n = dme.from_gear(centres), dme.dir_from_gear(normals)
    if dme.report == "surface":
        c = c - radius * n
    k = len(c)
    columns = {"X": c[:, :1], "Y": c[:, 1:2], "Z": c[:, 2:], "IJK": n,
               "ER": np.full((k, 1), radius)}
    return np.hstack([columns.get(key, np.zeros((k, 1))) for key in dme.scan_report])


def new_daemon(dme: SimDme, tag: str, args: tuple) -> Daemon:
    """The daemon an ``OnMoveReportE(Time(s), Dis(d), X(), ...)`` asks for (not started)."""
    interval = distance = None
    keys: list[str] = []
    for item in args:
        if isinstance(item, Call) and item.name in ("Time", "Dis"):
            if len(item.args) != 1 or not isinstance(item.args[0], float):
                raise IppFault(509, f"OnMoveReportE: {item.name} needs a number")
            value = item.args[0]
            if item.name == "Time" and value < MIN_INTERVAL_S:
                raise IppFault(510, "OnMoveReportE: Time must be at least 0.1 s")
            if item.name == "Dis" and value <= 0:
                raise IppFault(510, "OnMoveReportE: Dis must be positive")
            interval, distance = ((value, distance) if item.name == "Time"
                                  else (interval, value))
        elif isinstance(item, Call) and not item.args and item.name in GET_KEYS \
                and item.name not in keys:
            keys.append(item.name)
        else:
            raise IppFault(502, "OnMoveReportE: expects Time(s), Dis(d) and X(), Y(), Z() ...")
    if not keys:
        raise IppFault(502, "OnMoveReportE: nothing to report")
    return Daemon(tag, interval, distance, tuple(keys), threading.Event())


def run_daemon(dme: SimDme, daemon: Daemon, emit) -> None:
    """Report the position while the daemon lives (started by the server)."""
    last = dme.position()
    last_time = time.monotonic()
    while not daemon.stop.wait(MIN_INTERVAL_S):
        p = dme.position()
        now = time.monotonic()
        due = daemon.interval is not None and now - last_time >= daemon.interval
        moved = daemon.distance is not None and np.linalg.norm(p - last) > daemon.distance
        if due or moved:
            values = {"X": p[0], "Y": p[1], "Z": p[2]}
            emit(", ".join(f"{k}({number(values.get(k, 0.0))})" for k in daemon.keys))
            last, last_time = p, now


def _scan_hint(dme: SimDme, args, emit) -> None:
    if len(args) != 2 or not all(isinstance(a, float) for a in args):
        raise IppFault(502, "ScanOnCurveHint: expects (Deviation, MinRadiusOfCurvature)")
    if args[1] <= 0:
        raise IppFault(509, "ScanOnCurveHint: MinRadiusOfCurvature must be greater than zero")


def _scan_density(dme: SimDme, args, emit) -> None:
    given = axes(args, "ScanOnCurveDensity", {"Dis": 1, "Angle": 1, "AtNominals": 1})
    if "AtNominals" in given and given["AtNominals"][0] not in (0.0, 1.0):
        raise IppFault(509, "ScanOnCurveDensity: AtNominals is 0 or 1")
    if "Dis" in given and given["Dis"][0] <= 0:
        raise IppFault(509, "ScanOnCurveDensity: Dis must be positive")
    dme.density.update({k: v[0] for k, v in given.items()})


def _scan_on_curve(dme: SimDme, args, emit) -> None:
    points, normals = curve_data(args)
    radius = measuring_radius(dme, "ScanOnCurve")
    if not dme.density["AtNominals"]:
        points, normals = densify(points, normals, dme.density["Dis"])
    normals_g = dme.dir_to_gear(normals)
    centres = dme.to_gear(points) + radius * normals_g
    dme.lines += 1
    line_id = dme.lines
    rows: list[tuple[int, np.ndarray]] = []
    started = 0.0

    def flush() -> None:
        index = [j for j, _ in rows]
        values = scan_values(dme, np.array([c for _, c in rows]), normals_g[index], radius)
        emit(",".join(number(v) for v in values.ravel()))
        rows.clear()

    def stream() -> None:
        nonlocal started
        for _, j, xyz in dme.inst.scan_samples(line_id, centres, normals_g):
            if not rows:
                started = time.monotonic()
            rows.append((j, xyz))
            if len(rows) >= POINTS_PER_LINE or time.monotonic() - started >= FLUSH_S:
                flush()

    try:
        sim_call(dme, "ScanOnCurve", stream)
    finally:
        if rows:
            flush()


def curve_data(args: tuple) -> tuple[np.ndarray, np.ndarray]:
    """Nominal points and unit normals (n, 3) of the contact points (tag +1) of a
    ScanOnCurve(Closed(b), Format(X(),Y(),Z(),IJK(),tag[,pi,pj,pk[,si,sj,sk]]), Data(...))."""
    if (len(args) != 3 or not all(isinstance(a, Call) for a in args)
            or [a.name for a in args] != ["Closed", "Format", "Data"]):
        raise IppFault(502, "ScanOnCurve: expects Closed(), Format(...), Data(...)")
    closed, fmt, data = args
    if closed.args not in ((0.0,), (1.0,)):
        raise IppFault(509, "ScanOnCurve: Closed is 0 or 1")
    head = [a.name if isinstance(a, Call) and not a.args else None for a in fmt.args[:4]]
    extra = [str(a) for a in fmt.args[4:] if isinstance(a, Name)]
    if (head != ["X", "Y", "Z", "IJK"] or len(extra) != len(fmt.args) - 4
            or extra[:1] != ["tag"] or len(extra) not in (1, 4, 7)):
        raise IppFault(502, "ScanOnCurve: Format(X(),Y(),Z(),IJK(),tag[,pi,pj,pk[,si,sj,sk]])")
    width = 3 + len(extra) + 3
    values = data.args
    if not values or len(values) % width or not all(isinstance(v, float) for v in values):
        raise IppFault(502, f"ScanOnCurve: Data needs {width} numbers per point")
    rows = np.array(values, dtype=float).reshape(-1, width)
    if not np.isin(rows[:, 6], (1.0, -1.0)).all():
        raise IppFault(509, "ScanOnCurve: each tag is +1 or -1")
    rows = rows[rows[:, 6] == 1.0]
    norm = np.linalg.norm(rows[:, 3:6], axis=1, keepdims=True)
    if not len(rows) or (norm < 1e-12).any():
        raise IppFault(1010 if len(rows) else 502,
                       "ScanOnCurve: every contact point needs a surface vector")
    return rows[:, :3], rows[:, 3:6] / norm


def densify(points: np.ndarray, normals: np.ndarray, dis: float
            ) -> tuple[np.ndarray, np.ndarray]:
    """Points at most ``dis`` apart along the polyline (normals interpolated)."""
    out_p, out_n = [points[:1]], [normals[:1]]
    for a in range(len(points) - 1):
        k = max(1, int(np.ceil(np.linalg.norm(points[a + 1] - points[a]) / dis)))
        t = (np.arange(1, k + 1) / k)[:, None]
        out_p.append(points[a] + t * (points[a + 1] - points[a]))
        n = normals[a] + t * (normals[a + 1] - normals[a])
        out_n.append(n / np.linalg.norm(n, axis=1, keepdims=True))
    return np.vstack(out_p), np.vstack(out_n)


MOTION = {"Home": _home, "Get": _get, "GoTo": _goto, "PtMeas": _ptmeas,
          "ScanOnCurveHint": _scan_hint, "ScanOnCurveDensity": _scan_density,
          "ScanOnCurve": _scan_on_curve}
