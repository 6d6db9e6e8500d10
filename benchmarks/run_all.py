"""Run every benchmark and gather their tables into benchmarks/RESULTS.md.

Each ``bench_*.py`` prints its table and saves it to ``benchmarks/out/NAME.md`` with each
figure beside its goal; this script runs them one after another (so they do not compete for
the two cores) and writes the machine's description above the tables.
Run: make bench   (or .venv/bin/python benchmarks/run_all.py [NAME ...])
"""

from __future__ import annotations

import datetime
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

from toothscan.geometry.files import write_text

HERE = Path(__file__).resolve().parent
OUT = HERE / "out"
TIMEOUT_S = 900


def describe_machine() -> list[str]:
    import numpy
    import scipy

    cpu = platform.processor() or platform.machine()
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        for line in cpuinfo.read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    mem = ""
    meminfo = Path("/proc/meminfo")
    if meminfo.exists():
        kb = int(meminfo.read_text().split()[1])
        mem = f", {kb / 2**20:.0f} GiB memory"
    return [
        f"- date: {datetime.datetime.now(datetime.UTC):%Y-%m-%d %H:%M} UTC",
        f"- machine: {cpu}, {os.cpu_count()} cores{mem}",
        f"- system: {platform.system()} {platform.release()}",
        f"- Python {platform.python_version()}, numpy {numpy.__version__}, "
        f"scipy {scipy.__version__}",
    ]


def read_tables(path: Path) -> list[tuple[list[str], list[list[str]]]]:
    """Markdown tables of one result file: (header, rows) each."""
    tables: list[tuple[list[str], list[list[str]]]] = []
    block: list[list[str]] = []
    for line in [*path.read_text().splitlines(), ""]:
        if line.startswith("|"):
            block.append([c.strip() for c in line.strip().strip("|").split("|")])
        elif block:
            if len(block) > 2:
                tables.append((block[0], block[2:]))
            block = []
    return tables


def cell(name: str, row: dict[str, str], column: str) -> str:
    """The cell of the first row (in any table of out/NAME.md) matching ``row``, or '?'."""
    path = OUT / f"{name}.md"
    if not path.exists():
        return "?"
    for header, rows in read_tables(path):
        if column not in header or not all(k in header for k in row):
            continue
        for r in rows:
            if len(r) == len(header) and all(r[header.index(k)].startswith(v)
                                             for k, v in row.items()):
                return r[header.index(column)]
    return "?"


