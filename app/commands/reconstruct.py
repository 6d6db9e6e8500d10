"""``toothscan reconstruct``: the digital real tooth surface of a scan given as CSV."""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING

import click

from toothscan.commands._verdict import (
    exit_on_verdict,
    needs_nominal,
    report_options,
    report_settings,
)
from toothscan.geometry.errors import BadInput
from toothscan.geometry.files import output_dir

if TYPE_CHECKING:
    from toothscan.geometry.design import Design
    from toothscan.reconstruct.points_csv import PointsTable
    from toothscan.reconstruct.scan import Scan


@click.command()
@click.argument("points_csv", metavar="POINTS.csv", type=click.Path(path_type=Path))
@click.option("--probe-radius", type=float, default=None,
              help="Ball radius, mm (default: the file's '# probe_radius' line).")
@click.option("--design", "design_path", type=click.Path(path_type=Path), default=None,
              help="Design file: deviations and segmentation against the nominal flank.")
@click.option("--member", type=click.Choice(["gear", "pinion"]), default=None,
              help="Default: the file's '# member' line, else gear.")
@click.option("--flank", type=click.Choice(["convex", "concave"]), default=None,
              help="Default: the file's flank (column or '# flank' line), else convex.")
@click.option("--validation", type=click.Path(path_type=Path), default=None,
              help="CSV of validation lines (measured, not used to build the model); "
                   "default: the file's rows of role 'validation'.")
@click.option("--segmentation", type=click.Choice(["auto", "improved", "papers"]),
              default="auto", show_default=True)
@click.option("--fit-tolerance", "tolerance", type=float, default=None,
              help="Local-interpolation tolerance, µm (default 3 sigma of the noise).")
@click.option("--flip-normals", is_flag=True,
              help="Without nx,ny,nz and --design: the material lies on the (root to tip) x "
                   "(toe to heel) side (default: the other side, as on a convex gear flank).")
@click.option("-o", "--output", type=click.Path(path_type=Path), required=True,
              help="Output directory.")
@click.option("--step", is_flag=True, help="Also write model.step (needs cadquery-ocp).")
@report_options
def reconstruct(points_csv: Path, probe_radius: float | None, design_path: Path | None,
                member: str | None, flank: str | None, validation: Path | None, segmentation: str,
                tolerance: float | None, flip_normals: bool, output: Path, step: bool,
                tolerance_path: str | None, grid: str | None, scale_um: float | None) -> None:
    """Build the NURBS model, wear segmentation, deviation maps and report of POINTS.csv."""
    from toothscan.reconstruct.pipeline import Options
    from toothscan.reconstruct.pipeline import reconstruct as run
    from toothscan.reconstruct.points_csv import read_points_table
    from toothscan.reconstruct.scan import read_points_csv
    from toothscan.report import wear_text, write_report

    settings = report_settings(tolerance_path, grid, scale_um)
    needs_nominal(settings, design_path is not None, str(points_csv))
    if probe_radius is not None and (not math.isfinite(probe_radius) or probe_radius < 0):
        raise BadInput(f"--probe-radius {probe_radius!r}: expected a number of mm >= 0")
    if tolerance is not None and not (math.isfinite(tolerance) and tolerance > 0):
        raise BadInput(f"--fit-tolerance {tolerance!r}: expected a positive number of µm")
    output_dir(output, create=False)  # before the work
    table = read_points_table(points_csv)
    probe_radius = _file_radius(table, probe_radius)
    member = member or table.header.member or "gear"
    flank = flank or _file_flank(table)
    scan, val = _scans(table, validation is not None)
    if validation is not None:
        val = read_points_csv(validation, min_lines=1)
    nominal = design = None
    if design_path is not None:
        from toothscan.geometry.design import load_design
        from toothscan.geometry.flank import nominal_flank

        design = load_design(design_path)
        nominal = nominal_flank(design, member=member, side=flank)
        check_flank(scan, probe_radius, design, member, flank)
    opts = Options(segmentation=segmentation, flip=flip_normals,
                   tolerance=None if tolerance is None else tolerance * 1e-3)
    result = run(scan, probe_radius, nominal, val, opts=opts)
    files = write_report(result, output, source=str(points_csv), step=step, nominal=nominal,
                         side=flank, design=design, settings=settings)
    s = result.summary
    if s["reference_note"]:
        named = table.header.design_name or table.header.design_hash[:12]
        click.echo(f"note: {s['reference_note']}"
                   + (f" (the file names design {named}: give it with --design)"
                      if named else ""))
    click.echo(f"{scan.n_lines} lines, {len(scan.centres)} points -> {output}/ "
               f"(wear area {wear_text(s)}, {s['toothscan']['time_s']:.2f} s)")
    if s["toothscan"]["mean_normal_um"] is not None:
        click.echo(f"normal error at validation: baseline "
                   f"{s['baseline']['mean_normal_um']:.2f} / {s['baseline']['max_normal_um']:.2f}"
                   f" µm, toothscan {s['toothscan']['mean_normal_um']:.2f} / "
                   f"{s['toothscan']['max_normal_um']:.2f} µm (mean / max over "
                   f"{s['toothscan']['validation_points']} points; "
                   f"{s['toothscan']['validation_outside']} outside the measured area left out)")
    if step and "step" not in files:
        click.echo("model.step skipped: cadquery-ocp is not installed", err=True)
    exit_on_verdict(files)


def _file_radius(table: PointsTable, given: float | None) -> float:
    from toothscan.csv_runs import file_probe_radius

    return file_probe_radius(table, given)


def _file_flank(table: PointsTable) -> str:
    """The one flank the file names (column or '# flank'), else convex."""
    named = set(table.flanks().tolist()) - {""}
    return named.pop() if len(named) == 1 else "convex"


def _scans(table: PointsTable, given_validation: bool) -> tuple[Scan, Scan | None]:
    """The scan of the rows of role 'measure' and that of the 'validation' rows (None if
    none); BadInput if the file has validation rows and --validation is given too."""
    from toothscan.reconstruct.scan import MIN_LINES, scan_of_table

    roles = table.roles()
    is_val = roles == "validation"
    if is_val.any() and given_validation:
        raise BadInput(f"{table.source}: has rows of role 'validation' and --validation is "
                       "given: use one of them")
    scan = scan_of_table(table.subset(~is_val), MIN_LINES)
    val = scan_of_table(table.subset(is_val), min_lines=1) if is_val.any() else None
    return scan, val


def check_flank(scan: Scan, probe_radius: float, design: Design, member: str, flank: str
                ) -> None:
    """BadInput naming the wrong flank when the probe centres do not lie one radius off
    ``flank`` but do off the member's other flank."""
    import numpy as np

    from toothscan.geometry.flank import nominal_flank

    def offset(side: str) -> float:
        return float(np.median(nominal_flank(design, member=member, side=side)
                               .project(scan.centres).distance))

    off = offset(flank)
    if _fits(off, probe_radius):
        return
    other = "concave" if flank == "convex" else "convex"
    try:
        fits_other = _fits(offset(other), probe_radius)
    except BadInput:  # the member has no settings for the other flank
        return
    if fits_other:
        raise BadInput(f"{scan.source}: points lie {off:.3g} mm from the {flank} flank; is this "
                       f"the {other} flank?")


def _fits(off: float, probe_radius: float) -> bool:
    """The reconstruction's own test (reconstruct.pipeline.check_radius_against_flank)."""
    return abs(off - probe_radius) <= max(0.25 * probe_radius, 0.05)
