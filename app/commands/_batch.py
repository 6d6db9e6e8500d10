"""``toothscan reprocess --all``: the options of a batch, checked before anything is written
(the store, the scheduler), then the batch on Dask (toothscan.batch)."""

from __future__ import annotations

import datetime
import hashlib
import json
import re
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import click

from toothscan.acquisition.store import RunStore, is_url
from toothscan.commands._verdict import report_settings
from toothscan.geometry.errors import BadInput
from toothscan.geometry.files import output_dir

if TYPE_CHECKING:
    from toothscan.geometry.design import Design

_SCHEDULER = re.compile(r"(tcp|tls)://(\[[0-9A-Fa-f:]+\]|[A-Za-z0-9._-]+):\d{1,5}")


def reprocess_all(db: str, output: str, design_name: str | None, tooth: int | None,
                  flank: str | None, report_args: tuple, since: str | None,
                  workers: int | None, scheduler: str | None, force: bool) -> None:
    """Every complete run of ``db`` (those ``since`` and ``design_name`` choose) reprocessed
    on Dask into ``output`` and the store's results; exit code 1 if a run failed."""
    _require_dask()
    from toothscan.batch import (
        BatchOptions,
        dask_client,
        reconstruction_version,
        run_batch,
        select_runs,
        up_to_date,
    )

    settings = report_settings(*report_args)
    since_s = _since(since)
    if scheduler is not None:
        if workers is not None:
            raise BadInput("reprocess --all: --workers or --scheduler, not both")
        if not _SCHEDULER.fullmatch(scheduler):
            raise BadInput(f"--scheduler {scheduler!r}: expected tcp://HOST:PORT")
    design = _design(design_name) if design_name is not None else None
    out = output_dir(output, create=False)
    target = db if is_url(db) else str(Path(db).resolve())  # as the workers open it
    fingerprint = _fingerprint(design, tooth, flank, report_args)
    options = BatchOptions(design, tooth, flank, settings, fingerprint)
    with RunStore(target, create=False) as store:
        store.check_writable()  # the results go into it
        run_ids = select_runs(store, since_s, design.hash if design is not None else None)
        version = reconstruction_version(fingerprint)
        fresh = set() if force else up_to_date(store, run_ids, version, out)
        todo = [r for r in run_ids if r not in fresh]
        click.echo(f"{store.name}: {len(run_ids)} complete runs, {len(fresh)} up to date, "
                   f"{len(todo)} to reprocess (reconstruction {version})")
        if not todo:
            return
        with dask_client(workers, scheduler) as client:
            output_dir(out)
            summary = run_batch(store, target, todo, options, out, client, click.echo)
    click.echo(f"done: {len(summary.done)} reprocessed, {len(fresh)} up to date, "
               f"{len(summary.failed)} failed, in {summary.seconds:.1f} s -> {out}/")
    if summary.failed:
        sys.exit(1)


def _require_dask() -> None:
    """BadInput (one line) where dask.distributed, an optional dependency, is missing."""
    try:
        import distributed  # noqa: F401
    except ImportError:
        raise BadInput("reprocess --all needs dask.distributed, which is not installed "
                       "(pip install 'toothscan[plant]')") from None


def _since(text: str | None) -> float | None:
    """Seconds since 1970 of a local date or date and time."""
    if text is None:
        return None
    try:
        return datetime.datetime.fromisoformat(text).timestamp()
    except ValueError:
        raise BadInput(f"--since {text!r}: expected YYYY-MM-DD[THH:MM[:SS]]") from None


def _design(name: str) -> Design:
    """A design file, or a shipped example by file name (without .toml) or design name."""
    from toothscan.examples import designs
    from toothscan.geometry.design import load_design

    if Path(name).is_file():
        return load_design(name)
    known = []
    for path in designs():
        design = load_design(str(path))
        if name in (path.name, path.name.removesuffix(".toml"), design.name):
            return design
        known.append(path.name.removesuffix(".toml"))
    raise BadInput(f"--design {name!r}: no such design file or shipped example "
                   f"({', '.join(known)})")


def _fingerprint(design: Design | None, tooth: int | None, flank: str | None,
                 report_args: tuple) -> str:
    """The options a result depends on, by content (file contents, not paths)."""
    tolerance, grid, scale = report_args
    tolerance_hash = None
    if tolerance is not None:
        tolerance_hash = hashlib.sha256(Path(tolerance).read_bytes()).hexdigest()
    return json.dumps({"design": design.hash if design is not None else None, "tooth": tooth,
                       "flank": flank, "tolerance": tolerance_hash, "grid": grid,
                       "scale_um": scale}, sort_keys=True)
