"""``toothscan export`` and ``toothscan import``: runs to and from JSONL, CSV and QIF files."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import click

from toothscan.acquisition.jsonl import read_jsonl, write_jsonl
from toothscan.acquisition.store import RunStore
from toothscan.commands._stored import db_option
from toothscan.commands._verdict import needs_nominal, report_settings
from toothscan.csv_runs import export_csv, import_csv
from toothscan.geometry.errors import BadInput
from toothscan.geometry.files import check_output
from toothscan.geometry.limits import MAX_PROBE_RADIUS

if TYPE_CHECKING:
    from toothscan.report import ReportSettings


@click.command()
@click.argument("run")
@db_option()
@click.option("--format", "fmt", type=click.Choice(["csv", "jsonl", "qif"]), required=True)
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False))
@click.option("--tooth", type=int, default=None,
              help="CSV, QIF: only the lines (QIF: the reconstruction) of this tooth.")
@click.option("--flank", type=click.Choice(["concave", "convex"]), default=None,
              help="CSV, QIF: only the lines (QIF: the reconstruction) of this flank.")
@click.option("--design", "design_path", type=click.Path(dir_okay=False), default=None,
              help="CSV, QIF: the run's design file (default: the shipped example with its "
                   "hash).")
@click.option("--tolerance", "tolerance_path", type=click.Path(dir_okay=False), default=None,
              help="QIF: tolerance file (docs/tolerances.md): limits and PASS / FAIL status.")
@click.option("--grid", default=None, metavar="FACExPROFILE",
              help="QIF: topography grid points (default: the tolerance's, else 9x5).")
def export(run: str, db: str, fmt: str, output: str, tooth: int | None, flank: str | None,
           design_path: str | None, tolerance_path: str | None, grid: str | None) -> None:
    """Export a run: the committed lines as CSV, every document as JSONL, or the measured
    points with the form terms and topography grid as QIF 3.0 (docs/qif.md)."""
    with RunStore(db, create=False) as store:
        check_output(output, f"{fmt.upper()} export")
        run_id = store.resolve(run)
        if fmt == "qif":
            n = export_qif(store, run_id, output, design_path, tooth, flank,
                           report_settings(tolerance_path, grid, None))
            click.echo(f"{run_id}: QIF 3.0, {n} bytes -> {output}")
            return
        if fmt == "csv":
            name = None
            if design_path is not None:
                from toothscan.rebuild import run_design

                name = run_design(store.run(run_id), design_path).name
            n = export_csv(store, run_id, output, tooth, flank, name)
            click.echo(f"{run_id}: {n} samples -> {output}")
            return
        n = write_jsonl(output, store.replay(run_id))
        click.echo(f"{run_id}: {n} documents -> {output}")


def export_qif(store: RunStore, run_id: str, output: str, design_path: str | None,
               tooth: int | None, flank: str | None, settings: ReportSettings) -> int:
    """Rebuild the run's flanks, assess them (grid, verdict) and write the QIF document."""
    from toothscan.qif import write_qif
    from toothscan.rebuild import rebuild_all
    from toothscan.report import assess_part, run_parts

    builts = rebuild_all(store, run_id, design_path, tooth, flank)
    needs_nominal(settings, builts[0].nominal is not None, f"run {run_id}")
    parts = run_parts(builts)
    for part in parts:
        assess_part(part, settings)
    return write_qif(store, parts, settings, output)


@click.command(name="import")
@click.argument("file", type=click.Path(dir_okay=False))
@db_option()
@click.option("--probe-radius", type=float, default=None,
              help="Ball radius, mm (CSV without a '# probe_radius' line; JSONL and QIF "
                   "carry their own).")
@click.option("--part", default=None, help="Serial number of the part (CSV only).")
@click.option("--operator", default="", help="Operator (CSV only).")
def import_(file: str, db: str, probe_radius: float | None, part: str | None,
            operator: str) -> None:
    """Import a run from JSONL (as exported), CSV (line,index,x,y,z[,nx,ny,nz]) or a QIF
    document toothscan exported (.qif)."""
    path = Path(file)
    with RunStore(db) as store:
        if path.suffix.lower() == ".qif":
            from toothscan.qif_read import import_qif

            try:
                run_id = import_qif(store, path)
            except (ValueError, KeyError) as exc:  # BadInput too
                raise BadInput(f"{path}: {exc}") from None
        elif path.suffix.lower() == ".csv":
            if probe_radius is not None and not 0 < probe_radius <= MAX_PROBE_RADIUS:
                raise BadInput(f"{path}: --probe-radius {probe_radius}: expected mm, > 0 and "
                               f"at most {MAX_PROBE_RADIUS:g}")
            run_id = import_csv(store, path, probe_radius, operator,
                                {"serial": part} if part else {})
        else:
            run_id = import_jsonl(store, path)
    click.echo(run_id)


def import_jsonl(store: RunStore, path: Path) -> str:
    """Store every document of a JSONL file in one transaction; returns the run id."""
    run_ids: list[str] = []
    with store.deferred():
        for lineno, name, doc in read_jsonl(path):
            if name == "start" and doc["run_id"] not in run_ids:
                if doc["plan"] is None:
                    raise BadInput(f"{path}:{lineno}: start document without a plan (import "
                                   "a run without plan as CSV)")
                if run_ids:
                    raise BadInput(f"{path}:{lineno}: a second run in one file")
                if store.has_run(doc["run_id"]):
                    raise BadInput(f"{path}:{lineno}: run {doc['run_id']} is already in "
                                   f"{store.path}")
                run_ids.append(doc["run_id"])
            elif not run_ids or doc["run_id"] != run_ids[0]:
                raise BadInput(f"{path}:{lineno}: {name} document before the start of its run")
            try:
                store(name, doc)
            except ValueError as exc:  # BadInput too (a plan that does not parse)
                raise BadInput(f"{path}:{lineno}: {exc}") from None
    if not run_ids:
        raise BadInput(f"{path}: no documents")
    return run_ids[0]

