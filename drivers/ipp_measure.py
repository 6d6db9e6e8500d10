"""Measuring a line over I++ DME: point by point (``PtMeas``) or along the curve
(``ScanOnCurve`` at the nominals). Used by :class:`~toothscan.drivers.ipp_driver.IppInstrument`.

Probe compensation stays toothscan's: the server gets the nominal surface point
``c - r * n`` of each probe-centre target ``c`` with its normal ``n`` (``PtMeas(X, Y, Z,
IJK)``); the driver returns ball centres. With ``report=centre`` (the spec: X, Y, Z are the
centre of the tool) they are the reported X, Y, Z; with ``report=surface`` (servers that
report the contact point) the centre is X, Y, Z + ER * IJK / |IJK|. A centre further than
``max_dev`` from its target along the normal means a wrong report convention or alignment:
ProtocolError.

Point mode keeps up to ``window`` PtMeas in flight (each sent after the previous one's
acknowledge), so the server measures back to back. On a server error the rest of the window
is aborted by the server (0006); the driver waits for it, clears the error state and raises,
after handing out every point it received.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterator

import numpy as np

from toothscan.drivers.instrument import InstrumentError, ProtocolError, SampleBatch
from toothscan.drivers.ipp_codec import Call, parse_numbers, parse_report
from toothscan.drivers.ipp_driver import IppInstrument, coordinates
from toothscan.drivers.ipp_session import Transaction
from toothscan.geometry.errors import BadInput

CHUNK = 500
"""Nominal points per ScanOnCurve command (a line of about 40,000 characters)."""
CURVES_IN_FLIGHT = 2


def ptmeas(surface: np.ndarray, normal: np.ndarray) -> str:
    """``PtMeas(X(x), Y(y), Z(z), IJK(i, j, k))`` (fixed point, 1e-6 mm; |x| < 1e9)."""
    x, y, z = surface.tolist()
    i, j, k = normal.tolist()
    return (f"PtMeas(X({x:.6f}), Y({y:.6f}), Z({z:.6f}), "
            f"IJK({i:.6f}, {j:.6f}, {k:.6f}))")


def probe_one(inst: IppInstrument, centre: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """One PtMeas; the measured ball centre (3,)."""
    n = normal / np.linalg.norm(normal)
    tr = inst.session.start(ptmeas(centre - inst.radius * n, n))
    inst.session.wait(tr, inst.options.motion_timeout)
    inst.check(tr)
    return point_centre(inst, tr, centre, n)


def point_centre(inst: IppInstrument, tr: Transaction, target: np.ndarray,
                 normal: np.ndarray) -> np.ndarray:
    """The ball centre of one PtMeas report (checked against its target)."""
    v = report_numbers(inst, tr)
    xyz = v[:3]
    if inst.options.report == "surface":
        xyz = xyz + v[6] * unit(inst, v[None, 3:6], tr)[0]
    check_deviation(inst, "PtMeas", xyz[None], target[None], normal[None], tr)
    return xyz


def report_numbers(inst: IppInstrument, tr: Transaction) -> np.ndarray:
    """X, Y, Z, I, J, K (, ER) of a PtMeas report."""
    names = inst.report_names()
    fast = parse_report(tr.data[0], names) if len(tr.data) == 1 else None
    if fast is not None and len(fast) == len(names) + 2:
        return np.array(fast)
    v = inst.values(tr, "PtMeas", names)  # the slow way, with a message if it is wrong
    try:
        return np.array([x for name in names for x in Call(name, v[name]).numbers()])
    except BadInput as exc:
        raise ProtocolError(inst.url, "PtMeas", tr.last_reply, str(exc)) from None


def unit(inst: IppInstrument, ijk: np.ndarray, tr: Transaction) -> np.ndarray:
    norm = np.linalg.norm(ijk, axis=1, keepdims=True)
    if ijk.shape[1:] != (3,) or (norm < 1e-12).any():
        raise ProtocolError(inst.url, tr.name, tr.last_reply, "report with an IJK of no length")
    return ijk / norm


def check_deviation(inst: IppInstrument, command: str, xyz: np.ndarray, targets: np.ndarray,
                    normals: np.ndarray, tr: Transaction) -> None:
    """ProtocolError if a ball centre (k, 3) lies further than max_dev from its target along
    the normal."""
    limit = inst.options.max_dev or 0.5 * inst.radius
    along = ((xyz - targets) * normals).sum(axis=1)
    worst = int(np.argmax(np.abs(along)))
    if abs(along[worst]) > limit:
        raise ProtocolError(
            inst.url, command, tr.last_reply,
            f"ball centre {along[worst]:+.4f} mm from its target along the normal (more than "
            f"max_dev={limit:g} mm): is report={inst.options.report} what the server reports, "
            "and is the part alignment right?")


def retract(inst: IppInstrument, centre: np.ndarray, normal: np.ndarray) -> None:
    """GoTo ``clearance`` mm off the surface along the normal (nothing for clearance=0)."""
    if inst.options.clearance > 0:
        point = centre + inst.options.clearance * normal
        inst.command(f"GoTo({coordinates(point)})", inst.options.motion_timeout)


def batch(inst: IppInstrument, line_id: int, points: list[tuple[int, np.ndarray]]
          ) -> SampleBatch:
    index = np.array([k for k, _ in points], dtype=np.int32)
    xyz = np.array([p for _, p in points], dtype=float).reshape(-1, 3)
    return SampleBatch(line_id, inst.next_seq(len(index)), index, xyz)


def scan_points(inst: IppInstrument, line_id: int, centres: np.ndarray, normals: np.ndarray
                ) -> Iterator[SampleBatch]:
    """A line point by point, up to ``window`` PtMeas in flight."""
    surface = centres - inst.radius * normals
    window: deque[tuple[int, Transaction]] = deque()
    points: list[tuple[int, np.ndarray]] = []
    error: InstrumentError | None = None
    sent, m = 0, len(centres)
    try:
        retract(inst, centres[0], normals[0])
        while sent < m or window:
            while sent < m and len(window) < inst.options.window:
                window.append((sent, inst.session.start(ptmeas(surface[sent], normals[sent]))))
                sent += 1
            k, tr = window[0]
            if not tr.done and points:
                yield batch(inst, line_id, points)
                points = []
            inst.session.wait(tr, inst.options.motion_timeout)
            window.popleft()
            if tr.errors or inst.session.unsolicited:
                inst.check(tr, line_id, f" at target {k} of line {line_id}")
            points.append((k, point_centre(inst, tr, centres[k], normals[k])))
        retract(inst, centres[-1], normals[-1])
    except GeneratorExit:
        abandon(inst, [tr for _, tr in window])
        raise
    except InstrumentError as exc:
        error = exc
    if error is not None:
        settle(inst, [tr for _, tr in window])
    if points:
        yield batch(inst, line_id, points)
    if error is not None:
        raise error


def scan_curve(inst: IppInstrument, line_id: int, centres: np.ndarray, normals: np.ndarray
               ) -> Iterator[SampleBatch]:
    """A line with ScanOnCurve at the nominals (``AtNominals(1)``), in chunks of
    :data:`CHUNK` points; the server's data lines are handed out as they arrive."""
    surface = centres - inst.radius * normals
    width = 7 if inst.options.report == "surface" else 6
    todo = [(a, min(a + CHUNK, len(centres))) for a in range(0, len(centres), CHUNK)]
    running: deque[list] = deque()  # [first index, stop, transaction, data lines used, points]
    error: InstrumentError | None = None
    try:
        retract(inst, centres[0], normals[0])
        while todo or running:
            while todo and len(running) < CURVES_IN_FLIGHT:
                a, b = todo.pop(0)
                running.append([a, b, inst.session.start(curve(surface[a:b], normals[a:b])),
                                0, 0])
            job = running[0]
            a, b, tr = job[0], job[1], job[2]
            inst.session.wait(tr, inst.options.motion_timeout, data_from=job[3])
            while job[3] < len(tr.data):
                body = tr.data[job[3]]
                job[3] += 1
                xyz = curve_centres(inst, tr, body, width)
                first = a + job[4]
                if first + len(xyz) > b:
                    raise ProtocolError(inst.url, "ScanOnCurve", body[:120],
                                        f"more points than the {b - a} nominals sent")
                check_deviation(inst, "ScanOnCurve", xyz, centres[first:first + len(xyz)],
                                normals[first:first + len(xyz)], tr)
                job[4] += len(xyz)
                yield SampleBatch(line_id, inst.next_seq(len(xyz)),
                                  np.arange(first, first + len(xyz), dtype=np.int32), xyz)
            if tr.done:
                running.popleft()
                inst.check(tr, line_id, f" on line {line_id} after {job[4]} of {b - a} points")
                if job[4] != b - a:
                    raise ProtocolError(inst.url, "ScanOnCurve", tr.last_reply,
                                        f"{job[4]} points for {b - a} nominals: the server does "
                                        "not scan at the nominals (AtNominals(1))")
        retract(inst, centres[-1], normals[-1])
    except GeneratorExit:
        abandon(inst, [job[2] for job in running])
        raise
    except InstrumentError as exc:
        error = exc
    if error is not None:
        settle(inst, [job[2] for job in running])
        raise error


