"""``toothscan reconstruct``: the digital real tooth surface of a scan given as CSV."""

from __future__ import annotations

import math
from pathlib import Path

import click

from toothscan.commands._verdict import (
    exit_on_verdict,
    needs_nominal,
    report_options,
    report_settings,
)
from toothscan.geometry.errors import BadInput
from toothscan.geometry.files import output_dir


@click.command()
@click.argument("points_csv", metavar="POINTS.csv", type=click.Path(path_type=Path))
@click.option("--probe-radius", type=float, required=True, help="Ball radius, mm.")
@click.option("--design", "design_path", type=click.Path(path_type=Path), default=None,
              help="Design file: deviations and segmentation against the nominal flank.")
@click.option("--member", type=click.Choice(["gear", "pinion"]), default="gear",
              show_default=True)
@click.option("--flank", type=click.Choice(["convex", "concave"]), default="convex",
              show_default=True)
@click.option("--validation", type=click.Path(path_type=Path), default=None,
              help="CSV of validation lines (measured, not used to build the model).")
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
def reconstruct(points_csv: Path, probe_radius: float, design_path: Path | None, member: str,
                flank: str, validation: Path | None, segmentation: str,
                tolerance: float | None, flip_normals: bool, output: Path, step: bool,
                tolerance_path: str | None, grid: str | None, scale_um: float | None) -> None:
    """Build the NURBS model, wear segmentation, deviation maps and report of POINTS.csv."""
    from toothscan.reconstruct.pipeline import Options
    from toothscan.reconstruct.pipeline import reconstruct as run
    from toothscan.reconstruct.scan import read_points_csv
    from toothscan.report import wear_text, write_report

    settings = report_settings(tolerance_path, grid, scale_um)
    needs_nominal(settings, design_path is not None, str(points_csv))
    if not math.isfinite(probe_radius) or probe_radius < 0:
        raise BadInput(f"--probe-radius {probe_radius!r}: expected a number of mm >= 0")
    if tolerance is not None and not (math.isfinite(tolerance) and tolerance > 0):
        raise BadInput(f"--fit-tolerance {tolerance!r}: expected a positive number of µm")
    output_dir(output, create=False)  # before the work
    scan = read_points_csv(points_csv)
    val = read_points_csv(validation, min_lines=1) if validation is not None else None
    nominal = design = None
    if design_path is not None:
        from toothscan.geometry.design import load_design
        from toothscan.geometry.flank import nominal_flank

        design = load_design(design_path)
        nominal = nominal_flank(design, member=member, side=flank)
    opts = Options(segmentation=segmentation, flip=flip_normals,
                   tolerance=None if tolerance is None else tolerance * 1e-3)
    result = run(scan, probe_radius, nominal, val, opts=opts)
    files = write_report(result, output, source=str(points_csv), step=step, nominal=nominal,
                         side=flank, design=design, settings=settings)
    s = result.summary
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
