"""The command line as a user meets it: whole processes, wall time and peak memory.

``toothscan --help``, ``runs`` and ``show`` of a store, and ``toothscan reconstruct`` of a
17 x 31 points CSV (the measure lines of the demo's run, 527 points) with its report. Each
row is the median of 5 runs of a fresh process (``/usr/bin/time``-style figures from
``os.wait4``). Goals: --help, runs and show < 0.3 s; reconstruct < 1.0 s.
Writes benchmarks/out/shell.md.
"""

from __future__ import annotations

import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _table import write_table

TOOTHSCAN = [str(Path(sys.executable).with_name("toothscan"))]
REPEAT = 5
GOALS = {"--help": 0.3, "runs": 0.3, "show": 0.3, "reconstruct 17 x 31 + report": 1.0}


def timed(args: list[str], cwd: Path) -> tuple[float, float]:
    """Wall time (s) and peak RSS (MB) of one process."""
    start = time.perf_counter()
    proc = subprocess.Popen(TOOTHSCAN + args, cwd=cwd, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - start
    err = proc.stderr.read().decode() if proc.stderr else ""
    if status != 0:
        raise SystemExit(f"toothscan {' '.join(args)} failed: {err}")
    return wall, usage.ru_maxrss / 1024


def prepare(work: Path) -> tuple[str, Path]:
    """A store with one simulated 17 + 4 line run, and its 17 measure lines as CSV."""
    subprocess.run(TOOTHSCAN + ["demo", "-o", str(work / "demo")], check=True,
                   stdout=subprocess.DEVNULL)
    db = work / "demo" / "runs.db"
    from toothscan.acquisition.store import RunStore

    with RunStore(db, create=False) as store:
        run_id = store.runs()[0]["run_id"]
    full, csv = work / "all.csv", work / "points.csv"
    subprocess.run(TOOTHSCAN + ["export", run_id, "--db", str(db), "--format", "csv", "-o",
                                str(full)], check=True, stdout=subprocess.DEVNULL)
    rows = full.read_text().splitlines()  # '# key,value' lines, the header, then the rows
    kept = [r for r in rows if not r.endswith(",validation")]
    csv.write_text("\n".join(kept) + "\n")
    assert sum(not r.startswith("#") for r in kept) == 1 + 17 * 31
    return run_id, csv


def main() -> None:
    from toothscan.examples import example

    work = Path(tempfile.mkdtemp(prefix="bench-shell-"))
    try:
        run_id, csv = prepare(work)
        db = str(work / "demo" / "runs.db")
        design = str(example("hypoid-6x37.toml"))
        cases = {
            "--help": ["--help"],
            "runs": ["runs", "--db", db],
            "show": ["show", run_id, "--db", db],
            "reconstruct 17 x 31 + report": ["reconstruct", str(csv), "--probe-radius", "1",
                                             "--design", design, "-o", str(work / "rc")],
        }
        rows = []
        for name, args in cases.items():
            runs = [timed(args, work) for _ in range(REPEAT)]
            wall = statistics.median(w for w, _ in runs)
            peak = max(m for _, m in runs)
            goal = GOALS[name]
            rows.append([name, f"{wall:.2f}", f"{min(w for w, _ in runs):.2f}",
                         f"{peak:.0f}", f"< {goal} s", "met" if wall < goal else "MISSED"])
    finally:
        shutil.rmtree(work, ignore_errors=True)
    write_table("shell", f"Command line, whole processes (median of {REPEAT})",
                ["command", "median s", "best s", "peak RSS MB", "goal", "status"], rows)


if __name__ == "__main__":
    main()
