"""Running a plan with every sink attached: the Python API behind ``toothscan scan``/``resume``."""

from __future__ import annotations

import dataclasses
import sys
import threading
from collections.abc import Iterable
from contextlib import ExitStack, nullcontext
from pathlib import Path
from typing import Any

from toothscan.acquisition.documents import Subscriber
from toothscan.acquisition.engine import RunEngine, RunResult
from toothscan.acquisition.jsonl import JsonlWriter
from toothscan.acquisition.resume import ResumeState
from toothscan.acquisition.store import RunStore
from toothscan.drivers.instrument import Instrument
from toothscan.geometry.errors import BadInput
from toothscan.geometry.plan import ScanPlan
from toothscan.interrupt import ctrl_c_stops
from toothscan.progress import ProgressDisplay


def run_scan(
    plan: ScanPlan,
    instrument: Instrument,
    store: RunStore,
    *,
    subscribers: Iterable[Subscriber] = (),
    jsonl: str | Path | None = None,
    progress: bool = True,
    operator: str = "",
    part: dict[str, Any] | None = None,
    run_id: str | None = None,
    resume: ResumeState | None = None,
    **engine_options: Any,
) -> RunResult:
    """Run ``plan`` into ``store`` (and a JSONL file, the progress display and ``subscribers``,
    e.g. ``reconstruct.live``, which are detached if they raise); in the main thread Ctrl-C
    stops after the line, twice aborts."""
    with ExitStack() as stack:
        sinks: list[Subscriber] = [store]
        if jsonl is not None:
            sinks.append(stack.enter_context(JsonlWriter(jsonl, append=resume is not None)))
        observers = [_announce, *subscribers]
        if progress:
            observers.append(ProgressDisplay(done_lines=len(resume.done) if resume else 0))
        engine = RunEngine(instrument, sinks, observers=observers, **engine_options)
        main = threading.current_thread() is threading.main_thread()
        with ctrl_c_stops(engine) if main else nullcontext():
            return engine.run(plan, run_id=run_id, operator=operator, part=part, resume=resume)


def _announce(name: str, doc: dict[str, Any]) -> None:
    """The run id on stderr as soon as the run starts (so it is known after a crash)."""
    if name == "start":
        try:
            sys.stderr.write(f"toothscan: run {doc['run_id']} started\n")
            sys.stderr.flush()
        except (OSError, ValueError):  # stderr gone (SIGHUP): the store has the id
            pass


def select_tooth(plan: ScanPlan, tooth: int) -> ScanPlan:
    """The lines of ``plan`` for one tooth; BadInput unless the plan covers that tooth (a
    plan is never moved to another tooth: plan that tooth with ``toothscan plan --teeth``)."""
    teeth = plan.gear_pair.gear_teeth if plan.member == "gear" else plan.gear_pair.pinion_teeth
    if not 0 <= tooth < teeth:
        raise BadInput(f"--tooth {tooth}: the {plan.member} has teeth 0..{teeth - 1}")
    lines = [line for line in plan.lines if line.tooth == tooth]
    if not lines:
        have = sorted({line.tooth for line in plan.lines})
        raise BadInput(f"--tooth {tooth}: the plan has lines for teeth {have} only (plan "
                       f"tooth {tooth} with `toothscan plan ... --teeth {tooth}`)")
    return dataclasses.replace(plan, lines=lines, teeth=[tooth])
