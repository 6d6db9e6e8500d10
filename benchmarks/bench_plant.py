"""Plant benchmark (docs/plant.md): batch reprocessing on Dask and the PostgreSQL run store.

1. Reprocessing: N runs (default 200) of the source paper's 17 x 31 contact-line plan of the
   example hypoid gear, scanned on sim:// (a noise seed each) into a PostgreSQL store on a
   throwaway server (tests/pgcluster.py, fsync on), reprocessed with ``run_batch`` (what
   ``toothscan reprocess --all`` runs: one Dask task per run, each result written to OUTDIR
   and to the store's results table) on a LocalCluster of 1 and of 2 single-threaded worker
   processes on 127.0.0.1. The workers are started and warmed (imports) before the clock
   starts; that start-up is shown on its own. Goal: speed-up with 2 workers >= 1.7. Per-run
   cost: the batch wall time with 1 worker / N, and the median time a task took. The
   machine's 1-minute load average at the end of each batch is shown beside it: the cores
   are shared, and other work on them lowers the speed-up.
2. Store write rate: the store alone fed synthetic ``samples`` documents (256 per batch,
   1000 per line, one commit per line, 100 lines per writer) by 1 and by 4 writer processes
   at once, each its own run, into one store: PostgreSQL (same server) beside SQLite (WAL,
   synchronous NORMAL). Rate: all samples / (last writer's end - first writer's start).
3. Bytes per run: the PostgreSQL database's growth per stored run (runs, samples, plan) and
   per result, for the sizing estimate in docs/plant.md.

Run: ``.venv/bin/python benchmarks/bench_plant.py [N]``; writes benchmarks/out/plant.md.
"""

from __future__ import annotations

import multiprocessing
import os
import re
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from _table import write_table  # noqa: E402
from bench_acquisition import write_synthetic_run  # noqa: E402

from tests import pgcluster  # noqa: E402
from toothscan.acquisition.store import RunStore  # noqa: E402
from toothscan.batch import BatchOptions, dask_client, run_batch  # noqa: E402
from toothscan.geometry.design import load_design  # noqa: E402
from toothscan.geometry.planning import contact_line_plan  # noqa: E402
from toothscan.instruments import connect_instrument  # noqa: E402
from toothscan.run import run_scan  # noqa: E402

DESIGN = ROOT / "examples" / "hypoid-6x37.toml"
N_RUNS = 200
WRITERS = (1, 4)
LINES, PER_LINE, BATCH = 100, 1000, 256
TASK_TIME = re.compile(r"\(([0-9.]+) s on ")


def store_runs(url: str, n: int) -> list[str]:
    """``n`` scans of the 17 x 31 plan on sim:// into the store."""
    plan = contact_line_plan(load_design(DESIGN), "convex", lines=17, points=31)
    with RunStore(url) as store:
        return [run_scan(plan, connect_instrument(f"sim://?design={DESIGN}&seed={k}&accel=0"),
                         store, progress=False).run_id for k in range(n)]


def reprocess(url: str, run_ids: list[str], workers: int, outdir: Path) -> dict[str, float]:
    """One batch of every run on ``workers`` workers: start-up, wall, median task time."""
    lines: list[str] = []
    t0 = time.perf_counter()
    with dask_client(workers) as client, RunStore(url, create=False) as store:
        client.run(_warm)
        started = time.perf_counter() - t0
        summary = run_batch(store, url, run_ids, BatchOptions(), outdir, client, lines.append)
    assert not summary.failed, summary.failed[:3]
    assert len(summary.done) == len(run_ids)
    tasks = [float(m.group(1)) for m in map(TASK_TIME.search, lines) if m]  # progress lines
    return {"startup": started, "wall": summary.seconds, "task": statistics.median(tasks),
            "load": os.getloadavg()[0]}


def _warm() -> None:
    """What a task imports, loaded before the clock starts."""
    import toothscan.rebuild  # noqa: F401
    import toothscan.report  # noqa: F401
    from toothscan.batch import reconstruction_version

    reconstruction_version("")


