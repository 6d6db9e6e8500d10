"""The run engine and its sinks against a scripted instrument (every path, fast)."""

from __future__ import annotations

import signal
import time

import numpy as np
import pytest

from tests.acquisition.helpers import ScriptedInstrument, flat_plan
from toothscan.acquisition.engine import RunEngine
from toothscan.acquisition.resume import ResumeState
from toothscan.acquisition.store import RunStore
from toothscan.geometry.errors import BadInput
from toothscan.interrupt import ctrl_c_stops
from toothscan.run import run_scan, select_tooth


def _docs(engine_sinks: list) -> list:
    seen: list = []
    engine_sinks.append(lambda name, doc: seen.append((name, doc)))
    return seen


def test_stream_and_store_hold_every_sample_once(store_target):
    plan = flat_plan(n_lines=3, teeth=(0, 5), flanks=("concave", "convex"))
    inst = ScriptedInstrument()
    seen: list = []
    with RunStore(store_target) as store:
        result = run_scan(plan, inst, store, subscribers=[lambda n, d: seen.append((n, d))],
                          progress=False)
        info = store.run(result.run_id)
        lines = list(store.committed_lines(result.run_id))
    assert result.exit_status == "success" and result.n_lines == len(plan.lines) == 12
    names = [n for n, _ in seen]
    assert names[0] == "start" and names[-1] == "stop"
    assert names.count("line_start") == names.count("line_end") == 12
    assert {(d["tooth"], d["flank"]) for n, d in seen if n == "line_start"} == {
        (0, "concave"), (0, "convex"), (5, "concave"), (5, "convex")}
    sent = np.concatenate([d["seq"] for n, d in seen if n == "samples"])
    assert np.array_equal(np.sort(sent), np.arange(inst.seq))
    assert info["status"] == "success" and info["n_samples"] == plan.n_targets
    for (li, attempt, s), line in zip(lines, plan.lines, strict=True):
        assert li.line_id == line.id and attempt == 1
        assert np.array_equal(s["idx"], np.arange(len(line)))
        np.testing.assert_allclose(li.normals, line.normals)


def test_timeouts_rescan_the_line_and_keep_the_failed_attempt(store_target):
    plan = flat_plan(n_lines=4)
    inst = ScriptedInstrument(timeouts={2: 2})
    with RunStore(store_target) as store:
        result = run_scan(plan, inst, store, progress=False, retry_delay=0)
        info = store.run(result.run_id)
        rows = store.db.query("SELECT attempt, status, n_samples FROM attempts WHERE line_id=2 "
                              "ORDER BY attempt")
        (kept,), = store.db.query("SELECT count(*) FROM samples WHERE line_id=2")
    assert result.exit_status == "success" and result.n_faults == 2
    line2 = info["lines"][2]
    assert line2["attempts"] == 3 and line2["committed"] == 3 and line2["n_samples"] == 9
    assert [f["action"] for f in info["faults"]] == [
        "reconnect and re-scan line 2 as attempt 2", "reconnect and re-scan line 2 as attempt 3"]
    assert [tuple(r) for r in rows] == [
        (1, "interrupted", 4), (2, "interrupted", 4), (3, "committed", 9)]
    assert kept == 4 + 4 + 9
    assert inst.connects == 2


def test_retries_are_bounded(tmp_path):
    inst = ScriptedInstrument(timeouts={1: 99})
    with RunStore(tmp_path / "runs.db") as store:
        result = run_scan(flat_plan(n_lines=3), inst, store, progress=False, retry_delay=0,
                          max_attempts=3)
        info = store.run(result.run_id)
    assert result.exit_status == "fail" and "line 1 failed 3 attempts" in result.reason
    assert info["status"] == "fail" and info["n_lines"] == 1
    assert info["faults"][-1]["action"] == "gave up: stopped the run"


def test_alarm_fails_the_run_with_the_reason(store_target):
    inst = ScriptedInstrument(alarm_line=3)
    with RunStore(store_target) as store:
        result = run_scan(flat_plan(n_lines=5), inst, store, progress=False)
        info = store.run(result.run_id)
        state = ResumeState.from_attempts(store.run(result.run_id)["attempts"])
    assert result.exit_status == "fail"
    assert result.reason == "instrument alarm 2: probe collision (line 3, attempt 1)"
    assert info["reason"] == result.reason and info["faults"][0]["kind"] == "alarm"
    assert state.done == {0, 1, 2} and state.next_attempt[3] == 2
    assert result.n_received == 3 * 9 + 4  # the samples of the alarmed line are kept


