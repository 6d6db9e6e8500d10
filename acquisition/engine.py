"""The run engine: executes a ScanPlan on an Instrument and emits the document stream.

Fault policy (docs/acquisition.md): a line that fails with a timeout, a lost connection or a
protocol error (a malformed reply, a sample that does not continue the line or lies more than
MAX_SAMPLE_DISTANCE mm from its target) is re-scanned as a new attempt after a reconnect, at
most ``max_attempts`` times per line; an alarm stops the run (exit status 'fail');
:meth:`RunEngine.request_stop` ends the run after the current line and :meth:`RunEngine.abort`
at once (exit status 'abort'). At most MAX_FAULTS_PER_ATTEMPT fault documents are sent per
attempt; further faults are counted and summed up in one document when the attempt ends.
A sink that fails (the store, the JSONL file) ends the run at once: the instrument is aborted
and :class:`SinkFailed` (a BadInput naming the sink and the run) is raised.
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from toothscan.acquisition.checks import MAX_SAMPLE_DISTANCE
from toothscan.acquisition.documents import Subscriber, new_run_id
from toothscan.acquisition.resume import ResumeState
from toothscan.drivers.instrument import (
    ConnectionLost,
    FaultEvent,
    Identity,
    Instrument,
    InstrumentAlarm,
    InstrumentError,
    InstrumentTimeout,
    ProtocolError,
    SampleBatch,
)
from toothscan.geometry.errors import BadInput
from toothscan.geometry.plan import ScanLine, ScanPlan

RADIUS_TOLERANCE = 1e-6  # mm
MAX_FAULTS_PER_ATTEMPT = 20
"""Fault documents per line attempt (and per run outside lines) before they are summed up."""
MAX_DETAIL = 2000
"""Characters of a fault detail kept."""


@dataclass
class RunResult:
    """How a run ended."""

    run_id: str
    exit_status: str
    reason: str
    n_lines: int
    n_samples: int
    n_received: int
    n_faults: int


class _Aborted(Exception):
    """The operator aborted the run."""


class _Failed(Exception):
    """The run cannot go on; the message is the stop reason."""


class SinkFailed(BadInput):
    """A subscriber (the store, the JSONL file) failed: the run stopped without a stop."""


class RunEngine:
    """Runs plans on one instrument, sending every document to every subscriber in order.

    ``subscribers`` (the store, the JSONL writer) must not fail: an exception ends the run.
    ``observers`` (live consumers, the display) are detached when they raise.
    """

    def __init__(
        self,
        instrument: Instrument,
        subscribers: Iterable[Subscriber],
        *,
        observers: Iterable[Subscriber] = (),
        max_attempts: int = 3,
        retry_delay: float = 0.2,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.instrument = instrument
        self.subscribers = list(subscribers)
        self.observers = list(observers)
        self.max_attempts = max_attempts
        self.retry_delay = retry_delay
        self.clock = clock
        self._lock = threading.RLock()
        self._wake = threading.Event()
        self._stop_reason = ""
        self._abort_reason = ""
        self._run_id = ""
        self._line_id: int | None = None
        self._counts = {"lines": 0, "samples": 0, "received": 0, "faults": 0}
        self._sent_faults = 0  # fault documents sent in this attempt (or outside lines)
        self._suppressed: dict[str, int] = {}  # kind -> faults not sent in this attempt

    # ---- control, safe from signal handlers and other threads ----------------------------

    def request_stop(self, reason: str = "stop requested") -> None:
        """End the run after the line in flight."""
        self._stop_reason = self._stop_reason or reason

    def abort(self, reason: str = "aborted", in_thread: bool = False) -> None:
        """End the run now: stop the instrument's motion and close the run.

        ``in_thread`` sends the instrument's abort from a new thread (for a signal handler,
        which must not wait for a lock the interrupted code holds, nor raise into it)."""
        self._abort_reason = self._abort_reason or reason
        self._wake.set()
        if in_thread:
            threading.Thread(target=self._abort_instrument, daemon=True).start()
        else:
            self.instrument.abort()

    def _abort_instrument(self) -> None:
        try:
            self.instrument.abort()
        except InstrumentError as exc:  # the run stops anyway; say why motion may not have
            sys.stderr.write(f"toothscan: abort: {exc}\n")

    # ---- the run -------------------------------------------------------------------------

    def run(
        self,
        plan: ScanPlan,
        *,
        run_id: str | None = None,
        operator: str = "",
        part: dict[str, Any] | None = None,
        resume: ResumeState | None = None,
    ) -> RunResult:
        """Scan every line of ``plan`` not yet committed in ``resume``; returns how it ended."""
        resume = resume or ResumeState()
        identity = identify(self.instrument, self.max_attempts)
        if abs(identity.probe_radius - plan.probe_radius) > RADIUS_TOLERANCE:
            raise BadInput(f"plan probe radius {plan.probe_radius} mm does not match the probe of "
                           f"{self.instrument.url} ({identity.probe_radius} mm)")
        design_hash = identity.design_hash
        if plan.design_hash and design_hash and plan.design_hash != design_hash:
            raise BadInput(f"plan was made for design {plan.design_hash[:12]}, but "
                           f"{self.instrument.url} holds design {design_hash[:12]}")
        self._run_id = run_id or new_run_id()
        self._stop_reason = self._abort_reason = ""
        self._wake.clear()
        self._counts = {"lines": len(resume.done), "samples": resume.n_samples, "received": 0,
                        "faults": 0}
        self._sent_faults, self._suppressed = 0, {}
        previous_listener = self.instrument.fault_listener
        self.instrument.fault_listener = self._driver_fault
        try:
            self._emit("start", {
                "run_id": self._run_id, "time": self.clock(), "plan": plan.to_dict(),
                "design_hash": plan.design_hash or design_hash,
                "instrument": identity.to_dict(), "operator": operator, "part": part or {},
                "probe_radius": plan.probe_radius,
            })
            try:
                status, reason = self._lines(plan, resume)
            except _Aborted:
                status, reason = "abort", self._abort_reason
            except _Failed as exc:
                status, reason = "fail", str(exc)
            self._flush_suppressed()
            self._emit("stop", {
                "run_id": self._run_id, "exit_status": status, "reason": reason,
                "time": self.clock(), "n_lines": self._counts["lines"],
                "n_samples": self._counts["samples"],
            })
        except SinkFailed:
            self._abort_instrument()
            raise
        finally:
            self.instrument.fault_listener = previous_listener
        return RunResult(self._run_id, status, reason, self._counts["lines"],
                         self._counts["samples"], self._counts["received"],
                         self._counts["faults"])

    def _lines(self, plan: ScanPlan, resume: ResumeState) -> tuple[str, str]:
        self._call("home", self.instrument.home)
        self._call("set_probe", lambda: self.instrument.set_probe(plan.probe_radius))
        todo = [line for line in plan.lines if line.id not in resume.done]
        for k, line in enumerate(todo):
            if self._abort_reason:
                raise _Aborted
            if self._stop_reason:
                left = len(todo) - k
                return "abort", f"{self._stop_reason} ({left} line{'s' * (left != 1)} left)"
            self._scan_with_retries(line, line.flank or plan.flank,
                                    resume.next_attempt.get(line.id, 1))
        return "success", f"all {len(plan.lines)} lines committed"

    def _call(self, command: str, fn: Callable[[], Any]) -> Any:
        """One instrument call outside a line: an alarm or a failure ends the run."""
        try:
            return fn()
        except InstrumentAlarm as exc:
            self._fault("alarm", command, str(exc), "stopped the run")
            raise _Failed(f"instrument alarm {exc.code}: {exc.text} ({command})") from None
        except InstrumentError as exc:
            if self._abort_reason:
                raise _Aborted from None
            self._fault(_kind(exc), command, str(exc), "stopped the run")
            raise _Failed(f"{command} failed: {exc}") from None
        except SinkFailed:
            raise
        except BadInput as exc:  # a reply the driver could not decode
            self._fault("protocol", command, str(exc), "stopped the run")
            raise _Failed(f"{command} failed: {exc}") from None

    def _scan_with_retries(self, line: ScanLine, flank: str, first_attempt: int) -> None:
        self._line_id = line.id
        for attempt in range(first_attempt, first_attempt + self.max_attempts):
            if self._abort_reason:
                raise _Aborted
            self._emit("line_start", {
                "run_id": self._run_id, "line_id": line.id, "tooth": line.tooth,
                "flank": flank, "n_targets": len(line), "attempt": attempt,
                "time": self.clock(),
            })
            self._sent_faults, self._suppressed = 0, {}
            try:
                try:
                    n = self._scan_line(line, attempt)
                finally:
                    self._flush_suppressed()
            except SinkFailed:
                raise
            except BadInput as exc:  # a reply the driver could not decode
                self._fault("protocol", "scan_line", str(exc), "stopped the run")
                raise _Failed(f"line {line.id}: {exc}") from None
            except InstrumentError as exc:
                if self._abort_reason:
                    raise _Aborted from None
                if isinstance(exc, InstrumentAlarm):
                    self._fault("alarm", "scan_line", str(exc), "stopped the run")
                    raise _Failed(f"instrument alarm {exc.code}: {exc.text} "
                                  f"(line {line.id}, attempt {attempt})") from None
                last = attempt == first_attempt + self.max_attempts - 1
                action = ("gave up: stopped the run" if last else
                          f"reconnect and re-scan line {line.id} as attempt {attempt + 1}")
                self._fault(_kind(exc), exc.command or "scan_line", str(exc), action)
                if last:
                    raise _Failed(f"line {line.id} failed {self.max_attempts} attempts: "
                                  f"{exc}") from None
                self._reconnect(attempt - first_attempt)
                continue
            self._emit("line_end", {"run_id": self._run_id, "line_id": line.id,
                                    "attempt": attempt, "n_samples": n, "time": self.clock()})
            self._counts["lines"] += 1
            self._counts["samples"] += n
            self._line_id = None
            self._sent_faults = 0
            return

    def _scan_line(self, line: ScanLine, attempt: int) -> int:
        """Stream one attempt; returns its sample count or raises InstrumentError."""
        expected = 0
        batches = self.instrument.scan_line(line.id, line.probe_centres, line.normals)
        try:
            for batch in batches:
                _check_batch(self.instrument.url, line, batch, expected)
                self._emit("samples", {
                    "run_id": self._run_id, "line_id": line.id, "attempt": attempt,
                    "seq": np.asarray(batch.seq, dtype=np.int64),
                    "index": np.asarray(batch.index, dtype=np.int32),
                    "xyz": np.asarray(batch.xyz, dtype=float)})
                expected += len(batch)
                self._counts["received"] += len(batch)
                if self._abort_reason:
                    raise _Aborted
        finally:
            close = getattr(batches, "close", None)
            if close is not None:
                close()
        if self._abort_reason:
            raise _Aborted
        if expected != len(line):
            raise ProtocolError(self.instrument.url, "scan_line", "",
                                f"line {line.id} ended after {expected} of {len(line)} samples")
        return expected

    def _reconnect(self, k: int) -> None:
        """Close and reopen the instrument (with backoff), home it if it lost its reference."""
        self._wake.wait(self.retry_delay * 2**k)
        try:
            self.instrument.close()
            self.instrument.connect()
            if not self.instrument.status().homed:
                self.instrument.home()
        except InstrumentAlarm as exc:
            self._fault("alarm", exc.command or "home", str(exc), "stopped the run")
            raise _Failed(f"instrument alarm {exc.code}: {exc.text} (reconnect)") from None
        except InstrumentError as exc:
            self._fault(_kind(exc), exc.command or "connect", str(exc),
                        "reconnect failed; the re-scan will tell")

    def _driver_fault(self, event: FaultEvent) -> None:
        line_id = event.line_id if event.line_id is not None else self._line_id
        self._fault(event.kind, event.command, event.detail, event.action, line_id)

    def _fault(self, kind: str, command: str, detail: str, action: str,
               line_id: int | None = None) -> None:
        self._counts["faults"] += 1
        if self._sent_faults >= MAX_FAULTS_PER_ATTEMPT:
            self._suppressed[kind] = self._suppressed.get(kind, 0) + 1
            return
        self._sent_faults += 1
        self._emit("fault", {"run_id": self._run_id,
                             "line_id": self._line_id if line_id is None else line_id,
                             "kind": kind, "command": command[:200],
                             "detail": _clip(detail), "action": _clip(action),
                             "time": self.clock()})

    def _flush_suppressed(self) -> None:
        """One fault document for the faults of this attempt that were not sent one by one."""
        if not self._suppressed:
            return
        counts = ", ".join(f"{n} {kind}" for kind, n in sorted(self._suppressed.items()))
        self._suppressed = {}
        self._emit("fault", {"run_id": self._run_id, "line_id": self._line_id,
                             "kind": "suppressed", "command": "",
                             "detail": f"{counts} more faults after the first "
                                       f"{MAX_FAULTS_PER_ATTEMPT} of this attempt",
                             "action": "counted, not recorded one by one",
                             "time": self.clock()})

    def _emit(self, name: str, doc: dict[str, Any]) -> None:
        """Send a document to every subscriber (their errors end the run: SinkFailed) and
        observer (an observer that raises is detached, with a fault document)."""
        with self._lock:
            for subscriber in self.subscribers:
                try:
                    subscriber(name, doc)
                except Exception as exc:  # noqa: BLE001 - every sink failure ends the run
                    raise SinkFailed(f"{exc} (run {self._run_id} stopped at the {name} "
                                     f"document; `toothscan resume {self._run_id}` continues "
                                     "it)") from None
            failed = []
            for observer in self.observers:
                try:
                    observer(name, doc)
                except Exception as exc:  # a live consumer must not stop the run
                    failed.append((observer, exc))
            for observer, exc in failed:
                self.observers.remove(observer)
                self._fault("subscriber", getattr(observer, "__qualname__", repr(observer)),
                            f"{type(exc).__name__}: {exc} (on {name})",
                            "detached the subscriber; the run goes on")


def identify(instrument: Instrument, attempts: int = 3) -> Identity:
    """The instrument's identity, reconnecting between bounded attempts; BadInput if it never
    answers (no run has started, so there is nothing to record)."""
    error: InstrumentError | None = None
    for _ in range(max(1, attempts)):
        if error is not None:
            try:
                instrument.close()
                instrument.connect()
            except InstrumentError:
                pass
        try:
            return instrument.identify()
        except InstrumentError as exc:
            error = exc
    raise BadInput(f"cannot reach instrument {instrument.url}: {error}")


def _kind(exc: InstrumentError) -> str:
    """The fault kind of a driver exception: 'timeout', 'disconnect', 'protocol', 'error'."""
    kinds = ((InstrumentTimeout, "timeout"), (ConnectionLost, "disconnect"),
             (ProtocolError, "protocol"))
    return next((kind for cls, kind in kinds if isinstance(exc, cls)), "error")


def _check_batch(url: str, line: ScanLine, batch: SampleBatch, expected: int) -> None:
    """A batch must continue the line: indices expected, expected + 1, ... and (k, 3) points,
    each within MAX_SAMPLE_DISTANCE mm of its probe-centre target."""
    k = len(batch)
    if (batch.line_id != line.id or batch.xyz.shape != (k, 3) or len(batch.index) != k
            or k == 0 or expected + k > len(line)
            or not np.array_equal(batch.index, np.arange(expected, expected + k))
            or not np.isfinite(batch.xyz).all()):
        raise ProtocolError(url, "scan_line", "",
                            f"line {line.id}: batch of {k} samples does not continue at "
                            f"index {expected} (got line {batch.line_id}, indices "
                            f"{batch.index[:1].tolist()}..{batch.index[-1:].tolist()})")
    far = np.linalg.norm(batch.xyz - line.probe_centres[expected:expected + k], axis=1)
    j = int(np.argmax(far))
    if far[j] > MAX_SAMPLE_DISTANCE:
        raise ProtocolError(url, "scan_line", "",
                            f"line {line.id}: sample {expected + j} lies {far[j]:.3f} mm from "
                            f"its target (at most {MAX_SAMPLE_DISTANCE:g} mm)")


def _clip(text: str) -> str:
    return text if len(text) <= MAX_DETAIL else text[:MAX_DETAIL - 3] + "..."
