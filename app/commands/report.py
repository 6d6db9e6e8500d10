"""``toothscan report RUN``: the run report (report.html and its files) for a stored run."""

from __future__ import annotations

import click

from toothscan.commands._stored import rebuild_and_report, stored_run_options
from toothscan.commands._verdict import exit_on_verdict, report_options


@click.command()
@stored_run_options
@report_options
def report(run: str, db: str, output: str, design_path: str | None, tooth: int | None,
           flank: str | None, tolerance_path: str | None, grid: str | None,
           scale_um: float | None) -> None:
    """Rebuild a stored run offline and write its report (every measured tooth and flank,
    unless --tooth / --flank choose)."""
    done = rebuild_and_report(run, db, output, design_path, tooth, flank,
                              (tolerance_path, grid, scale_um))
    click.echo(f"{done.builts[0].run_id}: {done.files['report']}")
    exit_on_verdict(done.files)
