"""The I++ DME driver against the simulator's I++ DME server over TCP on 127.0.0.1."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from toothscan.acquisition.engine import RunEngine
from toothscan.acquisition.store import RunStore
from toothscan.drivers.instrument import (
    ConnectionLost,
    InstrumentAborted,
    InstrumentError,
    InstrumentTimeout,
)
from toothscan.drivers.ipp_align import PartFrame
from toothscan.drivers.urls import open_instrument
from toothscan.geometry.errors import BadInput
from toothscan.geometry.planning import contact_line_plan
from toothscan.simulator.faults import FaultConfig
from toothscan.simulator.instrument import Timing
from toothscan.simulator.serve import SimServers

QUICK = "timeout=2&motion_timeout=5"


def connect(endpoint: str, query: str = ""):
    inst = open_instrument(f"ipp://{endpoint}?{QUICK}{query}")
    inst.connect()
    inst.home()
    return inst


def measured(inst, targets, lines, m=12):
    """line id -> (index, xyz) of scanning each line."""
    out = {}
    for k in lines:
        c, n = targets(k, m)
        batches = list(inst.scan_line(k, c, n))
        out[k] = (np.concatenate([b.index for b in batches]),
                  np.concatenate([b.xyz for b in batches]))
    return out


@pytest.mark.parametrize("mode", ["point", "scan"])
def test_lines_are_the_simulators_samples_once_each_in_order(mode, make_sim, servers,
                                                             line_targets):
    sim = make_sim()
    endpoint = servers(sim).add_ipp()
    inst = connect(endpoint, f"&mode={mode}")
    for k in (0, 3, 6):
        index, xyz = measured(inst, line_targets, [k])[k]
        record = list(sim.record)[-12:]
        assert index.tolist() == list(range(12)) == [r[2] if mode == "scan" else 0 * r[2] + j
                                                     for j, r in enumerate(record)]
        np.testing.assert_allclose(xyz, np.array([r[3] for r in record]), atol=5.1e-7)
    events = []
    inst.fault_listener = events.append
    c, n = line_targets(1, 5)
    assert np.allclose(inst.probe_point(c[2], n[2]), sim.record[-1][3], atol=5.1e-7)
    assert not events
    status = inst.status()
    assert status.state == "idle" and status.homed and status.probe_radius == 1.0
    inst.close()


def test_centre_and_surface_reports_give_the_same_ball_centres(make_sim, servers, line_targets):
    results = []
    for report in ("centre", "surface"):
        endpoint = servers(make_sim(seed=4)).add_ipp(report=report)
        inst = connect(endpoint, f"&report={report}")
        results.append(measured(inst, line_targets, [2, 4]))
        inst.close()
    for k in (2, 4):
        np.testing.assert_allclose(results[0][k][1], results[1][k][1], atol=2e-6)


@pytest.mark.parametrize("convention", ["nist", "origin"])
def test_a_part_placed_on_the_machine_is_measured_in_the_gear_frame(convention, make_sim,
                                                                    servers, line_targets,
                                                                    tmp_path):
    reference = connect(servers(make_sim(seed=2)).add_ipp())
    expected = measured(reference, line_targets, [1, 5])
    reference.close()
    pose = PartFrame.from_axes([120.0, -40.0, 300.0], [0.3, -0.2, 1.0], [1.0, 0.5, 0.0])
    endpoint = servers(make_sim(seed=2)).add_ipp(pose=pose, convention=convention)
    log = tmp_path / "wire.log"
    axis, xdir = pose.rotation[:, 2], pose.rotation[:, 0]
    query = ("&origin=" + ",".join(map(str, pose.origin)) + "&axis=" + ",".join(map(str, axis))
             + "&xdir=" + ",".join(map(str, xdir)) + f"&log={log}")
    inst = connect(endpoint, query)
    got = measured(inst, line_targets, [1, 5])
    for k in (1, 5):
        np.testing.assert_allclose(got[k][1], expected[k][1], atol=2e-5)
    sent = [line for line in log.read_text().splitlines() if " > " in line]
    transforms = [line for line in sent if "SetCsyTransformation(PartCsy" in line]
    assert len(transforms) == (1 if convention == "nist" else 2)  # the second: the other reading
    inst.close()
    unaligned = connect(endpoint)
    with pytest.raises(InstrumentError):
        measured(unaligned, line_targets, [1])


def test_abort_from_another_thread_stops_the_line_and_the_driver_recovers(make_sim, servers,
                                                                         line_targets):
    sim = make_sim(timing=Timing(accel=20.0))
    inst = connect(servers(sim).add_ipp(), "&window=2")
    c, n = line_targets(0, 40)
    got = []
    t0 = time.monotonic()
    with pytest.raises(InstrumentAborted):
        for batch in inst.scan_line(0, c, n):
            got.append(batch)
            if len(got) == 1:
                threading.Timer(0.05, inst.abort).start()
    assert time.monotonic() - t0 < 3.0 and 0 < sum(len(b) for b in got) < 40
    index = np.concatenate([b.index for b in got])
    assert index.tolist() == list(range(len(index)))
    assert inst.status().state == "idle"
    assert sum(len(b) for b in inst.scan_line(1, *line_targets(1, 6))) == 6


def test_a_dropped_connection_is_reported_and_the_next_call_reconnects(make_sim, servers,
                                                                       line_targets):
    sim = make_sim(faults="disconnect=1", seed=3)
    sim.faults.enable("disconnect", False)
    srv = servers(sim)
    inst = connect(srv.add_ipp())
    sim.faults.enable("disconnect", True)
    with pytest.raises(ConnectionLost):
        list(inst.scan_line(0, *line_targets(0, 8)))
    sim.faults.enable("disconnect", False)
    assert sum(len(b) for b in inst.scan_line(0, *line_targets(0, 8))) == 8
    assert srv.ipp[0].refused == 0


def test_a_stalled_server_times_out(make_sim, servers, line_targets):
    sim = make_sim(faults="drop=1")
    sim.faults.enable("drop", False)
    inst = open_instrument(f"ipp://{servers(sim).add_ipp()}?timeout=0.3&motion_timeout=0.5"
                           "&clearance=0")
    inst.connect()
    inst.home()
    sim.faults.enable("drop", True)
    t0 = time.monotonic()
    with pytest.raises(InstrumentTimeout, match="PtMeas"):
        list(inst.scan_line(0, *line_targets(0, 8)))
    assert time.monotonic() - t0 < 2.0


def test_one_client_controls_the_server_at_a_time(make_sim, servers):
    srv = servers(make_sim())
    endpoint = srv.add_ipp()
    first = connect(endpoint)
    second = open_instrument(f"ipp://{endpoint}?{QUICK}&retries=1")
    with pytest.raises(ConnectionLost, match="another client"):
        second.connect()
    first.close()
    second.connect()
    assert second.identify().probe_radius == 1.0 and srv.ipp[0].refused == 2


def test_tools_are_chosen_by_name(make_sim, servers, tmp_path):
    endpoint = servers(make_sim()).add_ipp()
    log = tmp_path / "wire.log"
    inst = connect(endpoint, f"&tool=RefTool&log={log}")
    assert "tool RefTool" in inst.identify().serial_number
    assert 'ChangeTool("RefTool")' in log.read_text()
    inst.close()
    with pytest.raises(BadInput, match="not found .*NoTool, RefTool, Probe1"):
        connect(endpoint, "&tool=Ruby2")


def test_the_wire_log_holds_every_line_with_direction_and_time(make_sim, servers, line_targets,
                                                               tmp_path):
    log = tmp_path / "wire.log"
    srv = servers(make_sim())
    inst = connect(srv.add_ipp(), f"&log={log}")
    list(inst.scan_line(0, *line_targets(0, 5)))
    inst.close()
    lines = log.read_text().splitlines()
    sent = [ln for ln in lines if " > " in ln]
    received = [ln for ln in lines if " < " in ln]
    deadline = time.monotonic() + 2  # the server counts a line just after it sent it
    while srv.ipp[0].lines_out < len(received) and time.monotonic() < deadline:
        time.sleep(0.01)
    assert len(sent) == srv.ipp[0].lines_in and len(received) == srv.ipp[0].lines_out
    assert all(ln[:4].isdigit() and ln[10] == "T" and ln[26] == "Z" for ln in lines)
    assert sum(" PtMeas(" in ln for ln in sent) == 5 and "EndSession()" in sent[-1]


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["point", "scan"])
def test_a_faulty_link_loses_nothing_and_stores_each_target_once(mode, design, make_sim,
                                                                 tmp_path):
    """Dropped, corrupted and delayed replies and dropped connections: the engine re-scans
    after a reconnect; the store holds every target exactly once."""
    plan = contact_line_plan(design, "convex", lines=6, points=12)
    sim = make_sim(seed=5)
    injected = FaultConfig({"drop": 3e-3, "corrupt": 3e-3, "disconnect": 2e-3,
                            "delay": 3e-3}, seed=11, delay_s=0.3)
    with SimServers(sim, faults=injected, pacing=False) as srv, \
            RunStore(tmp_path / "runs.db") as store:
        inst = open_instrument(f"ipp://{srv.add_ipp()}?mode={mode}&timeout=0.5"
                               "&motion_timeout=1&retries=5")
        result = RunEngine(inst, [store], max_attempts=6, retry_delay=0.01).run(plan)
        lines = list(store.committed_lines(result.run_id))
        inst.close()
    assert result.exit_status == "success", result.reason
    assert [li.line_id for li, _, _ in lines] == [line.id for line in plan.lines]
    for (_, _, s), line in zip(lines, plan.lines, strict=True):
        assert np.array_equal(s["idx"], np.arange(len(line)))
    assert sum(injected.fired.values()) > 0


def test_surface_not_found_is_retried_then_fails_the_run_with_its_code(design, make_sim,
                                                                      servers, tmp_path):
    plan = contact_line_plan(design, "convex", lines=2, points=6)
    sim = make_sim(faults="miss=1")
    inst = open_instrument(f"ipp://{servers(sim).add_ipp()}?{QUICK}")
    with RunStore(tmp_path / "runs.db") as store:
        result = RunEngine(inst, [store], max_attempts=2, retry_delay=0.01).run(plan)
        info = store.run(result.run_id)
    inst.close()
    assert result.exit_status == "fail" and "error 1006: Surface not found" in result.reason
    server_errors = [f for f in info["faults"] if f["kind"] == "server-error"]
    assert len(server_errors) == 2 and "error 1006 (severity 2)" in server_errors[0]["detail"]
    assert "no contact at target 0 of 1 (injected)" in server_errors[0]["detail"]


def test_other_teeth_are_the_plan_turned_about_the_gear_axis(design, make_sim, servers,
                                                             tmp_path):
    plan = contact_line_plan(design, "both", lines=2, points=6, teeth=(0, 5, 20))
    pose = PartFrame.from_axes([10.0, 20.0, 250.0], [0.0, 0.0, -1.0])  # the gear upside down
    endpoint = servers(make_sim(seed=6)).add_ipp(pose=pose)
    origin, axis = ",".join(map(str, pose.origin)), ",".join(map(str, pose.rotation[:, 2]))
    inst = open_instrument(f"ipp://{endpoint}?{QUICK}&origin={origin}&axis={axis}")
    with RunStore(tmp_path / "runs.db") as store:
        result = RunEngine(inst, [store]).run(plan)
        lines = list(store.committed_lines(result.run_id))
    inst.close()
    assert result.exit_status == "success", result.reason
    assert sorted({(li.tooth, li.flank) for li, _, _ in lines}) == [
        (t, f) for t in (0, 5, 20) for f in ("concave", "convex")]
