"""Transport throughput: samples/s per transport against the wire limit, and the share of the
serial line's bytes that is sample payload.

Runs ``toothscan simulate`` (no motion delays, so the transport is the bottleneck) in a
subprocess and scans lines of targets on the gear's convex flank through each driver.
Serial "payload" = the base64 characters of the sample records (24 per sample); everything
else the instrument sends (tags, frame headers, CRCs, newlines, acknowledge/done replies of
the scan and of the target uploads) is overhead. Writes ``benchmarks/out/transport.md``.

    python benchmarks/bench_transport.py [--lines 8] [--targets 200]
"""

from __future__ import annotations

import argparse
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from toothscan.drivers import open_instrument
from toothscan.geometry.design import load_design
from toothscan.geometry.files import write_text
from toothscan.geometry.flank import nominal_flank

ROOT = Path(__file__).resolve().parents[1]
DESIGN = ROOT / "examples" / "hypoid-6x37.toml"
BAUD = 115200
CHARS_PER_SAMPLE = 24  # base64 of an 18-byte record
RECORD_BYTES = 18


def targets(lines: int, m: int) -> list[tuple[np.ndarray, np.ndarray]]:
    flank = nominal_flank(load_design(DESIGN), member="gear", side="convex")
    out = []
    for k in range(lines):
        p, n = flank.evaluate(np.full(m, -0.8 + 1.6 * k / max(lines - 1, 1)),
                              np.linspace(-0.8, 0.8, m))
        out.append((p + n, n))
    return out


