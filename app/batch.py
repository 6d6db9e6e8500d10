"""Batch reprocessing of stored runs on Dask: ``toothscan reprocess --all`` (docs/plant.md).

One Dask task per run (:func:`process_run`, on a worker): it opens the store itself (any
backend its URL or path reaches), rebuilds the run as ``reprocess`` does and returns the
texts of each rebuilt flank's ``model.json`` and ``summary.json``, the same bytes that
``reprocess RUN`` writes. The client (:func:`run_batch`) writes each finished run into
``OUTDIR/RUN_ID/`` (a temporary folder renamed into place) and then its result into the
store's ``results`` table, keyed by run and :func:`reconstruction_version`. A worker that
dies mid-task has its task run again on another (Dask's scheduler does that), and since
only a finished task's result is written, nothing partial is ever committed.
"""

from __future__ import annotations

import hashlib
import json
import os
import secrets
import shutil
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

from toothscan.acquisition.store import RunStore
from toothscan.acquisition.store.results import put_result, result_stamps
from toothscan.acquisition.store.schema import one_line, this_host
from toothscan.geometry.errors import BadInput

if TYPE_CHECKING:
    from distributed import Client

    from toothscan.geometry.design import Design
    from toothscan.report import ReportSettings

RESULT_FILE = "result.json"
"""In each run's folder: run id, reconstruction version, the run's stamp, its flanks."""
CONNECT_TIMEOUT_S = 10
"""How long to try reaching a Dask scheduler."""
_CODE = ("reconstruct", "geometry", "live.py", "rebuild.py", "report.py", "tolerances.py",
         "batch.py")
"""What a result depends on: the reconstruction, the nominal geometry, the replay of a run,
the assessment of a flank (topography, verdict), and this module."""


@dataclass(frozen=True)
class BatchOptions:
    """What the results depend on besides the code: the design (None: each run's shipped
    example by hash), the tooth and flank chosen, the report settings, and ``fingerprint``,
    a text that names all of them (file contents, not paths)."""

    design: Design | None = None
    tooth: int | None = None
    flank: str | None = None
    settings: ReportSettings | None = None
    fingerprint: str = ""


class RunOutcome(NamedTuple):
    """What a task returns: the run, its stamp when read, the worker's reconstruction
    version, per flank its files (texts), the seconds it took, where, or the error."""

    run_id: str
    stamp: str
    version: str
    parts: list[dict[str, Any]]
    seconds: float
    host: str
    error: str | None = None


@dataclass
class BatchSummary:
    """What a batch did (run ids)."""

    done: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    failed: list[tuple[str, str]] = field(default_factory=list)
    seconds: float = 0.0


@lru_cache(maxsize=8)
def reconstruction_version(fingerprint: str = "") -> str:
    """A stable identifier of the reconstruction: a hash of the code a result depends on
    (:data:`_CODE`), the versions of numpy and scipy, and the options'
    ``fingerprint``. The same code and options give the same version on every host."""
    import numpy
    import scipy

    import toothscan

    root = Path(toothscan.__file__).parent
    digest = hashlib.sha256()
    for name in _CODE:
        path = root / name
        if not path.exists():  # a domain package: found by import
            import importlib

            path = Path(importlib.import_module(f"toothscan.{name}").__file__).parent
        files = sorted(path.rglob("*.py")) if path.is_dir() else [path]
        for file in files:
            digest.update(f"{name}/{file.relative_to(path) if path.is_dir() else ''}\0".encode())
            digest.update(file.read_bytes())
    digest.update(f"numpy {numpy.__version__} scipy {scipy.__version__}\0{fingerprint}"
                  .encode())
    return f"r-{digest.hexdigest()[:16]}"


def process_run(target: str, run_id: str, options: BatchOptions) -> RunOutcome:
    """One task: rebuild ``run_id`` of the store ``target`` (read-only) and return its files'
    texts. A run that cannot be rebuilt is an outcome with ``error`` (never a retry)."""
    from toothscan.rebuild import rebuild_all
    from toothscan.reconstruct.outputs import json_text
    from toothscan.report import ReportSettings, assess_part, run_parts

    t0 = time.perf_counter()
    version = reconstruction_version(options.fingerprint)
    stamp = ""
    try:
        with RunStore(target, create=False) as store:
            stamp = store.stamps(run_id).get(run_id, "")
            builts = rebuild_all(store, run_id, None, options.tooth, options.flank,
                                 options.design)
        if options.settings is not None and options.settings.tolerance is not None \
                and builts[0].nominal is None:
            raise BadInput(f"--tolerance: run {run_id} has no nominal flank to judge against "
                           "(give --design)")
        parts = []
        for part in run_parts(builts):
            assess_part(part, options.settings or ReportSettings())
            scan = part.result.scan
            parts.append({"folder": part.folder, "tooth": part.tooth, "flank": part.side,
                          "n_lines": int(scan.n_lines), "n_points": len(scan.centres),
                          "model_json": json_text(part.result.model.to_dict()),
                          "summary_json": json_text(part.result.summary)})
    except (BadInput, ValueError) as exc:
        return RunOutcome(run_id, stamp, version, [], time.perf_counter() - t0, this_host(),
                          one_line(exc))
    return RunOutcome(run_id, stamp, version, parts, time.perf_counter() - t0, this_host())


def select_runs(store: RunStore, since: float | None = None,
                design_hash: str | None = None) -> list[str]:
    """Complete runs (status success) started at or after ``since`` (s since 1970) and of the
    design with ``design_hash``, oldest first."""
    return [r["run_id"] for r in store.runs() if r["status"] == "success"
            and (since is None or r["created"] >= since)
            and (design_hash is None or r["design_hash"] == design_hash)]


