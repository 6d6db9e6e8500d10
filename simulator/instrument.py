"""The simulated gear measuring instrument: an :class:`~toothscan.drivers.instrument.Instrument`
in this process (``sim://``), and the machine behind the protocol servers.

:class:`SimInstrument` implements the instrument interface (batches of validated samples,
alarms as :class:`~toothscan.drivers.instrument.InstrumentAlarm`) on top of its machine-level
calls :meth:`SimInstrument.scan_samples` and :meth:`SimInstrument.probe_sample`, which the
serial, Modbus and I++ DME servers use sample by sample (and :meth:`SimInstrument.move_axes`,
a move without probing, for the I++ ``GoTo``). It holds one member (default the
gear) with both flanks of all teeth, each the nominal flank displaced by the scenario's
deviation (:mod:`simulator.scenarios`), and a ball probe (:mod:`simulator.probe`).
Coordinates are mm in the member frame (z along the axis); tooth k is tooth 0 rotated by
2πk/teeth about z.

Targets. A probe-centre target c0 with approach normal a is assigned to the tooth and flank side
whose nominal surface is nearest to it: the tooth from the angle about z of the aimed surface
point c0 − r·a against the tooth-0 flank at the same axial-plane position (L = z, R = radius),
the side by the smaller estimated normal distance to the two nominal flanks of that tooth. The
ball starts :data:`PRETRAVEL` mm before the target (at c0 + PRETRAVEL·a), moves along −a, and
stops at contact.

Alarms (:class:`SimAlarm`, motion stops, the status shows the code until the next command):

- 100 not homed: a scan or probe before :meth:`SimInstrument.home`.
- 101 overtravel: a target outside the axis travel (checked for the whole line before motion);
  also injected by the ``alarm`` fault.
- 102 probe collision: the ball would touch the flank before reaching its start position
  (contact more than PRETRAVEL mm before the target); also injected by the ``alarm`` fault.
- 103 no contact: no flank within SEARCH mm beyond the target, or the contact falls outside the
  flank (normalized coordinates beyond ±FLANK_LIMIT), or the target is near no flank.
- 104 stuck probe: the ``stuck`` fault; the probe stops advancing and reports the same point
  for the next STUCK_REPEATS samples (indices j .. j+2), then the watchdog raises the alarm.

Axis travel: the box |x|, |y| <= R_max + TRAVEL_MARGIN, z_min − TRAVEL_MARGIN <= z <=
z_max + TRAVEL_MARGIN around the member's flanks (R_max, z range from both flanks of tooth 0).
Home is (0, 0, z_max + TRAVEL_MARGIN).

Faults: ``alarm``, ``miss`` and ``stuck`` are drawn once per sample, in that order (each from
its own seeded stream, :mod:`simulator.faults`); an injected alarm is 101 or 102 (chosen from
the alarm stream), an injected miss is 103. Transport faults are left to the servers.

Timing (:class:`Timing`): the move to the first target of a line (and to a single point, and
home) takes distance / axis_speed; each further sample takes max(step / scan_speed,
1 / sample_rate), step the distance between consecutive targets; real sleeps are these divided
by ``accel`` (none when accel is None or 0), each at most :data:`MAX_WAIT_S`, kept against the
monotonic clock from the start of the line (no drift), and :meth:`SimInstrument.abort`
interrupts them.

Seeding: ``seed`` selects the part (form error, wear band, pits) and the noise. The noise of a
line comes from ``numpy.random.default_rng([seed, 1, zigzag(line_id), attempt])`` where attempt
counts the scans of that line id on this instrument (1, 2, ...), and of a single point from
``default_rng([seed, 2, n])``, n counting probe_point calls. So a re-scan gives new noise, and
the same sequence of calls gives the same samples bit for bit.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections import Counter, deque
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from toothscan.drivers.instrument import (
    Identity,
    Instrument,
    InstrumentAlarm,
    InstrumentError,
    SampleBatch,
    Status,
)
from toothscan.geometry.design import Design
from toothscan.geometry.errors import BadInput
from toothscan.simulator.faults import FaultConfig
from toothscan.simulator.probe import Contact, touch
from toothscan.simulator.scenarios import SIDES, Scenario, get_scenario
from toothscan.simulator.truth import GroundTruth, TrueFlank, rotation_z
from toothscan.simulator.wear import FormError

ALARM_NOT_HOMED = 100
ALARM_OVERTRAVEL = 101
ALARM_COLLISION = 102
ALARM_NO_CONTACT = 103
ALARM_STUCK = 104

PRETRAVEL = 2.0
"""mm: the ball starts this far before the target along the approach normal."""
SEARCH = 2.0
"""mm: the ball searches this far beyond the target before alarm 103."""
FLANK_LIMIT = 1.25
"""Largest |face|, |profile| of a contact on the flank, normalized units."""
LOOKUP_SPAN = 1.3
"""Half-width of the tooth-0 flank tables in normalized coordinates."""
TRAVEL_MARGIN = 20.0
"""mm: axis travel beyond the member's flanks."""
STUCK_REPEATS = 3
"""Samples a stuck probe repeats before the watchdog raises alarm 104."""
MAX_WAIT_S = 2.0
"""Longest single real sleep, s."""
RECORD_LIMIT = 1_000_000
"""Samples kept in :attr:`SimInstrument.record` (the oldest are dropped beyond this)."""
BATCH = 256
"""Samples per :meth:`SimInstrument.scan_line` batch at most."""
BATCH_S = 0.05
"""s: a batch is delivered at the latest this long after its first sample."""
MODEL = "toothscan-sim"
FIRMWARE = "0.1.0"
PROTOCOL_VERSION = "1"


