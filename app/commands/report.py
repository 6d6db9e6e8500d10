"""``toothscan report RUN``: the run report (report.html and its files) for a stored run."""

from __future__ import annotations

import click

from toothscan.acquisition.store import RunStore
from toothscan.commands._stored import stored_run_options
from toothscan.commands._verdict import (
    exit_on_verdict,
    needs_nominal,
    report_options,
    report_settings,
)
from toothscan.geometry.files import output_dir
from toothscan.rebuild import rebuild_all
from toothscan.report import write_run_report


@click.command()
@stored_run_options
@report_options
def report(run: str, db: str, output: str, design_path: str | None, tooth: int | None,
           flank: str | None, tolerance_path: str | None, grid: str | None,
           scale_um: float | None) -> None:
    """Rebuild a stored run offline and write its report (every measured tooth and flank,
    unless --tooth / --flank choose)."""
    settings = report_settings(tolerance_path, grid, scale_um)
    output_dir(output, create=False)  # before the work
    with RunStore(db, create=False) as store:
        builts = rebuild_all(store, run, design_path, tooth, flank)
    needs_nominal(settings, builts[0].nominal is not None, f"run {builts[0].run_id}")
    files = write_run_report(builts, output, settings=settings)
    click.echo(f"{builts[0].run_id}: {files['report']}")
    exit_on_verdict(files)
