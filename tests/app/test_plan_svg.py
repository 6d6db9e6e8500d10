"""The report's plan picture (SVG, no matplotlib): every scan line drawn in both panels, inside
the picture, with its legend; contact lines behind a contact-line plan only."""

from __future__ import annotations

from xml.etree import ElementTree

import numpy as np
import pytest

from toothscan.geometry.planning import contact_line_plan, grid_plan
from toothscan.plan_svg import plan_svg

SVG = "{http://www.w3.org/2000/svg}"


def _points(polyline: ElementTree.Element) -> np.ndarray:
    return np.array([[float(v) for v in p.split(",")]
                     for p in polyline.get("points").split()])


@pytest.mark.parametrize("kind", ["contact-lines", "grid"])
def test_every_line_is_drawn_inside_the_picture(hypoid, kind):
    plan = (contact_line_plan(hypoid, "both", lines=9, points=11, validation=2)
            if kind == "contact-lines" else grid_plan(hypoid, "pinion", "convex", rows=5, cols=9))
    root = ElementTree.fromstring(plan_svg(plan, hypoid))
    assert root.tag == f"{SVG}svg"
    width, height = float(root.get("width")), float(root.get("height"))
    polylines = root.findall(f"{SVG}polyline")
    first = [line for line in plan.lines if line.tooth == plan.teeth[0]]
    assert len(polylines) == 2 * len(first) + 2  # both panels, the blank outline and the box
    for polyline in polylines:
        xy = _points(polyline)
        assert np.all((xy >= 0) & (xy <= [width, height])), polyline.get("stroke")
    # the flank panel keeps the order of the targets along each line
    drawn = [_points(p) for p in polylines[2:]][1::2]  # (axial, flank) pairs after the box
    for line, xy in zip(first, drawn, strict=True):
        assert np.array_equal(np.argsort(xy[:, 0], kind="stable"),
                              np.argsort(line.face, kind="stable"))
    text = " ".join(t.text or "" for t in root.iter(f"{SVG}text"))
    for side, role in {(line.flank, line.role) for line in first}:
        assert f"{side} {role} lines" in text
    contours = [p for p in root.findall(f"{SVG}path") if "#bfbfbf" in (p.get("stroke") or "")]
    assert bool(contours) == (kind == "contact-lines")
    assert ("1/16 pitch" in text) == (kind == "contact-lines")
