"""``toothscan scan`` over the real transports: the simulator's serial and Modbus servers."""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from tests.acquisition.helpers import ROOT, cli, toothscan
from toothscan.acquisition.store import RunStore
from toothscan.geometry.design import load_design
from toothscan.geometry.plan import ScanPlan
from toothscan.simulator.faults import FaultConfig
from toothscan.simulator.instrument import SimInstrument, Timing
from toothscan.simulator.serve import SimServers

ENDPOINTS = {
    "serial-pty": lambda srv: f"serial://{srv.add_serial('pty')}?timeout=0.3",
    "serial-socket": lambda srv: f"{srv.add_serial('socket://127.0.0.1:0')}?timeout=0.3",
    "modbus-tcp": lambda srv: f"modbus+tcp://{srv.add_modbus_tcp()}?timeout=0.3",
    "modbus-rtu": lambda srv: f"modbus+rtu://{srv.add_modbus_rtu('socket://127.0.0.1:0')}"
                              "?timeout=0.3",
}


@pytest.mark.parametrize("faults", [{}, {"corrupt": 1e-2, "drop": 5e-3}],
                         ids=["clean", "faulty"])
@pytest.mark.parametrize("endpoint", sorted(ENDPOINTS))
def test_scan_over_the_wire_stores_every_sample_once(endpoint, faults, sim_plan, design_path,
                                                     tmp_path, capsys):
    sim = SimInstrument(load_design(design_path), seed=1, timing=Timing(accel=None))
    db = tmp_path / "runs.db"
    injected = FaultConfig(faults, seed=7)
    with SimServers(sim, faults=injected, pacing=False) as srv:
        url = ENDPOINTS[endpoint](srv)
        code, out, err = cli(capsys, "scan", "--plan", str(sim_plan), "--instrument", url,
                             "--db", str(db))
    assert code == 0, err
    run_id = out.split("\n")[0]
    plan = ScanPlan.load(sim_plan)
    record = {seq: (line_id, idx, xyz) for seq, line_id, idx, xyz in sim.record}
    with RunStore(db, create=False) as store:
        info = store.run(run_id)
        lines = list(store.committed_lines(run_id))
    assert [li.line_id for li, _, _ in lines] == [line.id for line in plan.lines]
    stored = []
    for (li, _, s), line in zip(lines, plan.lines, strict=True):
        assert np.array_equal(s["idx"], np.arange(len(line)))
        for k in range(len(s)):
            line_id, idx, xyz = record[int(s["seq"][k])]
            assert (line_id, idx) == (li.line_id, s["idx"][k])
            assert np.allclose(xyz, [s["x"][k], s["y"][k], s["z"][k]], atol=1e-6)
        stored.extend(s["seq"].tolist())
    assert len(stored) == len(set(stored)) == plan.n_targets
    if not any(f["action"].startswith("reconnect and re-scan") for f in info["faults"]):
        assert sorted(stored) == sorted(record)
    assert bool(info["faults"]) == bool(sum(injected.fired.values()))


def test_scan_against_toothscan_simulate(sim_plan, design_path, tmp_path):
    """Two processes, as on the shop floor: ``toothscan simulate`` serves, ``scan`` measures."""
    env = {"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"}
    server = subprocess.Popen(
        [sys.executable, "-m", "toothscan.cli", "simulate", "--design", str(design_path),
         "--seed", "1", "--serial", "pty", "--modbus-tcp", "127.0.0.1:0", "--accel", "0",
         "--no-pacing"], cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        endpoints = dict(line.split(": ", 1) for line in _first_lines(server, 2))
        db = tmp_path / "runs.db"
        urls = [f"serial://{endpoints['serial']}", f"modbus+tcp://{endpoints['modbus-tcp']}"]
        ids = []
        for url in urls:
            proc = toothscan("scan", "--plan", str(sim_plan), "--instrument", url, "--db",
                             str(db))
            assert proc.returncode == 0, proc.stderr
            ids.append(proc.stdout.split("\n")[0])
    finally:
        server.send_signal(signal.SIGINT)
        server.communicate(timeout=10)
    with RunStore(db, create=False) as store:
        counts = [[(li.line_id, len(s)) for li, _, s in store.committed_lines(run_id)]
                  for run_id in ids]
    assert counts[0] == counts[1] == [(line.id, 12) for line in ScanPlan.load(sim_plan).lines]
    assert server.returncode == 0


def _first_lines(proc: subprocess.Popen, n: int, timeout: float = 20) -> list[str]:
    """The first n lines a process prints, waiting at most ``timeout`` seconds."""
    data, deadline = b"", time.monotonic() + timeout
    while data.count(b"\n") < n:
        left = deadline - time.monotonic()
        ready, _, _ = select.select([proc.stdout], [], [], max(left, 0))
        chunk = os.read(proc.stdout.fileno(), 4096) if ready else b""
        if not chunk:
            raise AssertionError(f"no endpoints printed: {data!r}")
        data += chunk
    return data.decode().splitlines()[:n]
