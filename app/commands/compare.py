"""``toothscan compare RUN_A RUN_B`` / ``toothscan compare RUN --master MASTER``: the
difference of two runs of one design (docs/usage.md)."""

from __future__ import annotations

import click

from toothscan.commands._stored import db_option
from toothscan.geometry.errors import BadInput
from toothscan.geometry.files import output_dir


@click.command()
@click.argument("runs", nargs=-1, required=True, metavar="RUN_A [RUN_B]")
@db_option()
@click.option("--master", default=None, metavar="RUN",
              help="Compare RUN_A against this stored master run (then give one run only).")
@click.option("--master-db", default=None, metavar="FILE|URL",
              help="The store of the master run (default: --db).")
@click.option("-o", "--output", required=True, type=click.Path(file_okay=False),
              help="Output directory: compare.html, compare.json, one map per flank.")
@click.option("--design", "design_path", type=click.Path(dir_okay=False), default=None,
              help="Design file of both runs (default: the shipped example with their hash).")
@click.option("--tooth", type=int, default=None, help="Only this tooth.")
@click.option("--flank", type=click.Choice(["concave", "convex"]), default=None,
              help="Only this flank.")
@click.option("--grid", default=None, metavar="FACExPROFILE",
              help="Grid points of the difference table, e.g. 9x5 (default 9x5).")
@click.option("--scale", "scale_um", type=float, default=None, metavar="UM",
              help="Colour scale of the maps, ± µm (default: the largest difference).")
def compare(runs: tuple[str, ...], db: str, master: str | None, master_db: str | None,
            output: str, design_path: str | None, tooth: int | None, flank: str | None,
            grid: str | None, scale_um: float | None) -> None:
    """Difference B − A of two runs of one design: maps, grid, form terms and wear."""
    from toothscan.acquisition.store import RunStore
    from toothscan.commands._verdict import report_settings
    from toothscan.compare import compare_runs, write_comparison

    if master is not None and len(runs) != 1:
        raise BadInput(f"--master {master}: give one run to compare with it, not {len(runs)}")
    if master is None and len(runs) != 2:
        raise BadInput(f"compare needs two runs (RUN_A RUN_B) or one and --master, got "
                       f"{len(runs)}")
    spec = report_settings(None, grid, scale_um).grid_spec()
    output_dir(output, create=False)  # before the work
    ref_a, ref_b = (master, runs[0]) if master is not None else runs
    with RunStore(db, create=False) as store:
        if master_db is not None and master is not None:
            with RunStore(master_db, create=False) as masters:
                comp = compare_runs(masters, ref_a, store, ref_b, design_path, tooth, flank,
                                    spec, master=True)
        else:
            comp = compare_runs(store, ref_a, store, ref_b, design_path, tooth, flank, spec,
                                master=master is not None)
    files = write_comparison(comp, output, scale_um)
    for f in comp.flanks:
        d = f.to_dict()
        worn, diff = d["worn_since_a"], d["difference_um"]
        click.echo(f"tooth {f.tooth} {f.flank}: B − A rms {diff['rms']:.2f} µm, min "
                   f"{diff['min']:+.2f}, max {diff['max']:+.2f}; lost more than "
                   f"{worn['threshold_um']:g} µm on {100 * worn['area_fraction']:.1f} % "
                   f"(deepest {worn['max_depth_um']:.2f} µm); wear area "
                   f"{_pct(d['wear_area_percent']['a'])} -> {_pct(d['wear_area_percent']['b'])}")
    click.echo(f"{comp.run_b} - {comp.run_a}: {files['html']}")


def _pct(value: float | None) -> str:
    return "undetermined" if value is None else f"{value:.1f} %"
