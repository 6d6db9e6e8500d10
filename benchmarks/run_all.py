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
    parts = ["# Benchmark results", "", "Written by `make bench` (benchmarks/run_all.py).", "",
             *describe_machine(), "", "| benchmark | status | wall time |", "|---|---|---|",
             *status, ""]
    for table in sorted(OUT.glob("*.md")):
        parts += [table.read_text(), ""]
    (HERE / "RESULTS.md").write_text("\n".join(parts))
    print(f"wrote {HERE / 'RESULTS.md'}")
    return 0 if all("| ok |" in s for s in status) else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
