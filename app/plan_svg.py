"""The report's plan picture (SVG): the blank outline in the axial plane with the scan lines,
and the lines on the flank in (face, profile) over the contact lines every 1/16 pitch.

The same content as :func:`toothscan.plots.plot_plan` (the PNG of ``toothscan plan --plot``),
drawn without matplotlib: a report is written for every reprocessed run, and matplotlib's
import and drawing cost more than the reconstruction of a 17 x 31 scan.
"""

from __future__ import annotations

import html

import numpy as np

from toothscan.geometry.blank import AxialMap, axial_coordinates
from toothscan.geometry.design import Design
from toothscan.geometry.plan import ScanPlan
from toothscan.svg import FONT, MARGIN, PANEL, Frame, document, segments_path

COLOURS = {"convex": "#1f77b4", "concave": "#d62728", "validation": "#ff7f0e"}
GAP = 90  # px between the two panels


def plan_svg(plan: ScanPlan, design: Design) -> str:
    """A standalone SVG document of ``plan`` on ``design`` (first tooth of the plan)."""
    lines = [line for line in plan.lines if line.tooth == plan.teeth[0]]
    axial = [axial_coordinates(line.points) for line in lines]
    outline_l, outline_r = AxialMap(design.member(plan.member).blank).outline()
    left = _equal_frame(np.concatenate([outline_r, *[r for _, r in axial]]),
                        np.concatenate([outline_l, *[ell for ell, _ in axial]]))
    right = Frame(-1.1, 1.1, -1.1, 1.1, x0=left.x0 + left.w + GAP, w=PANEL[1])
    body = [_polyline(left, outline_r, outline_l, "#4d4d4d", 1.2)]
    if plan.kind == "contact-lines" and plan.member == "gear":
        body.append(_contact_lines(design, lines[0].flank, right))
    body.append(_polyline(right, np.array([-1, 1, 1, -1, -1]), np.array([-1, -1, 1, 1, -1]),
                          "#4d4d4d", 1.2))
    for line, (ell, rad) in zip(lines, axial, strict=True):
        colour = COLOURS.get(line.flank if line.role == "measure" else "validation", "black")
        body += [_polyline(left, rad, ell, colour, 0.8, dots=True),
                 _polyline(right, line.face, line.profile, colour, 0.8, dots=True)]
    note = ", grey: contact lines every 1/16 pitch" if plan.kind == "contact-lines" else ""
    body += [left.axes("R, distance from the axis (mm)", "L, along the axis (mm)",
                       f"{design.name}: {plan.member} axial plane"),
             right.axes("face (toe -1, heel +1)", "profile (root -1, tip +1)",
                        f"{plan.kind}: {len(plan.lines)} lines, {plan.n_targets} targets"),
             _legend(left, lines, note)]
    return document("".join(body), right.x0 + right.w + MARGIN[2],
                    left.y0 + left.h + MARGIN[3] + 20)


def _equal_frame(x: np.ndarray, y: np.ndarray) -> Frame:
    """A frame over the data (x, y) in mm with equal scales on both axes."""
    w, h = PANEL
    cx, cy = 0.5 * (x.min() + x.max()), 0.5 * (y.min() + y.max())
    half = 0.55 * max(np.ptp(x) / w, np.ptp(y) / h, 1e-9)
    return Frame(cx - half * w, cx + half * w, cy - half * h, cy + half * h)


def _polyline(frame: Frame, x: np.ndarray, y: np.ndarray, colour: str, width: float,
              dots: bool = False) -> str:
    sx, sy = frame.px(x, y)
    pts = " ".join(f"{a:.1f},{b:.1f}" for a, b in zip(sx, sy, strict=True))
    out = f'<polyline points="{pts}" fill="none" stroke="{colour}" stroke-width="{width}"/>'
    if dots:
        out += "".join(f'<circle cx="{a:.1f}" cy="{b:.1f}" r="1.4" fill="{colour}"/>'
                       for a, b in zip(sx, sy, strict=True))
    return out


def _contact_lines(design: Design, side: str, frame: Frame) -> str:
    """Level sets of the contact angle psi every 1/16 pitch, grey, on the (face, profile)
    square."""
    from toothscan.geometry.planning import contact_levels
    from toothscan.raster import contour_segments

    field = contact_levels(design, side)
    parts = []
    for level in field.levels:
        seg = contour_segments(field.psi, float(level))  # (column, row) -> (face, profile)
        seg = np.interp(seg, np.arange(field.grid.size), field.grid)
        parts.append(segments_path(seg, frame, 'stroke="#bfbfbf" stroke-width="0.5"'))
    return "".join(parts)


def _legend(frame: Frame, lines: list, note: str) -> str:
    """One entry per (flank, role) drawn, under the panels."""
    kinds = dict.fromkeys((line.flank, line.role) for line in lines)
    y = frame.y0 + frame.h + 50
    parts, x = [], frame.x0
    for side, role in kinds:
        colour = COLOURS.get(side if role == "measure" else "validation", "black")
        text = f"{side} {role} lines"
        parts.append(f'<line x1="{x}" y1="{y - 4}" x2="{x + 16}" y2="{y - 4}" stroke="{colour}" '
                     f'stroke-width="2"/><text x="{x + 20}" y="{y}" {FONT}>'
                     f'{html.escape(text)}</text>')
        x += 30 + 7 * len(text)
    if note:
        parts.append(f'<text x="{x}" y="{y}" {FONT}>{html.escape(note.lstrip(", "))}</text>')
    return "".join(parts)
