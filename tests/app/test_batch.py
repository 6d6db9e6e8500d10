"""``toothscan reprocess --all`` on Dask (docs/plant.md): a LocalCluster of two workers on
127.0.0.1, and a separately started ``dask scheduler`` + ``dask worker``; the batch's files
equal ``reprocess RUN`` of each run (the model byte for byte, the summary but for its
timings); up-to-date runs are skipped, ``--force``
redoes them; a worker killed mid-task has its task run again and nothing partial is kept;
an unreachable scheduler is one line, exit 2, nothing written."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.acquisition.helpers import ROOT, cli, sim_url
from tests.pgcluster import free_port
from toothscan.acquisition.store import RunStore
from toothscan.geometry.plan import ScanPlan
from toothscan.instruments import connect_instrument
from toothscan.run import run_scan

pytestmark = pytest.mark.slow
DASK = Path(sys.executable).parent / "dask"
START_TIMEOUT_S = 60


def stored_runs(target: str, plan_path: Path, design_path: Path, seeds: range) -> list[str]:
    """Scans of sim:// (noise seeds ``seeds``) into the store ``target``."""
    plan = ScanPlan.load(plan_path)
    with RunStore(target) as store:
        return [run_scan(plan, connect_instrument(sim_url(design_path, accel=0, seed=seed)),
                         store, progress=False).run_id for seed in seeds]


def one_by_one(capsys, target: str, run_ids: list[str], out: Path) -> dict[str, tuple]:
    """``reprocess RUN`` of each run: run id -> :func:`_pair` of its files."""
    files = {}
    for run_id in run_ids:
        code, _, err = cli(capsys, "reprocess", run_id, "--db", target, "-o",
                           str(out / run_id))
        assert code == 0, err
        files[run_id] = _pair(out / run_id)
    return files


def _pair(folder: Path) -> tuple[bytes, object]:
    """The bytes of model.json, and summary.json without its timings (``time*`` keys: how
    long the fit took, which differs from process to process)."""
    return ((folder / "model.json").read_bytes(),
            _untimed(json.loads((folder / "summary.json").read_text())))


def _untimed(value: object) -> object:
    if isinstance(value, dict):
        return {k: _untimed(v) for k, v in value.items() if not k.startswith("time")}
    if isinstance(value, list):
        return [_untimed(v) for v in value]
    return value


def _results(target: str) -> list[tuple[str, str]]:
    with RunStore(target, create=False) as store:
        return [tuple(r) for r in store.db.query(
            "SELECT r.run_id, x.version FROM results x JOIN runs r ON r.id = x.run"
            " ORDER BY r.run_id")]


@pytest.fixture
def runs(store_target, sim_plan, design_path) -> tuple[str, list[str]]:
    return store_target, stored_runs(store_target, sim_plan, design_path, range(1, 4))


def test_local_cluster_matches_reprocess_and_skips_what_is_up_to_date(runs, tmp_path, capsys,
                                                                      sim_plan, design_path):
    target, run_ids = runs
    out = tmp_path / "batch"
    out.mkdir()
    code, text, err = cli(capsys, "reprocess", "--all", "--db", target, "--workers", "2",
                          "-o", str(out))
    assert code == 0, err
    assert "3 complete runs, 0 up to date, 3 to reprocess" in text
    assert text.count("] 20") == 3 and "done: 3 reprocessed" in text  # a line per run
    reference = one_by_one(capsys, target, run_ids, tmp_path / "one")
    assert {r: _pair(out / r) for r in run_ids} == reference
    results = _results(target)
    assert [r for r, _ in results] == sorted(run_ids) and len({v for _, v in results}) == 1
    with RunStore(target, create=False) as store:
        (parts,), = store.db.query("SELECT parts FROM results x JOIN runs r ON r.id = x.run"
                                   " WHERE r.run_id = ?", (run_ids[0],))
    assert json.loads(parts)[0]["model_json"].encode() == reference[run_ids[0]][0]

    code, text, _ = cli(capsys, "reprocess", "--all", "--db", target, "--workers", "2",
                        "-o", str(out))
    assert code == 0 and "3 up to date, 0 to reprocess" in text
    new = stored_runs(target, sim_plan, design_path, range(7, 8))
    code, text, _ = cli(capsys, "reprocess", "--all", "--db", target, "--workers", "1",
                        "-o", str(out))
    assert code == 0 and "4 complete runs, 3 up to date, 1 to reprocess" in text
    assert new[0] in text and (out / new[0] / "model.json").exists()
    before = (out / run_ids[0] / "result.json").stat().st_mtime_ns
    code, text, _ = cli(capsys, "reprocess", "--all", "--db", target, "--workers", "2",
                        "-o", str(out), "--force")
    assert code == 0 and "done: 4 reprocessed" in text
    assert (out / run_ids[0] / "result.json").stat().st_mtime_ns > before
    assert _pair(out / run_ids[0]) == reference[run_ids[0]]
    assert len(_results(target)) == 4  # replaced, not added


