"""Progress of a scan: plain lines into a log when stdout is not a terminal, a readable bar
on an 80-column terminal, --quiet, --verbose and --log."""

from __future__ import annotations

import io
import re
import subprocess
import sys

import pytest
from rich.console import Console

from tests.acquisition.helpers import ScriptedInstrument, flat_plan
from toothscan.acquisition.store import RunStore
from toothscan.cli import run
from toothscan.examples import example
from toothscan.progress import ProgressDisplay
from toothscan.run import run_scan

LINE = re.compile(r"line (\d+)/(\d+) \(id \d+\): (\d+) samples \((\d+)/(\d+)\), [\d,]+ "
                  r"samples/s, \d+:\d\d:\d\d left")


@pytest.fixture(scope="module")
def plan(tmp_path_factory):
    path = tmp_path_factory.mktemp("progress") / "plan.json"
    assert run(["plan", str(example("hypoid-6x37.toml")), "--lines", "6", "--points", "9",
                "-o", str(path)]) == 0
    return path


def _scan(plan, db, *extra: str, stdout) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "toothscan.cli", "scan", "--plan", str(plan),
                           "--instrument", "sim://?accel=0", "--db", str(db), *extra],
                          stdout=stdout, stderr=subprocess.PIPE, text=True, timeout=120)


def test_scan_into_a_log_file_writes_one_progress_line_per_scan_line(plan, tmp_path):
    log = tmp_path / "log.txt"
    with open(log, "w") as fh:  # toothscan scan ... > log.txt
        proc = _scan(plan, tmp_path / "runs.db", stdout=fh)
    assert proc.returncode == 0, proc.stderr
    lines = log.read_text().splitlines()
    assert re.fullmatch(r"\d{8}T\d{6}-[0-9a-f]+", lines[0])  # the run id, first
    assert lines[-1].startswith("success: all 6 lines committed; 6 lines, 54 samples")
    progress = [LINE.fullmatch(text) for text in lines[1:-1]]
    assert len(progress) == 6 and all(progress)
    assert [(int(m[1]), int(m[2]), int(m[3]), int(m[4])) for m in progress] == [
        (k, 6, 9, 9 * k) for k in range(1, 7)]


def test_quiet_prints_no_progress_and_log_gets_it_all(plan, tmp_path):
    log = tmp_path / "scan.log"
    proc = _scan(plan, tmp_path / "runs.db", "--quiet", "--log", str(log),
                 stdout=subprocess.PIPE)
    assert proc.returncode == 0, proc.stderr
    run_id, summary = proc.stdout.splitlines()
    assert summary.startswith("success:")
    logged = log.read_text().splitlines()
    assert logged[0] == f"run {run_id} started"
    assert sum(bool(LINE.fullmatch(x)) for x in logged) == 6
    assert logged[-1] == f"run {run_id}: {summary}"


def test_verbose_names_faults_and_rescans(tmp_path, capsys):
    from toothscan.progress import PlainProgress

    out = io.StringIO()
    with RunStore(tmp_path / "runs.db") as store:
        run_scan(flat_plan(n_lines=3), ScriptedInstrument(timeouts={1: 1}), store,
                 subscribers=[PlainProgress(out, verbose=True)], progress=False, retry_delay=0)
    text = out.getvalue().splitlines()
    assert sum(bool(LINE.fullmatch(x)) for x in text) == 3
    assert any(x.startswith("fault on line 1: ") for x in text)
    assert "line 1: attempt 2" in text


def test_bar_is_readable_on_80_columns(tmp_path):
    screen = io.StringIO()
    display = ProgressDisplay(Console(file=screen, force_terminal=True, width=80))
    with RunStore(tmp_path / "runs.db") as store:
        run_scan(flat_plan(n_lines=4), ScriptedInstrument(), store, subscribers=[display],
                 progress=False)
    last = re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", screen.getvalue()).splitlines()[-1]
    assert "lines 4/4" in last and "samples 36/36" in last and len(last) <= 80
    bar = max(re.findall(r"[━╸╺]+", last), key=len)
    assert len(bar) >= 20, last