# goal, where the figure stands (result file, row, column)
GOALS = [
    ("17 x 31 contact-line plan < 0.5 s (hypoid 6x37)", "geometry",
     {"design": "hypoid", "what": "contact-line plan"}, "time"),
    ("10^6 flank points < 5 s (Formate gear)", "geometry",
     {"design": "hypoid", "size": "1,000,000"}, "time"),
    ("10^6 flank points < 5 s (generated gear)", "geometry",
     {"design": "spiral", "size": "1,000,000"}, "time"),
    ("serial: >= 80 % of line bytes are sample payload (115200 baud)", "transport",
     {"measure": "measured"}, "value"),
    ("serial: the driver keeps up with the paced line (line use)", "transport",
     {"transport": "serial, pty, paced"}, "line use"),
    (">= 5,000 samples/s over Modbus TCP (streaming)", "transport",
     {"transport": "Modbus TCP"}, "stream samples/s"),
    ("Modbus TCP end to end (incl. the simulator's own contact computation)", "transport",
     {"transport": "Modbus TCP"}, "end-to-end samples/s"),
    ("engine + store add < 5 % (direct: recorded batches replayed)", "acquisition",
     {"measurement": "engine + store alone"}, "goal"),
    ("engine + store add < 5 % (difference of two scans)", "acquisition",
     {"measurement": "added by engine + store (NORMAL"}, "wall"),
    ("store >= 100,000 samples/s", "acquisition", {"measurement": "store write rate"}, "rate"),
    ("reconstruction, paper scale 17 x 31 < 0.2 s", "reconstruct_speed",
     {"points": "527"}, "time s"),
    ("reconstruction, paper scale 17 x 31: model fit < 0.1 s", "reconstruct_speed",
     {"points": "527"}, "fit s"),
    ("reconstruction, 10^5 points < 5 s", "reconstruct_speed", {"points": "100,000"}, "time s"),
    ("reconstruction, 10^6 points < 60 s", "reconstruct_speed", {"points": "1,000,000"},
     "time s"),
    ("reconstruction, 10^6 points < 4 GB (peak RSS, GB)", "reconstruct_speed",
     {"points": "1,000,000"}, "peak RSS GB"),
    ("toothscan --help < 0.3 s (whole process, median)", "shell", {"command": "--help"},
     "median s"),
    ("toothscan runs < 0.3 s", "shell", {"command": "runs"}, "median s"),
    ("toothscan show < 0.3 s", "shell", {"command": "show"}, "median s"),
    ("toothscan reconstruct of a 17 x 31 CSV with its report < 1.0 s", "shell",
     {"command": "reconstruct"}, "median s"),
    ("I++ DME, point mode: the driver adds < 5 % to the simulator's time per point", "ipp",
     {"mode": "point"}, "driver adds to the simulator (goal < 5 %)"),
    ("I++ DME, scan mode: the driver adds < 5 % to the simulator's time per point", "ipp",
     {"mode": "scan"}, "driver adds to the simulator (goal < 5 %)"),
    ("severe: mean normal error at validation lines <= 0.7 µm", "reconstruct_accuracy",
     {"scenario": "severe", "method": "toothscan"}, "mean normal"),
    ("severe: max normal error at validation lines <= 2 µm", "reconstruct_accuracy",
     {"scenario": "severe", "method": "toothscan"}, "max normal"),
    ("closed loop, gear: form after <= 10 % of before (worst of 20 seeds)", "correction_worst",
     {"member": "gear", "scenario": "new"}, "after/before"),
    ("closed loop, gear: form after < 0.5 µm RMS (worst of 20 seeds)", "correction_worst",
     {"member": "gear", "scenario": "new"}, "after RMS µm"),
    ("closed loop, pinion: form after <= 10 % of before (worst of 20 seeds)",
     "correction_worst", {"member": "pinion", "scenario": "new"}, "after/before"),
    ("closed loop, pinion: form after < 0.5 µm RMS (worst of 20 seeds)", "correction_worst",
     {"member": "pinion", "scenario": "new"}, "after RMS µm"),
    ("closed loop, severe wear: form after <= 10 % of before (gear, worst)",
     "correction_worst", {"member": "gear", "scenario": "severe"}, "after/before"),
    ("closed loop, severe wear: form after <= 10 % of before (pinion, worst)",
     "correction_worst", {"member": "pinion", "scenario": "severe"}, "after/before"),
    ("sensitivity matrix, 10 variables, 17 x 31 points, + solve < 2 s (pinion)",
     "correction_speed", {"member": "pinion", "what": "matrix + solve"}, "time s"),
    ("new: every form term within 0.1 µm of the simulator's (worst error / bound <= 1)",
     "reconstruct_form_terms", {"scenario": "new"}, "worst error / bound"),
    ("mild: every form term within 20 % or 0.2 µm", "reconstruct_form_terms",
     {"scenario": "mild"}, "worst error / bound"),
    ("severe: every form term within 20 % or 0.2 µm", "reconstruct_form_terms",
     {"scenario": "severe"}, "worst error / bound"),
    ("pitted: every form term within 20 % or 0.2 µm", "reconstruct_form_terms",
     {"scenario": "pitted"}, "worst error / bound"),
    ("mild: vs true flank, mean <= 0.15, max <= 0.5 µm (5 seeds)", "reconstruct_accuracy",
     {"scenario": "mild", "method": "toothscan"}, "goal"),
    ("severe: vs true flank, mean <= 0.15, max <= 0.5 µm (5 seeds)", "reconstruct_accuracy",
     {"scenario": "severe", "method": "toothscan"}, "goal"),
    ("pitted: vs true flank no worse than the interpolating fit", "reconstruct_accuracy",
     {"scenario": "pitted", "method": "toothscan"}, "goal"),
    ("severe: dent centre within 0.3 µm of the true flank", "reconstruct_dents",
     {"scenario": "severe", "method": "toothscan"}, "goal"),
    ("severe: σ̂ within 15 % of σ = 0.1 µm", "reconstruct_noise",
     {"scenario": "severe", "σ": "0.1"}, "goal"),
    ("severe: σ̂ within 15 % of σ = 1.0 µm", "reconstruct_noise",
     {"scenario": "severe", "σ": "1.0"}, "goal"),
    ("severe: band covers the true flank at 90-98 % (σ 0.3 µm)", "reconstruct_noise",
     {"scenario": "severe", "σ": "0.3"}, "band coverage %"),
    ("reprocess 200 stored runs on Dask: 2 workers >= 1.7 x 1 worker", "plant",
     {"measurement": "reprocess 200 runs, 2 workers"}, "goal"),
    ("reprocess: per-run cost (17 x 31 run, 1 worker)", "plant",
     {"measurement": "per-run cost"}, "wall"),
    ("PostgreSQL store write rate, 1 writer (samples/s)", "plant",
     {"measurement": "store write rate, PostgreSQL, 1 writer"}, "rate"),
    ("PostgreSQL store write rate, 4 writers at once (samples/s)", "plant",
     {"measurement": "store write rate, PostgreSQL, 4 writers"}, "rate"),
    ("SQLite store write rate, 1 writer (samples/s), beside PostgreSQL's", "plant",
     {"measurement": "store write rate, SQLite, 1 writer"}, "rate"),
]


