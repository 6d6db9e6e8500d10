"""The report's maps of one reconstructed flank (SVG): topography, segmentation, validation
errors.

Maps are drawn over physical axes (mm along the face width from the toe, mm along the
profile from the root: arc lengths on the reference, :class:`FlankAxes`) from the
reconstructed surface sampled on a raster (:class:`SurfaceField`), on a fixed colour scale
(± ``scale`` µm, the same for every flank and every run given the same settings) with the
tolerance band marked on the colour bar and as dashed contours on the map. The
segmentation is drawn on the reconstructed surface's residual (deviation less form terms)
as the smoothed boundary of the wear regions, with a legend.
"""

from __future__ import annotations

import html
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from toothscan.geometry.files import write_text
from toothscan.raster import box_blur, contour_segments
from toothscan.reconstruct.deviations import FORM_TERMS, Flank, form_basis
from toothscan.reconstruct.pipeline import UM, Result
from toothscan.reconstruct.topography import FlankAxes, Topography, sample_surface
from toothscan.report_sections import plain
from toothscan.svg import (
    FONT,
    MARGIN,
    PANEL,
    Frame,
    colour_bar,
    document,
    line_chart,
    raster,
    segments_path,
)

RASTER = (96, 48)  # samples along the face width and along the profile
MAP = (420, 210)  # plot area of a flank map, px
AXES = ("face width from the toe, mm", "profile from the root, mm")
LEGEND_H = 48  # px below the axes for a legend of three lines
ERRORS_W = 460  # plot width of the validation-error chart, px


@dataclass
class SurfaceField:
    """The reconstructed surface on a raster uniform in mm: x (nx,) face mm, y (ny,)
    profile mm, deviation and residual (ny, nx) µm (NaN outside the measured area), and
    the wear indicator (ny, nx) in [0, 1] (smoothed share of wear triangles)."""

    x: np.ndarray
    y: np.ndarray
    deviation: np.ndarray
    residual: np.ndarray
    wear: np.ndarray


def surface_field(result: Result, nominal: Flank | None, axes: FlankAxes,
                  size: tuple[int, int] = RASTER) -> SurfaceField:
    """Sample ``result`` over its measured extent (one call of the model's closest-point
    search for all samples)."""
    dev = result.deviation
    x = np.linspace(axes.face(dev.face.min()), axes.face(dev.face.max()), size[0])
    y = np.linspace(axes.profile(dev.profile.min()), axes.profile(dev.profile.max()), size[1])
    face = np.interp(x, axes.face_mm, axes.levels)
    profile = np.interp(y, axes.profile_mm, axes.levels)
    ff, pp = np.meshgrid(face, profile)
    samples = sample_surface(result, nominal, ff, pp)
    shape = ff.shape
    deviation = samples.deviation.reshape(shape) * UM
    coef = np.array([result.form_terms[k] for k in FORM_TERMS])
    form = (form_basis(ff.ravel(), pp.ravel()) @ coef).reshape(shape) * UM
    faces = result.comp.faces
    share = np.bincount(faces.ravel(), np.repeat(result.segmentation.wear, 3).astype(float),
                        minlength=len(dev.d))
    share /= np.maximum(np.bincount(faces.ravel(), minlength=len(dev.d)), 1)
    wear = box_blur(samples.interpolate(faces, share).reshape(shape), passes=1)
    return SurfaceField(x, y, deviation, deviation - form, wear)


def _frame(field: SurfaceField) -> Frame:
    return Frame(float(field.x[0]), float(field.x[-1]), float(field.y[0]), float(field.y[-1]),
                 w=MAP[0], h=MAP[1])


def _to_data(segments: np.ndarray, field: SurfaceField) -> np.ndarray:
    """Contour segments from (column, row) raster coordinates to (mm, mm)."""
    out = segments.copy()
    out[..., 0] = np.interp(segments[..., 0], np.arange(len(field.x)), field.x)
    out[..., 1] = np.interp(segments[..., 1], np.arange(len(field.y)), field.y)
    return out


def _band(values: np.ndarray, field: SurfaceField, frame: Frame,
          band: tuple[float, ...]) -> str:
    return "".join(segments_path(_to_data(contour_segments(values, b), field), frame,
                                 'stroke="black" stroke-width="1" stroke-dasharray="4 3"')
                   for b in band)


def _legend(frame: Frame, entries: list[str]) -> str:
    y = frame.y0 + frame.h + 50
    return "".join(f'<text x="{frame.x0}" y="{y + 14 * k}" {FONT}>{html.escape(e)}</text>'
                   for k, e in enumerate(entries))