class DaskProcesses:
    """A ``dask scheduler`` and its ``dask worker`` processes on 127.0.0.1 (each in its own
    process group, killed at the end); the scheduler stops by itself when idle."""

    def __init__(self, tmp_path: Path) -> None:
        self.port = free_port()
        self.address = f"tcp://127.0.0.1:{self.port}"
        self.tmp = tmp_path
        self.procs: list[subprocess.Popen] = []
        self._start("scheduler", [str(DASK), "scheduler", "--host", "127.0.0.1", "--port",
                                  str(self.port), "--no-dashboard", "--idle-timeout", "300"])

    def _start(self, name: str, argv: list[str]) -> subprocess.Popen:
        log = open(self.tmp / f"{name}-{len(self.procs)}.log", "w")  # noqa: SIM115
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, env=env,
                                cwd=self.tmp, start_new_session=True)
        log.close()
        self.procs.append(proc)
        return proc

    def add_worker(self) -> None:
        self._start("worker", [str(DASK), "worker", self.address, "--host", "127.0.0.1",
                               "--nworkers", "1", "--nthreads", "1", "--no-dashboard",
                               "--death-timeout", "60"])

    def client(self):
        from distributed import Client

        return Client(self.address, timeout=START_TIMEOUT_S)

    def stop(self) -> None:
        for proc in self.procs:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=30)


@pytest.fixture
def dask_processes(tmp_path):
    processes = DaskProcesses(tmp_path)
    yield processes
    processes.stop()


def test_a_separate_scheduler_and_worker_match_reprocess(dask_processes, pg_url, sim_plan,
                                                         design_path, tmp_path, capsys):
    run_ids = stored_runs(pg_url, sim_plan, design_path, range(1, 3))
    dask_processes.add_worker()
    with dask_processes.client() as client:
        client.wait_for_workers(1, timeout=START_TIMEOUT_S)
    out = tmp_path / "batch"
    out.mkdir()
    code, text, err = cli(capsys, "reprocess", "--all", "--db", pg_url, "--scheduler",
                          dask_processes.address, "-o", str(out))
    assert code == 0 and "done: 2 reprocessed" in text, err
    reference = one_by_one(capsys, pg_url, run_ids, tmp_path / "one")
    assert {r: _pair(out / r) for r in run_ids} == reference


def test_a_worker_killed_mid_task_has_its_task_run_again(dask_processes, pg_url, sim_plan,
                                                         design_path, tmp_path, capsys):
    """The worker process is killed while it holds a task; its nanny starts a new one and
    the scheduler gives it the task again. Every run ends with one result, equal to
    ``reprocess RUN``, and no temporary folder is left."""
    run_ids = stored_runs(pg_url, sim_plan, design_path, range(1, 5))
    dask_processes.add_worker()
    out = tmp_path / "batch"
    out.mkdir()
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    batch = subprocess.Popen([sys.executable, "-m", "toothscan.cli", "reprocess", "--all",
                              "--db", pg_url, "--scheduler", dask_processes.address, "-o",
                              str(out)], env=env, cwd=ROOT, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    killed = None
    try:
        with dask_processes.client() as client:
            client.wait_for_workers(1, timeout=START_TIMEOUT_S)
            deadline = time.monotonic() + START_TIMEOUT_S
            while killed is None and time.monotonic() < deadline and batch.poll() is None:
                busy = [w for w, keys in client.processing().items() if keys]
                if busy:
                    killed = client.run(os.getpid, workers=busy[:1])[busy[0]]
                    os.kill(killed, signal.SIGKILL)
                time.sleep(0.05)
        text, err = batch.communicate(timeout=240)
    finally:
        if batch.poll() is None:
            batch.kill()
    assert killed is not None, "no task was seen running"
    logs = "".join(p.read_text() for p in tmp_path.glob("worker-*.log"))
    assert f"Worker process {killed} was killed by signal 9" in logs
    assert batch.returncode == 0, err
    assert "done: 4 reprocessed" in text and "failed" not in text.split("done:")[0]
    assert [r for r, _ in _results(pg_url)] == sorted(run_ids)
    reference = one_by_one(capsys, pg_url, run_ids, tmp_path / "one")
    assert {r: _pair(out / r) for r in run_ids} == reference
    assert not list(out.glob(".*"))


def test_an_unreachable_scheduler_is_one_line_and_writes_nothing(runs, tmp_path, capsys):
    target, _ = runs
    out = tmp_path / "never"
    code, _, err = cli(capsys, "reprocess", "--all", "--db", target, "--scheduler",
                       f"tcp://127.0.0.1:{free_port()}", "-o", str(out))
    assert code == 2 and "cannot reach the Dask scheduler" in err
    assert len(err.strip().splitlines()) == 1
    assert not out.exists() and _results(target) == []


@pytest.mark.parametrize("module, args, message", [
    ("distributed", ("reprocess", "--all", "--db", "{sqlite}", "-o", "{out}"),
     "reprocess --all needs dask.distributed, which is not installed"),
    ("psycopg", ("runs", "--db", "postgresql://u@127.0.0.1:1/x"),
     "a PostgreSQL run store needs psycopg 3, which is not installed"),
])
def test_without_the_plant_extra_one_line_names_it(tmp_path, module, args, message):
    """The core works without psycopg and Dask; what needs one says so (exit 2)."""
    blocked = tmp_path / "blocked" / module
    blocked.mkdir(parents=True)
    (blocked / "__init__.py").write_text("raise ImportError('not installed here')\n")
    db = tmp_path / "runs.db"
    env = {**os.environ, "PYTHONPATH": f"{blocked.parent}{os.pathsep}{ROOT}"}
    made = subprocess.run([sys.executable, "-m", "toothscan.cli", "db", "init", "--db",
                           str(db)], env=env, capture_output=True, text=True, timeout=60)
    assert made.returncode == 0, made.stderr  # SQLite needs neither
    argv = [a.format(sqlite=db, out=tmp_path) for a in args]
    proc = subprocess.run([sys.executable, "-m", "toothscan.cli", *argv], env=env,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and message in proc.stderr, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
