"""The plan picture (PNG): blank outline in the axial plane, the contact lines and the targets."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from toothscan.geometry.blank import AxialMap, axial_coordinates  # noqa: E402
from toothscan.geometry.design import Design  # noqa: E402
from toothscan.geometry.files import atomic_path  # noqa: E402
from toothscan.geometry.plan import ScanPlan  # noqa: E402
from toothscan.geometry.planning import contact_levels  # noqa: E402


def plot_plan(plan: ScanPlan, design: Design, path: str | Path) -> None:
    """Write a PNG: axial plane (R, L) on the left, the flank in (face, profile) on the right."""
    blank = design.member(plan.member).blank
    amap = AxialMap(blank)
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(12, 5.2), constrained_layout=True)
    ell, rad = amap.outline()
    ax.plot(rad, ell, color="0.3", lw=1.2, label="working flank (root, heel, tip, toe)")
    first_tooth = [line for line in plan.lines if line.tooth == plan.teeth[0]]
    sides = sorted({line.flank for line in first_tooth})
    colours = {"convex": "tab:blue", "concave": "tab:red"}
    for side in sides:
        lines = [line for line in first_tooth if line.flank == side]
        labelled: set[str] = set()
        for line in lines:
            colour = colours.get(side, "k") if line.role == "measure" else "tab:orange"
            label = f"{side} {line.role} lines"
            l_ax, r_ax = axial_coordinates(line.points)
            ax.plot(r_ax, l_ax, "-", color=colour, lw=0.8,
                    label=None if label in labelled else label)
            labelled.add(label)
            ax.plot(r_ax, l_ax, ".", color=colour, ms=2.5)
            bx.plot(line.face, line.profile, "-", color=colour, lw=0.8)
            bx.plot(line.face, line.profile, ".", color=colour, ms=3)
    if plan.kind == "contact-lines" and plan.member == "gear":
        field = contact_levels(design, sides[0])
        bx.contour(field.grid, field.grid, field.psi, levels=field.levels, colors="0.75",
                   linewidths=0.5)
    bx.add_patch(plt.Rectangle((-1, -1), 2, 2, fill=False, color="0.3", lw=1.2))
    ax.set_xlabel("R, distance from the axis (mm)")
    ax.set_ylabel("L, along the axis (mm)")
    ax.set_title(f"{design.name}: {plan.member} axial plane")
    ax.axis("equal")
    ax.legend(loc="best", fontsize=8)
    bx.set_xlabel("face (toe -1, heel +1)")
    bx.set_ylabel("profile (root -1, tip +1)")
    n_targets = plan.n_targets
    note = "\ngrey: contact lines every 1/16 pitch" if plan.kind == "contact-lines" else ""
    bx.set_title(f"{plan.kind}: {len(plan.lines)} lines, {n_targets} targets{note}",
                 fontsize=10)
    bx.set_xlim(-1.1, 1.1)
    bx.set_ylim(-1.1, 1.1)
    bx.set_aspect("equal")
    try:
        with atomic_path(path, "plan picture") as tmp:
            fig.savefig(tmp, dpi=120, format="png")
    finally:
        plt.close(fig)