def up_to_date(store: RunStore, run_ids: list[str], version: str, outdir: Path) -> set[str]:
    """Runs whose result of ``version`` is in the store and in ``outdir`` for the run as it is
    stored now."""
    now, done = store.stamps(), result_stamps(store, version)
    fresh = set()
    for run_id in run_ids:
        if done.get(run_id) != now.get(run_id):
            continue
        try:
            written = json.loads((outdir / run_id / RESULT_FILE).read_text())
        except (OSError, ValueError):
            continue
        if (written.get("version"), written.get("stamp")) == (version, now[run_id]):
            fresh.add(run_id)
    return fresh


@contextmanager
def dask_client(workers: int | None = None, scheduler: str | None = None) -> Iterator[Client]:
    """A Dask client: of the scheduler at ``scheduler`` (tcp://HOST:PORT), or of a new
    LocalCluster of ``workers`` single-threaded worker processes on 127.0.0.1 (default: one
    per core). BadInput if the scheduler cannot be reached."""
    import logging

    from distributed import Client, LocalCluster

    logging.getLogger("distributed").setLevel(logging.ERROR)
    if scheduler is not None:
        try:
            client = Client(scheduler, timeout=CONNECT_TIMEOUT_S)
        except (OSError, TimeoutError, ValueError) as exc:
            raise BadInput(f"--scheduler {scheduler}: cannot reach the Dask scheduler "
                           f"({one_line(exc)})") from None
        with client:
            yield client
        return
    n = workers or os.cpu_count() or 1
    with LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None, silence_logs=logging.ERROR) as cluster, \
            Client(cluster) as client:
        yield client


def run_batch(store: RunStore, target: str, run_ids: list[str], options: BatchOptions,
              outdir: Path, client: Client, echo: Callable[[str], None]) -> BatchSummary:
    """Reprocess ``run_ids`` of ``store`` (``target``: its path or URL as the workers open
    it), one task each; per finished run: its folder in ``outdir``, its result in the store,
    and one progress line through ``echo``."""
    from distributed import as_completed

    t0 = time.perf_counter()
    version = reconstruction_version(options.fingerprint)
    summary = BatchSummary()
    _remove_stale_folders(outdir)
    futures = [client.submit(process_run, target, run_id, options, pure=False,
                             key=f"reprocess-{run_id}-{secrets.token_hex(4)}")
               for run_id in run_ids]
    run_of = {future.key: run_id for future, run_id in zip(futures, run_ids, strict=True)}
    for k, future in enumerate(as_completed(futures), 1):
        try:
            outcome = future.result()
        except Exception as exc:  # a task that raised, or killed its workers too often
            outcome = RunOutcome(run_of[future.key], "", version, [], 0.0, "",
                                 f"{type(exc).__name__}: {one_line(exc)}")
        if outcome.error is None and outcome.version != version:
            outcome = outcome._replace(error=f"the worker on {outcome.host} runs another "
                                             f"reconstruction ({outcome.version}, here {version})")
        if outcome.error is not None:
            summary.failed.append((outcome.run_id, outcome.error))
            echo(f"[{k}/{len(futures)}] {outcome.run_id}: failed: {outcome.error}")
            continue
        _write_run_folder(outdir, outcome)
        put_result(store, outcome.run_id, version, outcome.stamp, outcome.parts, outcome.host)
        summary.done.append(outcome.run_id)
        echo(f"[{k}/{len(futures)}] {outcome.run_id}: {_parts_text(outcome.parts)} "
             f"({outcome.seconds:.2f} s on {outcome.host})")
    summary.seconds = time.perf_counter() - t0
    return summary


def _parts_text(parts: list[dict[str, Any]]) -> str:
    from toothscan.report import wear_text

    return "; ".join(f"tooth {p['tooth']} {p['flank']}, {p['n_lines']} lines, "
                     f"{p['n_points']} points, wear area "
                     f"{wear_text(json.loads(p['summary_json']))}" for p in parts)


def _write_run_folder(outdir: Path, outcome: RunOutcome) -> None:
    """``outdir/RUN_ID/``: each flank's model.json and summary.json (in its tooth folder when
    there are several) and result.json, written in a temporary folder renamed into place."""
    tmp = outdir / f".{outcome.run_id}.{secrets.token_hex(4)}.tmp"
    tmp.mkdir()
    try:
        for part in outcome.parts:
            folder = tmp / part["folder"] if part["folder"] else tmp
            folder.mkdir(exist_ok=True)
            (folder / "model.json").write_text(part["model_json"])
            (folder / "summary.json").write_text(part["summary_json"])
        (tmp / RESULT_FILE).write_text(json.dumps({
            "run_id": outcome.run_id, "version": outcome.version,
            "stamp": outcome.stamp, "host": outcome.host,
            "flanks": [{k: v for k, v in p.items() if not k.endswith("_json")}
                       for p in outcome.parts]}, indent=1) + "\n")
        final = outdir / outcome.run_id
        if final.exists():
            old = outdir / f".{outcome.run_id}.{secrets.token_hex(4)}.old.tmp"
            final.rename(old)
            tmp.rename(final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            tmp.rename(final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _remove_stale_folders(outdir: Path) -> None:
    """Temporary folders a killed batch left behind."""
    for stale in outdir.glob(".*.tmp"):
        if stale.is_dir():
            shutil.rmtree(stale, ignore_errors=True)
