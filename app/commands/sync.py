"""``toothscan sync --from runs.db --to postgresql://...``: copy a machine's runs into another
store, idempotently and resumably (docs/plant.md)."""

from __future__ import annotations

import sys

import click

from toothscan.acquisition.store import RunStore
from toothscan.acquisition.store.copy import sync_runs
from toothscan.commands._stored import DB_HELP
from toothscan.geometry.errors import BadInput


@click.command()
@click.option("--from", "source", required=True, metavar="FILE|URL",
              help="The store to copy from (a machine's). " + DB_HELP)
@click.option("--to", "dest", required=True, metavar="FILE|URL",
              help="The store to copy into (the plant's).")
def sync(source: str, dest: str) -> None:
    """Copy the runs of one store into another: new runs, and runs continued since the last
    sync; each run in one transaction, so an interrupted sync resumes where it stopped and a
    second sync copies nothing twice. Runs still being written are left for the next one."""
    with RunStore(source, create=False) as src, RunStore(dest) as dst:
        if _same(source, dest):
            raise BadInput(f"--from and --to are the same store ({src.name})")
        dst.check_writable()
        report = sync_runs(src, dst, click.echo)
    click.echo(f"sync {src.name} -> {dst.name}: {len(report.copied)} copied, "
               f"{len(report.replaced)} replaced, {report.up_to_date} up to date, "
               f"{len(report.running)} still running, {len(report.refused)} refused")
    if report.refused:
        sys.exit(1)


def _same(source: str, dest: str) -> bool:
    from pathlib import Path

    from toothscan.acquisition.store import is_url

    if is_url(source) or is_url(dest):
        return source == dest
    return Path(source).resolve() == Path(dest).resolve()
