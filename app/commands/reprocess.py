"""``toothscan reprocess RUN``: replay a stored run through reconstruction, as it ran live."""

from __future__ import annotations

from pathlib import Path

import click

from toothscan.acquisition.store import RunStore
from toothscan.commands._stored import stored_run_options
from toothscan.geometry.files import output_dir
from toothscan.rebuild import rebuild


@click.command()
@stored_run_options
def reprocess(run: str, db: str, output: str, design_path: str | None, tooth: int | None,
              flank: str | None) -> None:
    """Rebuild the model of a stored run from its documents (the live path, offline)."""
    from toothscan.report import write_report

    output_dir(output, create=False)  # before the work
    with RunStore(db, create=False) as store:
        built = rebuild(store, run, design_path, tooth, flank)
    result = built.result
    files = write_report(result, output, built=built)
    click.echo(f"{built.run_id}: tooth {built.tooth} {built.flank}, {result.scan.n_lines} lines, "
               f"{len(result.scan.centres)} points -> {Path(output)}/ ({len(files)} files, "
               f"wear area {100 * result.summary['area_ratio']:.1f} %)")