def curve(surface: np.ndarray, normals: np.ndarray) -> str:
    """ScanOnCurve of contact points (tag 1), fixed point to 1e-6 mm (|x| < 1e9)."""
    point = "{:.6f},{:.6f},{:.6f},{:.6f},{:.6f},{:.6f},1".format
    data = ",".join(point(*row) for row in np.hstack([surface, normals]).tolist())
    return f"ScanOnCurve(Closed(0), Format(X(), Y(), Z(), IJK(), tag), Data({data}))"


def curve_centres(inst: IppInstrument, tr: Transaction, body: str, width: int) -> np.ndarray:
    """Ball centres (k, 3) of one scan data line (X, Y, Z, I, J, K[, ER] per point)."""
    try:
        values = parse_numbers(body)
    except BadInput as exc:
        raise ProtocolError(inst.url, "ScanOnCurve", body[:120], str(exc)) from None
    if values.size % width:
        raise ProtocolError(inst.url, "ScanOnCurve", body[:120],
                            f"{values.size} values: not a multiple of the {width} reported "
                            "per point")
    v = values.reshape(-1, width)
    xyz = v[:, :3]
    if width == 7:
        xyz = xyz + v[:, 6:7] * unit(inst, v[:, 3:6], tr)
    return xyz


def settle(inst: IppInstrument, running: list[Transaction]) -> None:
    """After an error: let the commands still in flight end (the server aborts them) and
    leave the error state. Nothing to do when the session is gone."""
    session = inst.session
    if session is None or not session.alive:
        return
    try:
        for tr in running:
            session.wait(tr, inst.options.motion_timeout)
        if any(e.severity >= 2 for tr in running for e in tr.errors):
            inst.clear_errors()
    except InstrumentError:
        pass  # the session broke meanwhile: the next call reconnects


def abandon(inst: IppInstrument, running: list[Transaction]) -> None:
    """The caller stopped reading mid-line: abort what is in flight and clear."""
    session = inst.session
    if session is None or not session.alive or not any(not tr.done for tr in running):
        return
    try:
        if inst._abort_tr is None:
            inst.abort()
        for tr in running:
            session.wait(tr, inst.options.motion_timeout)
        inst.clear_errors()
    except InstrumentError:
        pass
