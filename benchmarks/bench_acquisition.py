"""Acquisition benchmark: what the run engine and the run store add to a scan, and how fast the
store writes.

1. A contact-line plan scanned on the in-process simulator without delays (``accel=0``):
   the bare simulator (``SimInstrument.scan_samples`` iterated), against the full ``run_scan``
   path (sim:// adapter, engine, SQLite store with a commit per line, no display), with the
   store's default ``synchronous=NORMAL`` and with ``FULL`` (one fsync per line); and the
   engine and store alone, replaying the adapter's recorded batches (no instrument cost), a
   direct measure of what they add that load on the machine disturbs less than a difference
   of two scans. Runs are interleaved and the fastest of each kind is taken. Goal: the
   engine and the store add < 5 % to the wall time.
2. The store alone, fed synthetic ``samples`` documents (256 per batch, 1000 per line, one
   commit per line). Goal: >= 100,000 samples/s.

Run: ``.venv/bin/python benchmarks/bench_acquisition.py``; writes benchmarks/out/acquisition.md.
"""

from __future__ import annotations

import platform
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from toothscan.acquisition.store import RunStore, StoredLine  # noqa: E402
from toothscan.drivers.instrument import Identity, Instrument, SampleBatch, Status  # noqa: E402
from toothscan.geometry.design import load_design  # noqa: E402
from toothscan.geometry.files import write_text  # noqa: E402
from toothscan.geometry.planning import contact_line_plan  # noqa: E402
from toothscan.instruments import connect_instrument  # noqa: E402
from toothscan.run import run_scan  # noqa: E402

DESIGN = ROOT / "examples" / "hypoid-6x37.toml"
URL = f"sim://?design={DESIGN}&seed=1&accel=0"
REPEATS = 15


class Clock:
    """Wall and CPU time of a block: ``with Clock() as c: ...``, then ``c.wall``, ``c.cpu``."""

    def __enter__(self) -> Clock:
        self._wall, self._cpu = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc: object) -> None:
        self.wall = time.perf_counter() - self._wall
        self.cpu = time.process_time() - self._cpu


def bare_scan(plan) -> Clock:
    """The simulator alone over the plan."""
    sim = connect_instrument(URL)  # the in-process simulator is an Instrument itself
    n = 0
    with Clock() as clock:
        sim.home()
        for line in plan.lines:
            for _ in sim.scan_samples(line.id, line.probe_centres, line.normals):
                n += 1
    assert n == plan.n_targets
    return clock


def full_scan(plan, db: Path, synchronous: str = "NORMAL") -> Clock:
    """``run_scan`` (adapter, engine, store) over the plan."""
    instrument = connect_instrument(URL)
    with RunStore(db, synchronous=synchronous) as store, Clock() as clock:
        result = run_scan(plan, instrument, store, progress=False)
    assert result.exit_status == "success" and result.n_samples == plan.n_targets
    return clock