class SimAlarm(Exception):
    """An instrument alarm; motion has stopped. ``code`` as in the module table."""

    def __init__(self, code: int, text: str) -> None:
        self.code = code
        self.text = text
        super().__init__(f"alarm {code}: {text}")


class SimAborted(Exception):
    """The scan or move was stopped by :meth:`SimInstrument.abort`."""


@dataclass(frozen=True)
class Timing:
    """Axis speed and scan speed mm/s, sample rate Hz; ``accel`` 1 = real time, larger =
    faster, None or 0 = no delays."""

    axis_speed: float = 50.0
    scan_speed: float = 10.0
    sample_rate: float = 50.0
    accel: float | None = 1.0

    def __post_init__(self) -> None:
        for name in ("axis_speed", "scan_speed", "sample_rate"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and np.isfinite(value) and value > 0):
                raise BadInput(f"timing {name} = {value!r}: expected a number > 0")
        if self.accel is not None and not (np.isfinite(self.accel) and self.accel >= 0):
            raise BadInput(f"timing accel = {self.accel!r}: expected a number >= 0 or None")

    def real(self, seconds: float) -> float:
        """Real sleep, s, for ``seconds`` of machine time."""
        if not self.accel:
            return 0.0
        return min(seconds / self.accel, MAX_WAIT_S)


def _zigzag(n: int) -> int:
    return 2 * n if n >= 0 else -2 * n - 1


