"""The report's maps of a reconstruction (SVG): deviation, segmentation, validation errors.

Each map is drawn over the flank's normalized (face, profile) coordinates, one colour per
triangle of the measured mesh (the mean of its vertices' values); µm on the colour bar.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from toothscan.geometry.files import write_text
from toothscan.reconstruct.pipeline import UM, Result
from toothscan.svg import (
    MARGIN,
    PANEL,
    Frame,
    colour_bar,
    diverging,
    document,
    line_chart,
    triangle_map,
)

AXES = ("face (toe -1 .. heel +1)", "profile (root -1 .. tip +1)")
PANEL_W = MARGIN[0] + PANEL[0] + MARGIN[2]
HEIGHT = MARGIN[1] + PANEL[1] + MARGIN[3]


def result_maps(result: Result, out: Path) -> dict[str, Path]:
    """deviation.svg (deviation, form terms, residual), segmentation.svg and errors.svg (with
    validation lines) in ``out``; returns name -> path."""
    files = {"deviation_map": out / "deviation.svg", "segmentation_map": out / "segmentation.svg"}
    write_text(files["deviation_map"], deviation_map(result), "deviation map")
    write_text(files["segmentation_map"], segmentation_map(result), "segmentation map")
    if result.validation:
        files["errors_map"] = out / "errors.svg"
        write_text(files["errors_map"], errors_chart(result), "errors chart")
    return files


def _frame(k: int = 0, **kw: float) -> Frame:
    return Frame(-1.1, 1.1, -1.1, 1.1, x0=MARGIN[0] + k * PANEL_W, **kw)


def deviation_map(result: Result) -> str:
    """Three panels on one symmetric scale: deviation, its form terms, the residual."""
    dev, faces = result.deviation, result.comp.faces
    xy = np.column_stack([dev.face, dev.profile])
    lim = float(np.abs(dev.d).max() * UM) or 1.0
    body = ""
    panels = ((dev.d, f"deviation from {dev.reference}"), (result.form, "form terms"),
              (dev.d - result.form, "residual (wear, pits, noise)"))
    for k, (values, title) in enumerate(panels):
        colours = diverging(values[faces].mean(axis=1) * UM, -lim, lim)
        body += triangle_map(xy, faces, colours, _frame(k), (*AXES, title))
    x_bar = 3 * PANEL_W + 4
    body += colour_bar(-lim, lim, "µm (material beyond the reference > 0)", x_bar, _frame())
    return document(body, x_bar + 72, HEIGHT)


def segmentation_map(result: Result) -> str:
    """Wear triangles red, the rest blue, with a legend and the wear area ratio."""
    seg, dev = result.segmentation, result.deviation
    xy = np.column_stack([dev.face, dev.profile])
    colours = ["#c0392b" if w else "#5b8fc7" for w in seg.wear]
    title = f"segmentation ({seg.method}): wear area {100 * seg.area_ratio:.1f} %"
    body = triangle_map(xy, result.comp.faces, colours, _frame(), (*AXES, title))
    x = PANEL_W + 4
    body += (f'<rect x="{x}" y="{MARGIN[1]}" width="12" height="12" fill="#c0392b"/>'
             f'<text x="{x + 16}" y="{MARGIN[1] + 10}" font-family="sans-serif" '
             f'font-size="11">wear</text><rect x="{x}" y="{MARGIN[1] + 18}" width="12" '
             f'height="12" fill="#5b8fc7"/><text x="{x + 16}" y="{MARGIN[1] + 28}" '
             'font-family="sans-serif" font-size="11">unworn</text>')
    return document(body, x + 70, HEIGHT)


def errors_chart(result: Result) -> str:
    """Normal distance of each validation point to both models, µm, log scale; points
    outside the measured area are left out (as in the table)."""
    val = result.validation
    n = len(val["normal_mesh"])
    inside = np.asarray(val.get("inside", np.ones(n, dtype=bool)), dtype=bool)
    k = np.arange(n, dtype=float)
    series = []
    for key, name, colour in (("normal_mesh", "baseline (area-weighted)", "#1f77b4"),
                              ("normal_model", "toothscan (NURBS)", "#ff7f0e")):
        e = np.maximum(np.abs(np.asarray(val[key], float)) * UM, 1e-3)
        series.append((k, np.where(inside, e, np.nan), colour, name))
    values = np.concatenate([s[1][np.isfinite(s[1])] for s in series]) if n else np.ones(1)
    lo = np.floor(np.log10(values.min())) if values.size else -1.0
    hi = np.ceil(np.log10(values.max())) if values.size else 1.0
    frame = Frame(-0.5, max(n - 0.5, 0.5), float(lo), float(max(hi, lo + 1)), w=2 * PANEL[0],
                  log_y=True)
    title = (f"error at the validation lines: {int(inside.sum())} points inside the measured "
             f"area, {int((~inside).sum())} outside")
    body = line_chart(series, frame, ("validation point", "normal distance to model, µm", title))
    return document(body, MARGIN[0] + 2 * PANEL[0] + MARGIN[2], HEIGHT)