def topography_map(field: SurfaceField, topo: Topography, title: str, scale: float,
                   band: tuple[float, ...]) -> str:
    """Deviation from the reference on the fixed scale, the band's contours, and the grid's
    values printed at their points."""
    frame = _frame(field)
    body = raster(field.deviation, -scale, scale, frame)
    body += _band(field.deviation, field, frame, band)
    gx, gy = np.meshgrid(topo.face_mm, topo.profile_mm)
    sx, sy = frame.px(gx.ravel(), gy.ravel())
    label = topo.spec.n_face <= 11
    for a, b, v in zip(sx, sy, topo.values_um.ravel(), strict=True):
        body += f'<circle cx="{a:.1f}" cy="{b:.1f}" r="1.8" fill="black"/>'
        if label:
            text = "—" if not np.isfinite(v) else plain(v, ".1f")
            body += (f'<text x="{a:.1f}" y="{b - 4:.1f}" text-anchor="middle" '
                     f'font-family="sans-serif" font-size="10">{text}</text>')
    body += frame.axes(*AXES, title)
    x_bar = frame.x0 + frame.w + 10
    body += colour_bar(-scale, scale, "µm, material beyond the reference > 0", x_bar, frame,
                       band)
    entries = [f"colour scale fixed at ± {scale:g} µm",
               f"dots: the {topo.spec.n_face} x {topo.spec.n_profile} grid (µm; — not measured)"]
    if band:
        entries.append("dashed: tolerance band " + " / ".join(f"{b:+g}" for b in band)
                       + " µm (lines on the bar)")
    body += _legend(frame, entries)
    return document(body, x_bar + 72, frame.y0 + frame.h + MARGIN[3] + LEGEND_H)


def segmentation_map(field: SurfaceField, result: Result, title: str, scale: float) -> str:
    """The residual of the reconstructed surface (deviation less form terms) with the
    boundary of the wear regions, smoothed (raster of the share of wear triangles, contour at
    one half)."""
    seg = result.segmentation
    frame = _frame(field)
    body = raster(field.residual, -scale, scale, frame)
    if seg.determined:
        lines = _to_data(contour_segments(field.wear, 0.5), field)
        body += segments_path(lines, frame, 'stroke="black" stroke-width="1.6"')
        entries = [f"black line: boundary of the wear regions (segmentation {seg.method});",
                   f"wear area {100 * seg.area_ratio:.1f} % of the measured flank",
                   "colour: deviation less form terms, µm (wear < 0)"]
    else:
        note = seg.note.split(": ", 1)
        entries = [f"segmentation {note[0]}:", note[-1], "colour: deviation less form terms, µm"]
    body += frame.axes(*AXES, title)
    x_bar = frame.x0 + frame.w + 10
    body += colour_bar(-scale, scale, "µm, residual", x_bar, frame)
    body += _legend(frame, entries)
    return document(body, x_bar + 72, frame.y0 + frame.h + MARGIN[3] + LEGEND_H)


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
    frame = Frame(-0.5, max(n - 0.5, 0.5), float(lo), float(max(hi, lo + 1)), w=ERRORS_W,
                  log_y=True)
    title = (f"validation lines: {int(inside.sum())} points inside the measured area, "
             f"{int((~inside).sum())} outside")
    body = line_chart(series, frame, ("validation point", "normal distance to model, µm", title))
    return document(body, MARGIN[0] + ERRORS_W + MARGIN[2], MARGIN[1] + PANEL[1] + MARGIN[3])


def flank_maps(result: Result, field: SurfaceField, topo: Topography, out: Path, label: str,
               scale: float, band: tuple[float, ...]) -> dict[str, Path]:
    """topography.svg, segmentation.svg and (with validation lines) errors.svg in ``out``."""
    files = {"topography_map": out / "topography.svg",
             "segmentation_map": out / "segmentation.svg"}
    reference = "nominal" if topo.reference == "nominal" else "the best-fit surface"
    write_text(files["topography_map"], topography_map(
        field, topo, f"{label}: deviation from {reference}, µm", scale, band), "topography map")
    write_text(files["segmentation_map"], segmentation_map(
        field, result, f"{label}: wear regions on the reconstructed surface", scale),
        "segmentation map")
    if result.validation:
        files["errors_map"] = out / "errors.svg"
        write_text(files["errors_map"], errors_chart(result), "errors chart")
    return files


def difference_map(x: np.ndarray, y: np.ndarray, values: np.ndarray, grid_x: np.ndarray,
                   grid_y: np.ndarray, grid_um: np.ndarray, scale: float, title: str) -> str:
    """A difference of two runs (``values`` (len(y), len(x)) µm on axes mm, NaN not measured
    in both) on a fixed ± ``scale`` µm, with the grid's values printed at their points."""
    frame = Frame(float(x[0]), float(x[-1]), float(y[0]), float(y[-1]), w=MAP[0], h=MAP[1])
    body = raster(values, -scale, scale, frame)
    gx, gy = np.meshgrid(grid_x, grid_y)
    sx, sy = frame.px(gx.ravel(), gy.ravel())
    for a, b, v in zip(sx, sy, grid_um.ravel(), strict=True):
        text = "—" if not np.isfinite(v) else plain(v, ".1f")
        body += (f'<circle cx="{a:.1f}" cy="{b:.1f}" r="1.8" fill="black"/><text x="{a:.1f}" '
                 f'y="{b - 4:.1f}" text-anchor="middle" font-family="sans-serif" '
                 f'font-size="10">{text}</text>')
    body += frame.axes(*AXES, title)
    x_bar = frame.x0 + frame.w + 10
    body += colour_bar(-scale, scale, "µm, B − A (< 0: B lost material)", x_bar, frame)
    body += _legend(frame, [f"colour scale fixed at ± {scale:g} µm",
                            "blank: not measured in both runs"])
    return document(body, x_bar + 72, frame.y0 + frame.h + MARGIN[3] + LEGEND_H)
