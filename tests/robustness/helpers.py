"""Helpers of the robustness suite: the CLI in process and in a subprocess, and the checks
every case makes."""

from __future__ import annotations

import contextlib
import io
import os
import sqlite3
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def cli(*args: str) -> tuple[int, str, str]:
    """Run the toothscan command line in this process: (exit code, stdout, stderr). An
    exception the command line does not turn into an exit code propagates (the test fails
    with the traceback the user would have seen)."""
    from toothscan.cli import run

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = run(list(args))
    return code, out.getvalue(), err.getvalue()


def toothscan(*args: str, timeout: float = 60, **kw) -> subprocess.CompletedProcess:
    """Run the toothscan command line in a subprocess."""
    env = {**os.environ, **kw.pop("env", {})}
    return subprocess.run([sys.executable, "-m", "toothscan.cli", *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout, **kw)


def errors(err: str) -> list[str]:
    """The lines of stderr other than the run announcement."""
    return [line for line in err.splitlines()
            if line.strip() and not (line.startswith("toothscan: run ") and
                                     line.endswith(" started"))]


def assert_refused(result: tuple[int, str, str], code: int, *needles: str) -> str:
    """Exit ``code``, exactly one line on stderr (``toothscan: error: ...``) holding every
    needle, no traceback; returns the line."""
    got, _, err = result
    lines = errors(err)
    assert got == code, f"exit {got}, expected {code}: {err}"
    assert "Traceback" not in err, err
    assert len(lines) == 1, f"expected one line on stderr, got {lines}"
    line = lines[0]
    assert line.startswith("toothscan: "), line
    for needle in needles:
        assert needle in line, f"{needle!r} not in {line!r}"
    return line


def store_runs(db: Path) -> dict[str, int]:
    """run id -> committed samples of every run in a store (read with sqlite3 directly)."""
    with contextlib.closing(sqlite3.connect(db, timeout=10)) as con:
        rows = con.execute(
            "SELECT r.run_id, coalesce(sum(a.n_samples), 0) FROM runs r LEFT JOIN attempts a"
            " ON a.run = r.id AND a.status = 'committed' GROUP BY r.id").fetchall()
    return dict(rows)


def assert_still_lists(db: Path, good: dict[str, int]) -> None:
    """``toothscan runs`` succeeds and lists every good run, and the store holds them (with
    their samples) and nothing else."""
    code, out, err = cli("runs", "--db", str(db))
    assert code == 0, err
    for run_id in good:
        assert run_id in out, f"{run_id} missing from `toothscan runs`"
    assert store_runs(db) == good
