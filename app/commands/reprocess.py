"""``toothscan reprocess RUN``: replay a stored run through reconstruction, as it ran live."""

from __future__ import annotations

from pathlib import Path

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


@click.command()
@stored_run_options
@report_options
def reprocess(run: str, db: str, output: str, design_path: str | None, tooth: int | None,
              flank: str | None, tolerance_path: str | None, grid: str | None,
              scale_um: float | None) -> None:
    """Rebuild the model of a stored run from its documents (the live path, offline)."""
    from toothscan.report import wear_text, write_run_report

    settings = report_settings(tolerance_path, grid, scale_um)
    output_dir(output, create=False)  # before the work
    with RunStore(db, create=False) as store:
        builts = rebuild_all(store, run, design_path, tooth, flank)
    needs_nominal(settings, builts[0].nominal is not None, f"run {builts[0].run_id}")
    files = write_run_report(builts, output, settings=settings)
    for built in builts:
        result = built.result
        click.echo(f"{built.run_id}: tooth {built.tooth} {built.flank}, {result.scan.n_lines} "
                   f"lines, {len(result.scan.centres)} points, wear area "
                   f"{wear_text(result.summary)}")
    click.echo(f"-> {Path(output)}/ ({len(files)} files)")
    exit_on_verdict(files)
