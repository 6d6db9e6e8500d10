"""``sim://``: the in-process simulator as an :class:`~drivers.instrument.Instrument`.

``sim://?scenario=severe&seed=1&noise_um=0.3&design=PATH&probe_radius=1&member=gear``
``&faults=alarm=1e-3,stuck=1e-4&accel=0&scan_speed=10&sample_rate=50&axis_speed=50``
(every option optional; the design defaults to the shipped example ``hypoid-6x37.toml``; the timing
options are those of :class:`simulator.instrument.Timing`, ``accel=0`` runs without delays).
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import numpy as np

from toothscan.drivers.instrument import (
    Identity,
    Instrument,
    InstrumentAlarm,
    InstrumentError,
    SampleBatch,
    Status,
)
from toothscan.drivers.urls import parse_url
from toothscan.examples import DEFAULT_DESIGN as EXAMPLE_DESIGN
from toothscan.examples import example
from toothscan.geometry.design import load_design
from toothscan.geometry.errors import BadInput
from toothscan.simulator.faults import FaultConfig
from toothscan.simulator.instrument import SimAborted, SimAlarm, SimInstrument, Timing

DEFAULT_DESIGN = str(example(EXAMPLE_DESIGN))
BATCH = 256  # samples per batch at most
BATCH_S = 0.05  # a batch is sent at the latest this long after its first sample
TIMING = ("accel", "scan_speed", "sample_rate", "axis_speed")
OPTIONS = ("scenario", "seed", "noise_um", "design", "probe_radius", "member", "faults", *TIMING)


class SimAdapter(Instrument):
    """Drives a :class:`simulator.instrument.SimInstrument` in this process."""

    def __init__(self, url: str, **options: Any) -> None:
        self.url = url
        self.options = options
        self.sim: SimInstrument | None = None
        self.design_hash = ""

    @classmethod
    def from_url(cls, url: str, **opts: object) -> SimAdapter:
        """Parse ``sim://?key=value&...`` into simulator options."""
        parsed = parse_url(url)
        unknown = sorted(set(parsed.options) - set(OPTIONS))
        if unknown:
            raise BadInput(f"instrument URL {url!r}: unknown option {unknown[0]!r} "
                           f"(known: {', '.join(OPTIONS)})")
        o = parsed.options
        options: dict[str, Any] = {
            "design": o.get("design", str(DEFAULT_DESIGN)),
            "scenario": o.get("scenario", "severe"),
            "seed": int(parsed.number("seed", 0, 0, 2**63 - 1)),
            "noise_um": parsed.number("noise_um", 0.3, 0.0, 1000.0),
            "probe_radius": parsed.number("probe_radius", 1.0, 1e-3, 100.0),
            "member": o.get("member", "gear"),
        }
        if o.get("faults"):
            options["faults"] = FaultConfig.parse(o["faults"], seed=options["seed"])
        if any(key in o for key in TIMING):
            defaults = Timing()
            options["timing"] = Timing(**{
                key: parsed.number(key, getattr(defaults, key) or 0.0, 0.0 if key == "accel"
                                   else 1e-6, 1e9) for key in TIMING})
        return cls(url, **options, **opts)

    def connect(self) -> None:
        if self.sim is not None:
            return
        design = load_design(self.options["design"])
        self.design_hash = design.hash
        self.sim = SimInstrument(design, **{k: v for k, v in self.options.items()
                                            if k != "design"})

    def _sim(self) -> SimInstrument:
        if self.sim is None:
            self.connect()
        assert self.sim is not None
        return self.sim

    def identify(self) -> Identity:
        return self._sim().identity()

    def home(self) -> None:
        try:
            self._sim().home()
        except (SimAlarm, SimAborted) as exc:
            raise _error(self.url, "home", exc) from exc

    def set_probe(self, radius: float) -> None:
        self._sim().set_probe(radius)

    def status(self) -> Status:
        return self._sim().status()

    def scan_line(self, line_id: int, probe_centres: np.ndarray,
                  normals: np.ndarray) -> Iterator[SampleBatch]:
        """Batches of at most BATCH samples or BATCH_S seconds; on an alarm or an abort the
        samples received so far are delivered first, then the error is raised."""
        seq: list[int] = []
        index: list[int] = []
        xyz: list[Any] = []
        started = 0.0
        error: InstrumentError | None = None
        try:
            for s, i, p in self._sim().scan_line(line_id, probe_centres, normals):
                if not seq:
                    started = time.monotonic()
                seq.append(s)
                index.append(i)
                xyz.append(p)
                if len(seq) >= BATCH or time.monotonic() - started >= BATCH_S:
                    yield _batch(line_id, seq, index, xyz)
                    seq, index, xyz = [], [], []
        except (SimAlarm, SimAborted) as exc:
            error = _error(self.url, "scan_line", exc)
        if seq:
            yield _batch(line_id, seq, index, xyz)
        if error is not None:
            raise error

    def probe_point(self, probe_centre: np.ndarray, normal: np.ndarray) -> np.ndarray:
        try:
            _, xyz = self._sim().probe_point(probe_centre, normal)
        except (SimAlarm, SimAborted) as exc:
            raise _error(self.url, "probe_point", exc) from exc
        return np.asarray(xyz, dtype=float)

    def abort(self) -> None:
        if self.sim is not None:
            self.sim.abort()

    def close(self) -> None:
        """The simulator keeps its state (position, sequence numbers) across reconnects."""


def _error(url: str, command: str, exc: SimAlarm | SimAborted) -> InstrumentError:
    """``SimAlarm`` as :class:`InstrumentAlarm`, ``SimAborted`` as :class:`InstrumentError`."""
    if isinstance(exc, SimAlarm):
        return InstrumentAlarm(url, command, str(exc), exc.code, exc.text)
    return InstrumentError(url, command, str(exc), "aborted")


def _batch(line_id: int, seq: list[int], index: list[int], xyz: list[Any]) -> SampleBatch:
    return SampleBatch(line_id, np.array(seq, dtype=np.int64), np.array(index, dtype=np.int32),
                       np.array(xyz, dtype=float).reshape(-1, 3))
