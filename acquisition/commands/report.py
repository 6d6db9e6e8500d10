"""``toothscan report RUN``: the run report (report.html and its files) for a stored run."""

from __future__ import annotations

import click

from acquisition.rebuild import rebuild
from acquisition.report import write_run_report
from acquisition.store import RunStore


@click.command()
@click.argument("run")
@click.option("--db", required=True, type=click.Path(dir_okay=False), help="Run store (SQLite).")
@click.option("-o", "--output", required=True, type=click.Path(file_okay=False),
              help="Output directory.")
@click.option("--design", "design_path", type=click.Path(dir_okay=False), default=None,
              help="Design file of the run (default: the shipped example with its hash).")
@click.option("--tooth", type=int, default=None, help="The tooth to report (if several).")
@click.option("--flank", type=click.Choice(["concave", "convex"]), default=None,
              help="The flank to report (if both).")
def report(run: str, db: str, output: str, design_path: str | None, tooth: int | None,
           flank: str | None) -> None:
    """Rebuild a stored run offline and write its report."""
    with RunStore(db, create=False) as store:
        built = rebuild(store, run, design_path, tooth, flank)
        files = write_run_report(store, built, output)
    click.echo(f"{built.run_id}: {files['report']}")
