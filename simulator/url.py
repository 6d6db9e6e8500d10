"""``sim://``: the in-process simulator opened from an instrument URL.

``sim://?scenario=severe&seed=1&noise_um=0.3&design=PATH&probe_radius=1&member=gear``
``&cut=PATH&faults=alarm=1e-3,stuck=1e-4&accel=0&scan_speed=10&sample_rate=50&axis_speed=50``
(every option optional; the design defaults to the shipped example ``hypoid-6x37.toml``;
``cut`` is a design file whose machine settings cut the member instead of the design's;
the timing options are those of :class:`~toothscan.simulator.instrument.Timing`, ``accel=0``
runs without delays). The shell registers the scheme (``drivers`` never imports the simulator).
"""

from __future__ import annotations

from typing import Any

from toothscan.drivers.urls import parse_url
from toothscan.examples import DEFAULT_DESIGN, example
from toothscan.geometry.design import load_design
from toothscan.geometry.errors import BadInput
from toothscan.simulator.faults import FaultConfig
from toothscan.simulator.instrument import SimInstrument, Timing

TIMING = ("accel", "scan_speed", "sample_rate", "axis_speed")
OPTIONS = ("scenario", "seed", "noise_um", "design", "probe_radius", "member", "cut", "faults",
           *TIMING)


def open_sim(url: str) -> SimInstrument:
    """The simulator that ``sim://?key=value&...`` describes; BadInput for a bad option."""
    parsed = parse_url(url)
    unknown = sorted(set(parsed.options) - set(OPTIONS))
    if unknown:
        raise BadInput(f"instrument URL {url!r}: unknown option {unknown[0]!r} "
                       f"(known: {', '.join(OPTIONS)})")
    o = parsed.options
    seed = int(parsed.number("seed", 0, 0, 2**63 - 1))
    options: dict[str, Any] = {
        "scenario": o.get("scenario", "severe"),
        "seed": seed,
        "noise_um": parsed.number("noise_um", 0.3, 0.0, 1000.0),
        "probe_radius": parsed.number("probe_radius", 1.0, 1e-3, 100.0),
        "member": o.get("member", "gear"),
    }
    if o.get("faults"):
        options["faults"] = FaultConfig.parse(o["faults"], seed=seed)
    if any(key in o for key in TIMING):
        defaults = Timing()
        options["timing"] = Timing(**{
            key: parsed.number(key, getattr(defaults, key) or 0.0,
                               0.0 if key == "accel" else 1e-6, 1e9) for key in TIMING})
    design = load_design(o.get("design") or str(example(DEFAULT_DESIGN)))
    if o.get("cut"):
        options["cut"] = load_design(o["cut"])
    sim = SimInstrument(design, **options)
    sim.url = url
    return sim