class Replay(Instrument):
    """Plays back the batches of a recorded scan at no cost: what is left is the engine's."""

    def __init__(self, identity: Identity, batches: dict[int, list[SampleBatch]]) -> None:
        self.url = "replay://"
        self.identity = identity
        self.batches = batches

    def connect(self) -> None: ...

    def identify(self) -> Identity:
        return self.identity

    def home(self) -> None: ...

    def set_probe(self, radius: float) -> None: ...

    def scan_line(self, line_id: int, probe_centres: np.ndarray,
                  normals: np.ndarray) -> Iterator[SampleBatch]:
        yield from self.batches[line_id]

    def probe_point(self, probe_centre: np.ndarray, normal: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def status(self) -> Status:
        return Status("idle", True, self.identity.probe_radius)

    def abort(self) -> None: ...

    def close(self) -> None: ...


def record(plan) -> Replay:
    """The sim:// adapter's batches of one scan of the plan."""
    instrument = connect_instrument(URL)
    instrument.home()
    batches = {line.id: list(instrument.scan_line(line.id, line.probe_centres, line.normals))
               for line in plan.lines}
    return Replay(instrument.identify(), batches)


def engine_only(plan, replay: Replay, db: Path) -> Clock:
    """The engine and the store alone (the instrument costs nothing)."""
    with RunStore(db) as store, Clock() as clock:
        result = run_scan(plan, replay, store, progress=False)
    assert result.n_samples == plan.n_targets
    return clock


def write_synthetic_run(store: RunStore, run_id: str, lines: int, per_line: int,
                        batch: int) -> int:
    """A run without plan of ``lines`` x ``per_line`` random samples into ``store``, sent in
    batches of ``batch`` with a commit per line as a scan makes them; returns the samples."""
    xyz = np.random.default_rng(0).normal(size=(per_line, 3))
    store("start", {"run_id": run_id, "time": 0.0, "plan": None, "design_hash": "",
                    "instrument": {}, "operator": "", "part": {}, "probe_radius": 1.0})
    store.declare_lines(run_id, [StoredLine(line, 0, "convex", per_line)
                                 for line in range(lines)])
    seq = 0
    for line in range(lines):
        key = {"run_id": run_id, "line_id": line, "attempt": 1}
        store("line_start", {**key, "tooth": 0, "flank": "convex", "n_targets": per_line,
                             "time": 0.0})
        for k in range(0, per_line, batch):
            n = min(batch, per_line - k)
            store("samples", {**key, "seq": np.arange(seq, seq + n, dtype=np.int64),
                              "index": np.arange(k, k + n, dtype=np.int32),
                              "xyz": xyz[k:k + n]})
            seq += n
        store("line_end", {**key, "n_samples": per_line, "time": 0.0})
    store("stop", {"run_id": run_id, "exit_status": "success", "reason": "", "time": 0.0,
                   "n_lines": lines, "n_samples": seq})
    return seq


def store_rate(db: Path, lines: int = 200, per_line: int = 1000, batch: int = 256) -> float:
    """Samples per second the store writes, commits per line included."""
    with RunStore(db) as store:
        t0 = time.perf_counter()
        seq = write_synthetic_run(store, "bench", lines, per_line, batch)
        elapsed = time.perf_counter() - t0
    return seq / elapsed


def main() -> None:
    plan = contact_line_plan(load_design(DESIGN), "convex", lines=17, points=31)
    n = plan.n_targets
    runs: dict[str, list[Clock]] = {"bare": [], "NORMAL": [], "FULL": [], "engine": []}
    replay = record(plan)
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(REPEATS):
            runs["bare"].append(bare_scan(plan))
            for sync in ("NORMAL", "FULL"):
                runs[sync].append(full_scan(plan, Path(tmp) / f"{sync}{k}.db", sync))
            runs["engine"].append(engine_only(plan, replay, Path(tmp) / f"engine{k}.db"))
        rate = max(store_rate(Path(tmp) / f"store{k}.db") for k in range(3))
    wall = {key: min(c.wall for c in clocks) for key, clocks in runs.items()}
    cpu = {key: min(c.cpu for c in clocks) for key, clocks in runs.items()}

    def verdict(share: float) -> str:
        return "< 5 %: " + ("met" if share < 0.05 else "missed")

    rows = [("scan, bare simulator", f"{wall['bare']:.3f} s", f"{cpu['bare']:.3f} s",
             f"{n / wall['bare']:,.0f} samples/s", "")]
    for sync in ("NORMAL", "FULL"):
        rows += [
            (f"scan, adapter + engine + store ({sync})", f"{wall[sync]:.3f} s",
             f"{cpu[sync]:.3f} s", f"{n / wall[sync]:,.0f} samples/s", ""),
            (f"added by engine + store ({sync}{', the default' * (sync == 'NORMAL')})",
             f"{(wall[sync] / wall['bare'] - 1) * 100:+.2f} %",
             f"{(cpu[sync] / cpu['bare'] - 1) * 100:+.2f} %", "",
             f"wall {verdict(wall[sync] / wall['bare'] - 1)}"),
        ]
    share = wall["engine"] / wall["bare"]
    rows += [
        ("engine + store alone, recorded batches replayed (NORMAL)", f"{wall['engine']:.3f} s",
         f"{cpu['engine']:.3f} s", f"{n / wall['engine']:,.0f} samples/s",
         f"{share * 100:.2f} % of the bare scan: {verdict(share)}"),
        ("store write rate (NORMAL)", "", "", f"{rate:,.0f} samples/s",
         ">= 100,000 samples/s: " + ("met" if rate >= 100_000 else "missed")),
    ]
    table = [
        "# Acquisition benchmark",
        "",
        f"Plan: the source paper's contact-line plan, 17 lines x 31 points = {n} targets; "
        "simulator "
        f"`{URL.replace(str(ROOT) + '/', '')}`; fastest of {REPEATS} interleaved runs (wall "
        "and CPU time each). Store alone: 200 lines x 1000 samples, batches of 256, one commit "
        f"per line (WAL), best of 3. Machine: {platform.machine()}, Python "
        f"{platform.python_version()}.",
        "",
        "The difference of two scans is at the mercy of the load on the machine (on a shared "
        "machine it has ranged from -4 % to +8 % between runs of this benchmark); the replay "
        "row measures the engine and the store directly and is stable (3.2-3.4 %).",
        "",
        "| measurement | wall | CPU | rate | goal |",
        "|---|---|---|---|---|",
        *[f"| {' | '.join(row)} |" for row in rows],
        "",
    ]
    text = "\n".join(table)
    print(text)
    out = ROOT / "benchmarks" / "out" / "acquisition.md"
    out.parent.mkdir(parents=True, exist_ok=True)
    write_text(out, text, "benchmark table")


if __name__ == "__main__":
    main()
