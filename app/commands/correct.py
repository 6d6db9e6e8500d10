"""``toothscan correct RUN``: corrective machine settings from a measured flank."""

from __future__ import annotations

from pathlib import Path

import click

from toothscan.acquisition.store import RunStore
from toothscan.commands._stored import db_option
from toothscan.geometry.errors import BadInput


def _names(text: str | None, option: str) -> list[str]:
    if text is None:
        return []
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise BadInput(f"{option} {text!r}: expected NAME[,NAME...]")
    return names


@click.command()
@click.argument("run")
@db_option()
@click.option("--design", "design_path", type=click.Path(dir_okay=False), default=None,
              help="Design file of the run (default: the shipped example with the run's "
                   "design hash).")
@click.option("--member", type=click.Choice(["gear", "pinion"]), default=None,
              help="The member the run measured (checked against the run's plan).")
@click.option("--flank", type=click.Choice(["concave", "convex", "both"]), default="both",
              show_default=True, help="The flank(s) to correct from (those the run measured).")
@click.option("--variables", default=None, metavar="NAME,...",
              help="Settings to solve for, in priority order (default: every setting the "
                   "design holds), e.g. radial_setting,cradle_angle,blade_angle.")
@click.option("--free", default=None, metavar="NAME,...",
              help="Settings the two flanks share that may change on each flank separately.")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False),
              help="Corrected design file (TOML); correction.json is written beside it.")
def correct(run: str, db: str, design_path: str | None, member: str | None, flank: str,
            variables: str | None, free: str | None, output: str) -> None:
    """Corrective machine settings from a run's form deviation."""
    from toothscan.correct import amount, correct_run, summary_line, write_correction

    with RunStore(db, create=False) as store:
        rc = correct_run(store, run, design_path, member, flank,
                         _names(variables, "--variables") or None, _names(free, "--free"))
        source = store.name  # a URL without its password
    files = write_correction(rc, output, source)
    corr = rc.correction
    for e in corr.estimates:
        u = e.unknown
        if e.kept:
            click.echo(f"  {u.label:<30} {amount(e.correction, u.unit)} ± {e.uncertainty:.2g}")
        else:
            click.echo(f"  {u.label:<30} unchanged: {e.note}")
    sv = ", ".join(f"{s:.3g}" for s in corr.singular_values_um)
    click.echo(f"  singular values {sv} µm per resolution step; condition {corr.condition:.3g}")
    click.echo(summary_line(rc))
    click.echo(f"{rc.run_id}: -> {files['design']}, {Path(files['correction'])}")
