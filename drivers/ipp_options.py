"""The options of an ``ipp://HOST:PORT?...`` instrument URL (docs/ipp-dme.md, URL options)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from toothscan.drivers.ipp_align import PartFrame, load_alignment, parse_triple
from toothscan.geometry.errors import BadInput

DEFAULT_PORT = 1294
MODES = ("point", "scan")
REPORTS = ("centre", "surface")
OPTIONS = ("tool", "mode", "report", "radius", "probe_speed", "move_speed", "scan_speed",
           "timeout", "motion_timeout", "retries", "window", "clearance", "max_dev", "log",
           "origin", "axis", "xdir", "align")


@dataclass(frozen=True)
class IppOptions:
    """What a user chooses for one CMM. Lengths mm, speeds mm/s, times s.

    tool: the tool to measure with (None: the active tool); mode: 'point' (PtMeas) or
    'scan' (ScanOnCurve at the nominals); report: what X(), Y(), Z() of a report are, the
    ball 'centre' (the spec's reading) or the 'surface' point (then the driver adds ER() along
    IJK()); radius: the calibrated ball radius where the server cannot tell it (I++ DME 1.4);
    timeout: per acknowledge and quick command; motion_timeout: the longest silence during a
    motion (a probed point, a scan, homing); window: PtMeas commands in flight at most;
    clearance: retract along the normal before and after each line (0: none); max_dev: the
    largest distance of a measured ball centre from its target along the normal (None: half
    the ball radius); log: the wire log file; frame: the gear frame on the machine.
    """

    tool: str | None = None
    mode: str = "point"
    report: str = "centre"
    radius: float | None = None
    probe_speed: float | None = None
    move_speed: float | None = None
    scan_speed: float | None = None
    timeout: float = 5.0
    motion_timeout: float = 60.0
    retries: int = 3
    window: int = 4
    clearance: float = 5.0
    max_dev: float | None = None
    log: str | None = None
    frame: PartFrame = field(default_factory=PartFrame.identity)


def parse_options(url: str) -> tuple[str, int, IppOptions]:
    """(host, port, options) of an ``ipp://`` URL; BadInput naming the option at fault."""
    from toothscan.drivers.urls import parse_url

    u = parse_url(url)
    unknown = sorted(set(u.options) - set(OPTIONS))
    if unknown:
        raise BadInput(f"instrument URL {url!r}: unknown option {unknown[0]!r} "
                       f"(known: {', '.join(OPTIONS)})")
    if not u.target.rstrip("/"):
        raise BadInput(f"instrument URL {url!r} has no host (expected ipp://HOST:PORT)")
    host, port = dataclasses.replace(u, target=u.target.rstrip("/")).host_port(DEFAULT_PORT)
    o = u.options
    for key, allowed in (("mode", MODES), ("report", REPORTS)):
        if key in o and o[key] not in allowed:
            raise BadInput(f"instrument URL {url!r}: {key}={o[key]!r} is not one of "
                           f"{', '.join(allowed)}")
    if "tool" in o and (not o["tool"] or '"' in o["tool"] or not o["tool"].isprintable()):
        raise BadInput(f"instrument URL {url!r}: tool={o['tool']!r} is not a tool name")

    def opt(key: str, lo: float, hi: float) -> float | None:
        return u.number(key, 0.0, lo, hi) if key in o else None

    options = IppOptions(
        tool=o.get("tool"), mode=o.get("mode", "point"), report=o.get("report", "centre"),
        radius=opt("radius", 1e-3, 100.0), probe_speed=opt("probe_speed", 1e-3, 1e4),
        move_speed=opt("move_speed", 1e-3, 1e5), scan_speed=opt("scan_speed", 1e-3, 1e4),
        timeout=u.number("timeout", 5.0, 0.01, 600.0),
        motion_timeout=u.number("motion_timeout", 60.0, 0.01, 3600.0),
        retries=int(u.number("retries", 3, 0, 20)), window=int(u.number("window", 4, 1, 64)),
        clearance=u.number("clearance", 5.0, 0.0, 500.0), max_dev=opt("max_dev", 1e-4, 100.0),
        log=o.get("log") or None, frame=_frame(url, o),
    )
    return host, port, options


def _frame(url: str, o: dict[str, str]) -> PartFrame:
    axes = [key for key in ("origin", "axis", "xdir") if key in o]
    if "align" in o:
        if axes:
            raise BadInput(f"instrument URL {url!r}: give align=FILE or origin/axis/xdir, "
                           "not both")
        return load_alignment(o["align"])
    if not axes:
        return PartFrame.identity()
    if "origin" not in o or "axis" not in o:
        raise BadInput(f"instrument URL {url!r}: part alignment needs origin=X,Y,Z and "
                       "axis=I,J,K (xdir=I,J,K optional)")
    where = f"instrument URL {url!r}"
    return PartFrame.from_axes(parse_triple(o["origin"], f"{where}: origin"),
                               parse_triple(o["axis"], f"{where}: axis"),
                               parse_triple(o["xdir"], f"{where}: xdir") if "xdir" in o
                               else None, where=where)