def _write_run(target: str, run_id: str) -> tuple[float, float, int]:
    """One writer: a run of synthetic samples; (start, end) in s since 1970, samples."""
    with RunStore(target) as store:
        t0 = time.time()
        seq = write_synthetic_run(store, run_id, LINES, PER_LINE, BATCH)
    return t0, time.time(), seq


def write_rate(target: str, writers: int, tag: str) -> float:
    """Samples per second that ``writers`` processes at once write into one store."""
    RunStore(target).close()  # the schema exists before the writers race
    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(writers) as pool:
        spans = pool.starmap(_write_run, [(target, f"bench-{tag}-{writers}-{k}")
                                          for k in range(writers)])
    return sum(n for _, _, n in spans) / (max(e for _, e, _ in spans) -
                                          min(s for s, _, _ in spans))


def database_bytes(cluster: pgcluster.Cluster, name: str) -> int:
    import psycopg

    with psycopg.connect(cluster.url(name), autocommit=True) as conn:
        conn.execute("VACUUM ANALYZE")
        return conn.execute("SELECT pg_database_size(current_database())").fetchone()[0]


def main(n_runs: int) -> None:
    cluster = pgcluster.start_cluster(durable=True)
    try:
        runs_db = cluster.create_database()
        url = cluster.url(runs_db)
        empty = database_bytes(cluster, runs_db)
        t0 = time.perf_counter()
        run_ids = store_runs(url, n_runs)
        scan_s = time.perf_counter() - t0
        stored = database_bytes(cluster, runs_db)
        batches = {}
        with tempfile.TemporaryDirectory() as tmp:
            for workers in (1, 2):
                out = Path(tmp) / f"w{workers}"
                out.mkdir()
                batches[workers] = reprocess(url, run_ids, workers, out)
            with RunStore(url, create=False) as store:
                (n_results,), = store.db.query("SELECT count(*) FROM results")
        with_results = database_bytes(cluster, runs_db)
        rates = {}
        with tempfile.TemporaryDirectory() as tmp:
            for writers in WRITERS:
                rates["PostgreSQL", writers] = write_rate(
                    cluster.url(cluster.create_database()), writers, "pg")
                rates["SQLite", writers] = write_rate(str(Path(tmp) / f"w{writers}.db"),
                                                      writers, "sqlite")
    finally:
        cluster.stop()
    one, two = batches[1], batches[2]
    speedup = one["wall"] / two["wall"]
    per_run = one["wall"] / n_runs
    rows = [
        [f"reprocess {n_runs} runs, 1 worker", f"{one['wall']:.1f} s",
         f"{n_runs / one['wall']:.2f} runs/s",
         f"start-up {one['startup']:.1f} s; median task {one['task']:.2f} s; load "
         f"{one['load']:.1f}", ""],
        [f"reprocess {n_runs} runs, 2 workers", f"{two['wall']:.1f} s",
         f"{n_runs / two['wall']:.2f} runs/s",
         f"start-up {two['startup']:.1f} s; median task {two['task']:.2f} s; load "
         f"{two['load']:.1f}",
         f"speed-up {speedup:.2f}: >= 1.7 " + ("met" if speedup >= 1.7 else "missed")],
        ["per-run cost (1 worker, wall / runs)", f"{per_run:.2f} s", "", "", ""],
        [f"scan {n_runs} runs into the store (sim://, accel=0)", f"{scan_s:.1f} s", "", "", ""],
        ["store bytes per run (17 x 31, PostgreSQL)", f"{(stored - empty) / n_runs:,.0f} B",
         "", "", ""],
        ["store bytes per result (PostgreSQL)",
         f"{(with_results - stored) / max(n_results, 1):,.0f} B", "", "", ""],
    ]
    for (backend, writers), rate in rates.items():
        rows.append([f"store write rate, {backend}, {writers} writer{'s' * (writers > 1)}",
                     "", f"{rate:,.0f} samples/s", "", ""])
    write_table("plant", f"Plant: reprocessing on Dask ({n_runs} runs) and the PostgreSQL "
                "store", ["measurement", "wall", "rate", "note", "goal"], rows)


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else N_RUNS)