def simulate(*args: str) -> tuple[subprocess.Popen, list[str]]:
    proc = subprocess.Popen([sys.executable, "-m", "toothscan.cli", "simulate", "--design",
                             str(DESIGN), "--accel", "0", *args], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    n = sum(a.startswith("--serial") or a.startswith("--modbus") for a in args)
    return proc, [proc.stdout.readline().strip().split(": ", 1)[1] for _ in range(n)]


def stop(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGINT)
    proc.wait(timeout=20)


def run(url: str, plan: list[tuple[np.ndarray, np.ndarray]]) -> dict[str, float]:
    """Scan every line; time the sample streams (from ScanLine to the last sample) and all."""
    stream = 0.0
    n = n_stream = 0
    with open_instrument(url) as inst:
        inst.home()
        t_all = time.perf_counter()
        for k, (c, a) in enumerate(plan):
            it = inst.scan_line(k, c, a)
            n += len(next(it))  # targets uploaded, first samples in: the stream runs
            t0 = time.perf_counter()
            rest = sum(len(b) for b in it)
            stream += time.perf_counter() - t0
            n += rest
            n_stream += rest
        total = time.perf_counter() - t_all
    return {"samples": n, "stream_sps": n_stream / stream, "total_s": total}


def sim_alone(plan: list[tuple[np.ndarray, np.ndarray]]) -> dict[str, float]:
    """The simulator's own cost (contact computation) per line: the end-to-end ceiling."""
    from toothscan.simulator.instrument import SimInstrument, Timing

    sim = SimInstrument(load_design(DESIGN), seed=0, timing=Timing(accel=None))
    sim.home()
    t0 = time.perf_counter()
    n = sum(len(list(sim.scan_samples(k, c, a))) for k, (c, a) in enumerate(plan))
    dt = time.perf_counter() - t0
    return {"samples": n, "stream_sps": n / dt, "total_s": dt}


def scan_reply_bytes(plan: list[tuple[np.ndarray, np.ndarray]]) -> tuple[int, int]:
    """(bytes, payload characters) the instrument sends in reply to the plan's ScanLine
    commands alone (acknowledge, sample frames, done), from the codec."""
    from toothscan.drivers import serial_codec as sc

    scan = payload = seq = 0
    for k, (c, _) in enumerate(plan):
        m = len(c)
        scan += len(sc.encode_frame(99999, "&"))
        for i in range(0, m, sc.MAX_SAMPLES_PER_FRAME):
            j = min(m, i + sc.MAX_SAMPLES_PER_FRAME)
            body = sc.samples_body(np.arange(seq + i, seq + j), np.arange(i, j), c[i:j])
            scan += len(sc.encode_frame(99999, body))
            payload += len(body) - 4
        scan += len(sc.encode_frame(99999, "% " + sc.call("Line", k, "done", m, seq,
                                                          seq + m - 1)))
        seq += m
    return scan, payload


def paced_serial(plan: list[tuple[np.ndarray, np.ndarray]]) -> tuple[dict[str, float], int, int]:
    """The serial protocol paced at BAUD over a pty, server in process so its byte counters
    can be read: (run figures, bytes sent by the instrument, payload characters sent)."""
    from toothscan.simulator.instrument import SimInstrument, Timing
    from toothscan.simulator.serve import SimServers

    sim = SimInstrument(load_design(DESIGN), seed=0, timing=Timing(accel=None))
    with SimServers(sim, baud=BAUD, pacing=True) as srv:
        path = srv.add_serial("pty")
        r = run(f"serial://{path}?baud={BAUD}", plan)
        return r, srv.serial[0].bytes_out, srv.serial[0].payload_out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lines", type=int, default=8)
    ap.add_argument("--targets", type=int, default=200)
    args = ap.parse_args()
    plan = targets(args.lines, args.targets)
    rows = []
    wire_sps = BAUD / 10 / CHARS_PER_SAMPLE

    rows.append(("simulator alone, in process (no transport)", sim_alone(plan), "-", "-"))
    r, sent, sent_payload = paced_serial(plan)
    scan, payload = scan_reply_bytes(plan)
    line_rate = r["stream_sps"] * scan / r["samples"]  # bytes/s on the line while streaming
    rows.append(("serial, pty, paced 115200 baud", r, f"{wire_sps:.0f} (payload only)",
                 f"{line_rate / (BAUD / 10):.1%}"))

    proc, (pty_path, sock) = simulate("--serial", "pty", "--serial", "socket://127.0.0.1:0",
                                      "--no-pacing")
    try:
        rows.append(("serial, pty, unpaced", run(f"serial://{pty_path}", plan), "-", "-"))
        rows.append(("serial, socket://, unpaced", run(sock, plan), "-", "-"))
    finally:
        stop(proc)

    proc, (tcp, rtu_sock, rtu_pty) = simulate(
        "--modbus-tcp", "127.0.0.1:0", "--modbus-rtu", "socket://127.0.0.1:0",
        "--modbus-rtu", "pty", "--baud", str(BAUD))
    try:
        rows.append(("Modbus TCP, loopback", run(f"modbus+tcp://{tcp}", plan), "-", "-"))
        rows.append(("Modbus RTU over TCP, loopback", run(f"modbus+rtu://{rtu_sock}", plan),
                     "-", "-"))
        rtu = run(f"modbus+rtu://{rtu_pty}?baud={BAUD}", plan)
        rows.append(("Modbus RTU, pty (unpaced)", rtu, "-", "-"))
    finally:
        stop(proc)

    lines = [
        f"# Transport throughput ({args.lines} lines x {args.targets} targets, simulator "
        "without motion delays)",
        "",
        "| transport | samples | stream samples/s | end-to-end samples/s | wire limit "
        "samples/s | line use |",
        "|---|---|---|---|---|---|",
    ]
    for name, r, limit, use in rows:
        lines.append(f"| {name} | {r['samples']} | {r['stream_sps']:.0f} | "
                     f"{r['samples'] / r['total_s']:.0f} | {limit} | {use} |")
    lines += [
        "",
        "Serial protocol, share of the instrument-to-host line bytes that is sample payload "
        "(base64 characters of the sample records):",
        "",
        "| measure | value |",
        "|---|---|",
        f"| measured: payload / all bytes the instrument sent in the paced run (Sync, "
        f"Identify, Home, target-upload replies, scans) | {sent_payload / sent:.1%} "
        f"({sent_payload} / {sent}) |",
        f"| payload / bytes of the ScanLine replies (codec) | {payload / scan:.1%} |",
        f"| raw record bytes / ScanLine reply bytes (base64 costs 25 %) | "
        f"{payload * RECORD_BYTES / CHARS_PER_SAMPLE / scan:.1%} |",
        "",
        "stream = from the first samples of a line to its last (target upload excluded); "
        "end-to-end includes homing once, target upload, command round trips and the "
        "simulator's contact computation (its own row: the ceiling of every end-to-end figure). "
        f"Wire limit: {BAUD} baud 8N1 = {BAUD // 10} bytes/s, {CHARS_PER_SAMPLE} payload "
        "characters per sample. Line use = bytes/s on the line during the streams / "
        f"{BAUD // 10}.",
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    out = ROOT / "benchmarks" / "out"
    out.mkdir(parents=True, exist_ok=True)
    write_text(out / "transport.md", text, "benchmark table")


if __name__ == "__main__":
    main()
