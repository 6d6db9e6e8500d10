"""I++ DME throughput: points/s of the papers' 17 x 31 contact-line plan over I++ DME, point
mode (PtMeas) and scan mode (ScanOnCurve), and the driver's share of the time per point.

``toothscan simulate --ipp 127.0.0.1:0 --accel 0`` (no motion delays) serves in a subprocess;
the driver runs alone in this process, so this process's CPU time is the driver's (encoding,
parsing, sockets). The server's own time per point is the CPU time of the simulator doing
the same work without a protocol: the machine-level calls the I++ server makes for the plan
(``probe_sample`` per point or ``scan_samples`` per line, and the two retract moves per
line), in process. Goal: the driver's CPU time per point adds < 5 % to that (CPU against
CPU, so the load on a shared machine cancels). Best of ``--repeat`` runs each.
Writes ``benchmarks/out/ipp.md``.

    python benchmarks/bench_ipp.py [--repeat 3]
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from _table import write_table

from toothscan.drivers import open_instrument
from toothscan.geometry.design import load_design
from toothscan.geometry.planning import contact_line_plan

ROOT = Path(__file__).resolve().parents[1]
DESIGN = ROOT / "examples" / "hypoid-6x37.toml"
CLEARANCE = 5.0  # mm, the driver's default retract before and after each line
TICK = os.sysconf("SC_CLK_TCK")


def cpu_of(pid: int) -> float:
    """User + system CPU seconds of a process so far (from /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK


def own_cpu() -> float:
    t = os.times()
    return t.user + t.system


def over_ipp(endpoint: str, pid: int, plan, mode: str) -> dict[str, float]:
    """One run of the plan over I++: wall, driver CPU and server CPU, s."""
    with open_instrument(f"ipp://{endpoint}?mode={mode}") as inst:
        inst.home()
        wall, cpu, server = time.perf_counter(), own_cpu(), cpu_of(pid)
        n = sum(len(b) for line in plan.lines
                for b in inst.scan_line(line.id, line.probe_centres, line.normals))
        return {"n": n, "wall": time.perf_counter() - wall, "driver": own_cpu() - cpu,
                "server": cpu_of(pid) - server}


def simulator_alone(plan, mode: str) -> float:
    """The simulator's own CPU time for the plan, s: the calls the I++ server makes."""
    from toothscan.simulator.instrument import SimInstrument, Timing

    sim = SimInstrument(load_design(DESIGN), seed=1, timing=Timing(accel=None))
    sim.home_axes()
    t0 = own_cpu()
    for line in plan.lines:
        c, n = line.probe_centres, line.normals
        sim.move_axes(c[0] + CLEARANCE * n[0])
        if mode == "scan":
            for _ in sim.scan_samples(line.id, c, n):
                pass
        else:
            for k in range(len(c)):
                sim.probe_sample(c[k], n[k])
        sim.move_axes(c[-1] + CLEARANCE * n[-1])
    return own_cpu() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    plan = contact_line_plan(load_design(DESIGN), "convex", lines=17, points=31)
    proc = subprocess.Popen([sys.executable, "-m", "toothscan.cli", "simulate", "--design",
                             str(DESIGN), "--seed", "1", "--accel", "0", "--ipp", "127.0.0.1:0"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    endpoint = proc.stdout.readline().strip().split(": ", 1)[1]
    rows = []
    try:
        for mode in ("point", "scan"):
            runs = [over_ipp(endpoint, proc.pid, plan, mode) for _ in range(args.repeat)]
            alone = min(simulator_alone(plan, mode) for _ in range(args.repeat))
            n = runs[0]["n"]
            wall, driver = (min(r[k] for r in runs) / n for k in ("wall", "driver"))
            server = min(r["server"] for r in runs) / n
            added = driver / (alone / n)
            rows.append([f"{mode} ({'PtMeas' if mode == 'point' else 'ScanOnCurve'})", str(n),
                         f"{1 / wall:,.0f}", f"{wall * 1e3:.3f}", f"{alone / n * 1e3:.3f}",
                         f"{server * 1e3:.3f}", f"{driver * 1e3:.3f}", f"{driver / wall:.1%}",
                         f"{added:.1%}: {'met' if added < 0.05 else 'missed'}"])
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=20)
    assert all(np.isfinite([float(r[3]) for r in rows]))
    write_table(
        "ipp", "I++ DME: the 17 x 31 contact-line plan over TCP (simulator without motion "
        "delays)",
        ["mode", "points", "points/s", "wall ms/point", "simulator alone, CPU ms/point",
         "server process CPU ms/point", "driver CPU ms/point", "driver share of wall",
         "driver adds to the simulator (goal < 5 %)"], rows)


if __name__ == "__main__":
    main()