def goals_table() -> list[str]:
    rows = ["| goal | measured | table |", "|---|---|---|"]
    for goal, name, row, column in GOALS:
        rows.append(f"| {goal} | {cell(name, row, column)} | {name} |")
    return rows


def earlier_status(results: Path, status: list[str]) -> list[str]:
    """The status rows of ``results`` (a RESULTS.md written before) with those of the
    benchmarks run now put in their place: a partial run keeps the rest of the table."""
    rows = {}
    if results.exists():
        tables = read_tables(results)
        if tables and tables[0][0][0] == "benchmark":
            rows = {r[0]: f"| {' | '.join(r)} |" for r in tables[0][1]}
    rows.update({row.split("|")[1].strip(): row for row in status})
    return [rows[name] for name in sorted(rows)]


def main(names: list[str]) -> int:
    scripts = sorted(HERE.glob("bench_*.py"))
    if names:
        scripts = [s for s in scripts if s.stem.removeprefix("bench_") in names]
    OUT.mkdir(exist_ok=True)
    status = []
    for script in scripts:
        start = time.perf_counter()
        print(f"== {script.name}", flush=True)
        try:
            res = subprocess.run([sys.executable, str(script)], timeout=TIMEOUT_S)
            ok = "ok" if res.returncode == 0 else f"exit code {res.returncode}"
        except subprocess.TimeoutExpired:
            ok = f"timed out after {TIMEOUT_S} s"
        status.append(f"| {script.name} | {ok} | {time.perf_counter() - start:.0f} s |")
    status = earlier_status(HERE / "RESULTS.md", status) if names else status
    parts = ["# Benchmark results", "", "Written by `make bench` (benchmarks/run_all.py).", "",
             *describe_machine(), "", "| benchmark | status | wall time |", "|---|---|---|",
             *status, "", "## Goals", "", *goals_table(), ""]
    for table in sorted(OUT.glob("*.md")):
        parts += [table.read_text(), ""]
    write_text(HERE / "RESULTS.md", "\n".join(parts), "benchmark results")
    print(f"wrote {HERE / 'RESULTS.md'}")
    return 0 if all("| ok |" in s for s in status) else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
