"""``toothscan reprocess RUN``: replay a stored run through reconstruction, as it ran live;
``toothscan reprocess --all``: every complete run of a store, one Dask task per run
(docs/plant.md)."""

from __future__ import annotations

from pathlib import Path

import click

from toothscan.commands._stored import rebuild_and_report, stored_run_options
from toothscan.commands._verdict import exit_on_verdict, report_options
from toothscan.geometry.errors import BadInput


@click.command()
@stored_run_options(optional_run=True)
@report_options
@click.option("--all", "every", is_flag=True,
              help="Every complete run of the store (instead of RUN), on Dask: model.json "
                   "and summary.json per run in OUTDIR/RUN_ID/ and in the store's results.")
@click.option("--since", default=None, metavar="DATE",
              help="With --all: runs started on or after DATE (YYYY-MM-DD[THH:MM[:SS]], "
                   "local time).")
@click.option("--workers", type=click.IntRange(1, 256), default=None,
              help="With --all: worker processes of a local Dask cluster on 127.0.0.1 "
                   "(default: one per core).")
@click.option("--scheduler", default=None, metavar="tcp://HOST:PORT",
              help="With --all: an existing Dask scheduler instead of a local cluster.")
@click.option("--force", is_flag=True,
              help="With --all: reprocess runs whose result is up to date too.")
def reprocess(run: str | None, db: str, output: str, design_path: str | None,
              tooth: int | None, flank: str | None, tolerance_path: str | None,
              grid: str | None, scale_um: float | None, every: bool, since: str | None,
              workers: int | None, scheduler: str | None, force: bool) -> None:
    """Rebuild the model of a stored run from its documents (the live path, offline), or
    with --all every complete run of the store on a Dask cluster."""
    if every:
        from toothscan.commands._batch import reprocess_all

        if run is not None:
            raise BadInput(f"reprocess: give RUN ({run}) or --all, not both")
        reprocess_all(db, output, design_path, tooth, flank,
                      (tolerance_path, grid, scale_um), since, workers, scheduler, force)
        return
    if run is None:
        raise BadInput("reprocess: give RUN, or --all for every complete run of the store")
    for name, value in (("--since", since), ("--workers", workers), ("--scheduler", scheduler),
                        ("--force", force or None)):
        if value is not None:
            raise BadInput(f"reprocess: {name} goes with --all")
    _reprocess_one(run, db, output, design_path, tooth, flank, tolerance_path, grid, scale_um)


def _reprocess_one(run: str, db: str, output: str, design_path: str | None,
                   tooth: int | None, flank: str | None, tolerance_path: str | None,
                   grid: str | None, scale_um: float | None) -> None:
    from toothscan.report import wear_text

    done = rebuild_and_report(run, db, output, design_path, tooth, flank,
                              (tolerance_path, grid, scale_um))
    for built in done.builts:
        result = built.result
        click.echo(f"{built.run_id}: tooth {built.tooth} {built.flank}, {result.scan.n_lines} "
                   f"lines, {len(result.scan.centres)} points, wear area "
                   f"{wear_text(result.summary)}")
    click.echo(f"-> {Path(output)}/ ({len(done.files)} files)")
    exit_on_verdict(done.files)