def test_ctrl_c_once_stops_after_the_line(tmp_path):
    """SIGINT through the real handler: the line in flight completes, the run is 'abort'."""
    plan = flat_plan(n_lines=5)

    def press(line_id: int, start: int) -> None:
        if (line_id, start) == (1, 4):
            signal.raise_signal(signal.SIGINT)

    inst = ScriptedInstrument(on_batch=press)
    with RunStore(tmp_path / "runs.db") as store:
        result = run_scan(plan, inst, store, progress=False)
        info = store.run(result.run_id)
    assert result.exit_status == "abort" and "Ctrl-C" in result.reason
    assert "3 lines left" in result.reason
    assert info["n_lines"] == 2 and [li["committed"] for li in info["lines"]] == [1, 1] + [None] * 3


def test_ctrl_c_twice_aborts_at_once_and_keeps_samples(store_target):
    plan = flat_plan(n_lines=5)

    def press(line_id: int, start: int) -> None:
        if (line_id, start) in ((1, 4), (1, 8)):
            signal.raise_signal(signal.SIGINT)

    inst = ScriptedInstrument(on_batch=press)
    with RunStore(store_target) as store:
        result = run_scan(plan, inst, store, progress=False)
        info = store.run(result.run_id)
        kept, = store.db.query("SELECT count(*), max(status) FROM samples JOIN attempts USING "
                               "(run, line_id, attempt) WHERE line_id=1")
        (stored,), = store.db.query("SELECT count(*) FROM samples")
    time.sleep(0.1)  # the instrument's abort is sent from a thread
    assert inst.aborted
    assert result.exit_status == "abort" and "twice" in result.reason
    assert info["n_lines"] == 1 and kept[1] == "interrupted" and kept[0] in (8, 9)
    assert stored == inst.seq == result.n_received  # every sample produced was kept
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_abort_from_another_thread(tmp_path):
    inst = ScriptedInstrument()
    engine = RunEngine(inst, [])
    inst.on_batch = lambda line_id, start: line_id == 2 and engine.abort("test abort")
    result = engine.run(flat_plan(n_lines=4))
    assert result.exit_status == "abort" and result.reason == "test abort"
    assert result.n_lines == 2


def test_handler_restored_outside_run():
    engine = RunEngine(ScriptedInstrument(), [])
    with ctrl_c_stops(engine):
        assert signal.getsignal(signal.SIGINT) is not signal.default_int_handler
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_probe_radius_mismatch_is_bad_input():
    with pytest.raises(BadInput, match="probe radius 1.0 mm does not match"):
        RunEngine(ScriptedInstrument(radius=2.0), []).run(flat_plan())


def test_select_tooth_filters_and_never_moves_a_plan():
    plan = flat_plan(n_lines=2, teeth=(0, 3))
    assert {line.tooth for line in select_tooth(plan, 3).lines} == {3}
    with pytest.raises(BadInput, match="teeth \\[0, 3\\] only"):
        select_tooth(plan, 4)
    single = flat_plan(n_lines=2)
    with pytest.raises(BadInput) as exc:
        select_tooth(single, 5)
    assert str(exc.value) == ("--tooth 5: the plan has lines for teeth [0] only (plan tooth 5 "
                              "with `toothscan plan ... --teeth 5`)")
    with pytest.raises(BadInput, match="teeth 0..36"):
        select_tooth(single, 37)


def test_a_failing_live_subscriber_is_detached_and_the_run_goes_on(tmp_path):
    calls: list[str] = []

    def live(name: str, doc: dict) -> None:
        calls.append(name)
        if name == "line_end":
            raise RuntimeError("model blew up")

    with RunStore(tmp_path / "runs.db") as store:
        result = run_scan(flat_plan(n_lines=3), ScriptedInstrument(), store,
                          subscribers=[live], progress=False)
        faults = store.run(result.run_id)["faults"]
    assert result.exit_status == "success" and result.n_lines == 3
    assert calls.count("line_end") == 1 and "stop" not in calls
    assert faults[0]["kind"] == "subscriber" and "model blew up" in faults[0]["detail"]


def test_progress_display_shows_lines_samples_rate(tmp_path):
    import io

    from rich.console import Console

    from toothscan.progress import ProgressDisplay

    screen = io.StringIO()
    display = ProgressDisplay(Console(file=screen, force_terminal=True, width=150))
    with RunStore(tmp_path / "runs.db") as store:
        run_scan(flat_plan(n_lines=4), ScriptedInstrument(timeouts={1: 1}), store,
                 subscribers=[display], progress=False, retry_delay=0)
    text = screen.getvalue()
    assert "lines 4/4" in text and "samples 36/36" in text and "/s " in text


def test_abort_interrupts_the_retry_backoff():
    import threading
    import time

    inst = ScriptedInstrument(timeouts={1: 5})
    engine = RunEngine(inst, [], retry_delay=30)
    timer = threading.Timer(0.2, engine.abort, args=("operator abort",))
    timer.start()
    t0 = time.monotonic()
    result = engine.run(flat_plan(n_lines=3))
    timer.join()
    assert result.exit_status == "abort" and time.monotonic() - t0 < 5
    assert result.n_lines == 1 and result.n_faults == 1
