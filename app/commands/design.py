"""``toothscan design``: derive first-order machine settings, check a design file."""

from __future__ import annotations

from pathlib import Path

import click

from toothscan.geometry.derive import derive_design
from toothscan.geometry.design import load_design, parse_design, read_toml, to_toml
from toothscan.geometry.errors import BadInput, naming
from toothscan.geometry.files import check_output, write_text
from toothscan.geometry.flank import nominal_flank
from toothscan.geometry.planning import zone_summary


@click.group()
def design() -> None:
    """Design files: derive machine settings from blank data, check a design."""


@design.command("derive")
@click.argument("blank", type=click.Path(path_type=Path))
@click.option("-o", "--output", type=click.Path(path_type=Path), required=True,
              help="Where to write the complete design file (TOML).")
@click.option("--force", is_flag=True, help="Overwrite OUTPUT if it exists.")
def derive(blank: Path, output: Path, force: bool) -> None:
    """Complete BLANK.toml with first-order settings for every member with a [member.cutter]."""
    check_output(output, "design file")
    if output.exists() and not force:
        raise BadInput(f"{output}: exists; give --force to overwrite it")
    raw = derive_design(read_toml(blank), str(blank))
    notes = [line[1:].strip() for line in _leading_comments(blank)]
    header = "\n".join([
        f"Design derived by `toothscan design derive {blank.name}`: first-order basic",
        "machine settings (docs/geometry.md §1.3) for the members with a [member.cutter] table.",
        "Units: mm and degrees, as the key names say.",
        *([""] + [f"From {blank.name}:"] + notes if notes else []),
    ])
    write_text(output, to_toml(raw, header), "design file")
    click.echo(f"wrote {output}")


def _leading_comments(path: Path) -> list[str]:
    lines = []
    for line in path.read_text(encoding="utf-8-sig", errors="replace").splitlines():
        if not line.startswith("#"):
            break
        lines.append(line)
    return lines


@design.command("check")
@click.argument("path", type=click.Path(path_type=Path))
def check(path: Path) -> None:
    """Validate a design file and build every flank that has settings."""
    d = load_design(path)
    for member in ("gear", "pinion"):
        for side in ("concave", "convex"):
            if getattr(d.member(member), side) is None:
                continue
            with naming(f"{path}: {member}.{side}"):
                fl = nominal_flank(d, member, side)
                ratio, lines = zone_summary(d, side) if member == "gear" else (0.0, 0)
            extra = ""
            if member == "gear":
                extra = f", contact ratio {ratio:.3f}, {lines} contact lines at 1/16 pitch"
            click.echo(f"{member}.{side}: ok ({fl.machine.blank.method}, {fl.teeth} teeth{extra})")
    parse_design(read_toml(path), str(path))
