"""``toothscan report RUN``: the run report (report.html and its files) for a stored run."""

from __future__ import annotations

import click

from toothscan.acquisition.store import RunStore
from toothscan.commands._stored import stored_run_options
from toothscan.geometry.files import output_dir
from toothscan.rebuild import rebuild
from toothscan.report import write_report


@click.command()
@stored_run_options
def report(run: str, db: str, output: str, design_path: str | None, tooth: int | None,
           flank: str | None) -> None:
    """Rebuild a stored run offline and write its report."""
    output_dir(output, create=False)  # before the work
    with RunStore(db, create=False) as store:
        built = rebuild(store, run, design_path, tooth, flank)
    files = write_report(built.result, output, built=built)
    click.echo(f"{built.run_id}: {files['report']}")