class SimInstrument(Instrument):
    """A simulated gear measuring instrument with a worn member and a ball probe.

    ``design`` is a geometry Design; ``flanks`` (optional) gives the two tooth-0 nominal flanks
    {'concave': ..., 'convex': ...} directly (any objects with the NominalFlank interface) and
    then ``design`` is not used. ``noise_um`` is σ per coordinate, µm; ``probe_radius`` mm.

    ``cut`` (optional) is the design whose machine settings cut the member: its true flanks
    are then the flanks those settings generate through the machine chain (not the design's
    with the scenario's form error), with the scenario's wear, pits and noise on top, while
    the identity (design hash) and every plan keep referring to ``design``. The cut design must
    have the same blank data for the member.

    ``record`` holds every sample emitted, ``(seq, line_id, index, xyz)`` (line_id -1 for
    probe_point; the last :data:`RECORD_LIMIT`); ``truth`` is the :class:`GroundTruth`.
    """

    def __init__(
        self,
        design: Design | None,
        scenario: str | Scenario = "severe",
        seed: int = 0,
        noise_um: float = 0.3,
        probe_radius: float = 1.0,
        member: str = "gear",
        faults: FaultConfig | None = None,
        timing: Timing | None = None,
        *,
        flanks: Mapping[str, Any] | None = None,
        cut: Design | None = None,
    ) -> None:
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise BadInput(f"seed {seed!r}: expected an integer >= 0")
        if not (np.isfinite(noise_um) and noise_um >= 0):
            raise BadInput(f"noise {noise_um!r} µm: expected a number >= 0")
        if flanks is None:
            from toothscan.geometry.flank import nominal_flank

            flanks = {side: nominal_flank(design, member=member, side=side) for side in SIDES}
        self.design = design
        self.member = member
        self.scenario = get_scenario(scenario)
        self.seed = seed
        self.sigma = noise_um * 1e-3
        self.faults = faults or FaultConfig()
        self.timing = timing or Timing()
        self.teeth = int(flanks["concave"].teeth)
        self.cut = cut
        if cut is None:
            self.true = {s: TrueFlank(flanks[s], self.scenario.deviation(seed, s)) for s in SIDES}
            self.truth = GroundTruth(self.true, self.teeth)
        else:
            self.true = _cut_flanks(design, cut, member, self.scenario, seed)
            self.truth = GroundTruth(self.true, self.teeth, design=dict(flanks))
        self.record: deque[tuple[int, int, int, np.ndarray]] = deque(maxlen=RECORD_LIMIT)
        self._radius = 0.0
        self.set_probe(probe_radius)
        self._build_lookup()
        self._seq = 0
        self._attempts: Counter[int] = Counter()
        self._points = 0
        self._abort = threading.Event()
        self._state = "idle"
        self._homed = False
        self._alarm = (0, "")
        self._position = np.array(self._home)
        self.url = "sim://"

    # -- geometry helpers ------------------------------------------------------------------
    def _build_lookup(self) -> None:
        """Tooth-0 flank tables over the axial plane (tooth and side assignment, warm starts)
        and the axis travel box."""
        g = np.linspace(-LOOKUP_SPAN, LOOKUP_SPAN, 53)
        f, p = (x.ravel() for x in np.meshgrid(g, g, indexing="ij"))
        self._lookup: dict[str, tuple[cKDTree, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = {}
        inner = []
        for side in SIDES:
            P, N = self.true[side].nominal.evaluate(f, p)
            keep = np.isfinite(P).all(axis=1)
            P, N = P[keep], N[keep]
            angle = np.arctan2(P[:, 1], P[:, 0])
            # circumferential component of the normal: normal distance per mm of arc
            n_phi = -np.sin(angle) * N[:, 0] + np.cos(angle) * N[:, 1]
            tree = cKDTree(np.c_[P[:, 2], np.hypot(P[:, 0], P[:, 1])])
            self._lookup[side] = (tree, angle, n_phi, f[keep], p[keep])
            inner.append(P[(np.abs(f[keep]) <= 1.0) & (np.abs(p[keep]) <= 1.0)])
        allp = np.concatenate(inner)
        r_max = np.hypot(allp[:, 0], allp[:, 1]).max() + TRAVEL_MARGIN
        lo = np.array([-r_max, -r_max, allp[:, 2].min() - TRAVEL_MARGIN])
        hi = np.array([r_max, r_max, allp[:, 2].max() + TRAVEL_MARGIN])
        self.travel = (lo, hi)
        self._home = (0.0, 0.0, float(hi[2]))

    def _contacts(self, c0: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free ball centres (m, 3) and per-target alarm code (0 = contact).

        The surface point the target aims at, s0 = c0 − r·a, is looked up in each side's
        axial-plane table: the tooth from its angle against the tooth-0 flank at the same
        (L, R), its normal distance estimated as R·Δangle·n_phi; the side with the smaller
        estimate wins, and the table entry warm-starts the contact solve.
        """
        m = len(c0)
        pitch = 2.0 * np.pi / self.teeth
        s0 = c0 - self._radius * a
        L, R, phi = s0[:, 2], np.hypot(s0[:, 0], s0[:, 1]), np.arctan2(s0[:, 1], s0[:, 0])
        est = np.empty((len(SIDES), m))
        guess = []
        for i, side in enumerate(SIDES):
            tree, angle, n_phi, gf, gp = self._lookup[side]
            j = tree.query(np.c_[L, R])[1]
            turns = np.round((phi - angle[j]) / pitch)
            est[i] = R * (phi - angle[j] - turns * pitch) * n_phi[j]
            guess.append((turns % self.teeth, gf[j], gp[j]))
        choice = np.argmin(np.abs(est), axis=0)
        centres = np.full((m, 3), np.nan)
        code = np.full(m, ALARM_NO_CONTACT)
        for i, side in enumerate(SIDES):
            sel = choice == i
            if not sel.any():
                continue
            k, f, p = (x[sel] for x in guess[i])
            turn = rotation_z(-k * pitch)
            c_k = np.einsum("mij,mj->mi", turn, c0[sel])
            a_k = np.einsum("mij,mj->mi", turn, a[sel])
            d = self.true[side].deviation.evaluate(f, p)[0]
            con: Contact = touch(self.true[side], c_k, a_k, self._radius,
                                 start=(f, p, est[i, sel] - d))
            good = (con.ok & (np.abs(con.face) <= FLANK_LIMIT)
                    & (np.abs(con.profile) <= FLANK_LIMIT) & (con.travel <= SEARCH))
            sel_code = np.where(good, 0, ALARM_NO_CONTACT)
            code[sel] = np.where(good & (con.travel < -PRETRAVEL), ALARM_COLLISION, sel_code)
            centres[sel] = np.einsum("mji,mj->mi", turn, con.centre)
        return centres, code

    # -- the Instrument interface ----------------------------------------------------------
    def connect(self) -> None:
        """Nothing to connect in process."""

    def close(self) -> None:
        """The simulator keeps its state (position, sequence numbers) across reconnects."""

    def identify(self) -> Identity:
        return Identity(model=MODEL, firmware=FIRMWARE, protocol_version=PROTOCOL_VERSION,
                        serial_number=f"SIM-{self.seed:06d}", probe_radius=self._radius,
                        design_hash=getattr(self.design, "hash", ""))

    def scan_line(self, line_id: int, probe_centres: np.ndarray,
                  normals: np.ndarray) -> Iterator[SampleBatch]:
        """Batches of at most :data:`BATCH` samples or :data:`BATCH_S` seconds; on an alarm or
        an abort the samples received so far are delivered first, then the error is raised."""
        batch: list[tuple[int, int, np.ndarray]] = []
        started = 0.0
        error: InstrumentError | None = None
        try:
            for sample in self.scan_samples(line_id, probe_centres, normals):
                if not batch:
                    started = time.monotonic()
                batch.append(sample)
                if len(batch) >= BATCH or time.monotonic() - started >= BATCH_S:
                    yield _batch(line_id, batch)
                    batch = []
        except (SimAlarm, SimAborted) as exc:
            error = self._error("scan_line", exc)
        if batch:
            yield _batch(line_id, batch)
        if error is not None:
            raise error

    def probe_point(self, probe_centre: np.ndarray, normal: np.ndarray) -> np.ndarray:
        try:
            _, xyz = self.probe_sample(probe_centre, normal)
        except (SimAlarm, SimAborted) as exc:
            raise self._error("probe_point", exc) from exc
        return np.asarray(xyz, dtype=float)

    def _error(self, command: str, exc: SimAlarm | SimAborted) -> InstrumentError:
        """``SimAlarm`` as :class:`InstrumentAlarm`, ``SimAborted`` as InstrumentError."""
        if isinstance(exc, SimAlarm):
            return InstrumentAlarm(self.url, command, str(exc), exc.code, exc.text)
        return InstrumentError(self.url, command, str(exc), "aborted")

    # -- machine-level commands (the protocol servers use these) ---------------------------

    def status(self) -> Status:
        code, text = self._alarm
        return Status(state=self._state, homed=self._homed, probe_radius=self._radius,
                      alarm_code=code, alarm_text=text,
                      position=tuple(float(x) for x in self._position))  # type: ignore[arg-type]

    def set_probe(self, radius: float) -> None:
        """Set the ball radius, mm (0 < r <= 10)."""
        if isinstance(radius, bool) or not (isinstance(radius, int | float)
                                            and np.isfinite(radius) and 0 < radius <= 10):
            raise BadInput(f"probe radius {radius!r} mm: expected a number in (0, 10]")
        self._radius = float(radius)

    def abort(self) -> None:
        """Stop motion now (thread-safe); the running scan or move raises SimAborted."""
        self._abort.set()

    def home(self) -> None:
        """Move to home and reference the axes; clears an alarm. As an Instrument call
        (``sim://``) an alarm or abort raises :class:`InstrumentError`."""
        try:
            self.home_axes()
        except (SimAlarm, SimAborted) as exc:
            raise self._error("home", exc) from exc

    def home_axes(self) -> None:
        """:meth:`home` at machine level: raises SimAborted if aborted."""
        self._begin("moving")
        try:
            self._wait(np.linalg.norm(self._position - self._home) / self.timing.axis_speed)
            self._position = np.array(self._home)
            self._homed = True
        finally:
            self._end()

    def move_axes(self, position: np.ndarray) -> None:
        """Move the ball centre to ``position`` (3,) mm without probing (a CMM's GoTo):
        distance / axis_speed. Raises SimAlarm 100 (not homed), 101 (outside the travel)
        before moving, SimAborted."""
        target = np.asarray(position, dtype=float).reshape(3)
        if not np.isfinite(target).all():
            raise BadInput(f"move target {tuple(target)}: expected three finite numbers")
        self._begin("moving")
        try:
            self._check_ready(target[None])
            self._wait(np.linalg.norm(target - self._position) / self.timing.axis_speed)
            self._position = target
        finally:
            self._end()

    def probe_sample(self, probe_centre: np.ndarray, normal: np.ndarray
                     ) -> tuple[int, np.ndarray]:
        """Probe one target; returns (seq, ball centre (3,) mm). Raises SimAlarm, SimAborted."""
        c0, a = _targets(probe_centre, normal)
        self._begin("moving")
        try:
            self._check_ready(c0)
            self._points += 1
            rng = np.random.default_rng([self.seed, 2, self._points])
            centres, code = self._contacts(c0, a)
            noise = rng.normal(0.0, self.sigma, (1, 3))
            self._wait(np.linalg.norm(c0[0] - self._position) / self.timing.axis_speed)
            self._fault_alarms(0, len(c0))
            if self.faults.draw("stuck"):
                self._wait(STUCK_REPEATS / self.timing.sample_rate)
                self._raise(ALARM_STUCK, "stuck probe: no advance on single point")
            if code[0]:
                self._target_alarm(int(code[0]), 0)
            return self._emit(-1, 0, centres[0] + noise[0])
        finally:
            self._end()

    def scan_samples(
        self, line_id: int, probe_centres: np.ndarray, normals: np.ndarray
    ) -> Iterator[tuple[int, int, np.ndarray]]:
        """Scan one line: yields (seq, index, ball centre (3,) mm) per target, in order, paced
        by the timing model. Raises SimAlarm (motion stopped) or SimAborted."""
        c0, a = _targets(probe_centres, normals)
        self._begin("scanning")
        try:
            self._check_ready(c0)
            self._attempts[line_id] += 1
            rng = np.random.default_rng(
                [self.seed, 1, _zigzag(int(line_id)), self._attempts[line_id]])
            centres, code = self._contacts(c0, a)
            noisy = centres + rng.normal(0.0, self.sigma, centres.shape)
            t = self.timing
            gaps = np.linalg.norm(np.diff(c0, axis=0), axis=1) / t.scan_speed
            dt = np.r_[np.linalg.norm(c0[0] - self._position) / t.axis_speed,
                       np.maximum(gaps, 1.0 / t.sample_rate)]
            m = len(c0)
            due = time.monotonic() + np.cumsum([t.real(x) for x in dt])
            for j in range(m):
                self._wait_until(due[j])
                if code[j]:
                    self._target_alarm(int(code[j]), j)
                self._fault_alarms(j, m)
                if self.faults.draw("stuck"):
                    for jj in range(j, min(j + STUCK_REPEATS, m)):
                        seq, xyz = self._emit(line_id, jj, noisy[j])
                        yield seq, jj, xyz
                        self._wait(1.0 / t.sample_rate)
                    self._raise(ALARM_STUCK, f"stuck probe at target {j}: position not "
                                             f"advancing for {STUCK_REPEATS} samples")
                seq, xyz = self._emit(line_id, j, noisy[j])
                yield seq, j, xyz
        finally:
            self._end()

    # -- internals -------------------------------------------------------------------------
    def _begin(self, state: str) -> None:
        self._abort.clear()
        self._alarm = (0, "")
        self._state = state

    def _end(self) -> None:
        self._state = "alarm" if self._alarm[0] else "idle"

    def _raise(self, code: int, text: str) -> None:
        self._alarm = (code, text)
        self._state = "alarm"
        raise SimAlarm(code, text)

    def _check_ready(self, c0: np.ndarray) -> None:
        if not self._homed:
            self._raise(ALARM_NOT_HOMED, "not homed: home the axes first")
        lo, hi = self.travel
        out = np.flatnonzero(((c0 < lo) | (c0 > hi)).any(axis=1))
        if out.size:
            j = int(out[0])
            self._raise(ALARM_OVERTRAVEL, f"overtravel: target {j} at "
                        f"({c0[j, 0]:.3f}, {c0[j, 1]:.3f}, {c0[j, 2]:.3f}) mm is outside the "
                        "axis travel")

    def _target_alarm(self, code: int, j: int) -> None:
        if code == ALARM_COLLISION:
            self._raise(code, f"probe collision at target {j}: flank touched before the "
                              f"start position ({PRETRAVEL} mm before the target)")
        self._raise(code, f"no contact at target {j}: no flank within {SEARCH} mm beyond it")

    def _fault_alarms(self, j: int, m: int) -> None:
        if self.faults.draw("alarm"):
            code = (ALARM_OVERTRAVEL, ALARM_COLLISION)[self.faults.choice("alarm", 2)]
            name = "overtravel" if code == ALARM_OVERTRAVEL else "probe collision"
            self._raise(code, f"{name} at target {j} of {m} (injected)")
        if self.faults.draw("miss"):
            self._raise(ALARM_NO_CONTACT, f"no contact at target {j} of {m} (injected)")

    def _wait(self, machine_seconds: float) -> None:
        if self._abort.wait(self.timing.real(float(machine_seconds))):
            raise SimAborted("aborted")

    def _wait_until(self, due: float) -> None:
        """Sleep until the monotonic time ``due`` (so pacing does not drift over a line)."""
        if self._abort.wait(max(0.0, due - time.monotonic())):
            raise SimAborted("aborted")

    def _emit(self, line_id: int, index: int, xyz: np.ndarray) -> tuple[int, np.ndarray]:
        """Number and record one sample (line_id -1 for probe_point)."""
        seq = self._seq
        self._seq += 1
        xyz = np.array(xyz)
        self._position = xyz
        self.record.append((seq, int(line_id), int(index), xyz))
        return seq, xyz


def _cut_flanks(design: Design | None, cut: Design, member: str, scenario: Scenario,
                seed: int) -> dict[str, TrueFlank]:
    """The true flanks of a member cut with ``cut``'s settings: generated through the machine
    chain, with the scenario's wear and pits (its polynomial form error is replaced by what
    the settings make)."""
    from toothscan.geometry.flank import nominal_flank

    if design is None:
        raise BadInput("simulator: a cut design needs the design it is compared with")
    if cut.member(member).blank != design.member(member).blank:
        raise BadInput(f"{cut.source}: the {member} blank differs from the design's "
                       f"({design.source}): a cut design changes machine settings only")
    out = {}
    for side in SIDES:
        deviation = dataclasses.replace(scenario.deviation(seed, side), form=FormError())
        out[side] = TrueFlank(nominal_flank(cut, member=member, side=side), deviation)
    return out


def _batch(line_id: int, samples: list[tuple[int, int, np.ndarray]]) -> SampleBatch:
    seq, index, xyz = zip(*samples, strict=True)
    return SampleBatch(line_id, np.array(seq, dtype=np.int64), np.array(index, dtype=np.int32),
                       np.array(xyz, dtype=float).reshape(-1, 3))


def _targets(probe_centres: np.ndarray, normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Validated targets (m, 3) and unit approach normals (m, 3); a single (3,) is one target."""
    c0 = np.atleast_2d(np.asarray(probe_centres, dtype=float))
    a = np.atleast_2d(np.asarray(normals, dtype=float))
    if c0.ndim != 2 or c0.shape[1] != 3 or len(c0) == 0 or a.shape != c0.shape:
        raise BadInput(f"targets: expected probe centres and normals of one shape (m, 3), got "
                       f"{np.shape(probe_centres)} and {np.shape(normals)}")
    if not (np.isfinite(c0).all() and np.isfinite(a).all()):
        raise BadInput("targets: probe centres and normals must be finite")
    norm = np.linalg.norm(a, axis=1, keepdims=True)
    if (norm < 1e-9).any():
        raise BadInput(f"targets: normal {int(np.argmax(norm < 1e-9))} has zero length")
    return c0, a / norm
