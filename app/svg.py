"""Small SVG charts for the report: raster maps (an embedded PNG) with contours, marks and a
colour bar, and line charts.

Plain functions over arrays that return SVG text, with no plotting library behind them (the
report is written in a fraction of the time matplotlib takes to import). Coordinates are
data units; the charts map them onto pixels with ``nice`` ticks.
"""

from __future__ import annotations

import html
import math
from dataclasses import dataclass

import numpy as np

# Diverging map (blue - white - red) and its anchor positions, as in ColorBrewer's RdBu.
DIVERGING = np.array([[33, 102, 172], [103, 169, 207], [209, 229, 240], [247, 247, 247],
                      [253, 219, 199], [239, 138, 98], [178, 24, 43]], dtype=float)
FONT = 'font-family="sans-serif" font-size="11"'
PANEL = (360, 280)  # plot area, px
MARGIN = (56, 34, 16, 44)  # left, top, right, bottom, px


def nice_ticks(lo: float, hi: float, n: int = 5) -> np.ndarray:
    """About ``n`` round tick values covering [lo, hi]."""
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        return np.array([lo])
    raw = (hi - lo) / max(n - 1, 1)
    mag = 10 ** math.floor(math.log10(raw))
    step = next(s * mag for s in (1, 2, 2.5, 5, 10) if s * mag >= raw)
    first = math.ceil(lo / step - 1e-9) * step
    return np.arange(first, hi + step * 1e-9, step)


def diverging_rgb(values: np.ndarray, vmin: float, vmax: float) -> np.ndarray:
    """RGB (..., 3) in 0..255 of each value on the diverging map over [vmin, vmax]
    (clipped; NaN maps to the middle)."""
    v = np.nan_to_num(np.asarray(values, float), nan=0.5 * (vmin + vmax))
    t = np.clip((v - vmin) / max(vmax - vmin, 1e-300), 0.0, 1.0)
    x = t * (len(DIVERGING) - 1)
    k = np.minimum(x.astype(int), len(DIVERGING) - 2)
    return DIVERGING[k] + (x - k)[..., None] * (DIVERGING[k + 1] - DIVERGING[k])


def diverging(values: np.ndarray, vmin: float, vmax: float) -> list[str]:
    """``#rrggbb`` of each value on the diverging map over [vmin, vmax] (clipped)."""
    rgb = diverging_rgb(np.ravel(values), vmin, vmax)
    return [f"#{r:02x}{g:02x}{b:02x}" for r, g, b in np.rint(rgb).astype(int)]


@dataclass(frozen=True)
class Frame:
    """A plot area at pixel offset (x0, y0) of size (w, h) showing [x_lo, x_hi] x [y_lo, y_hi];
    with ``log_y`` the y range is in decades (log10 of the values)."""

    x_lo: float
    x_hi: float
    y_lo: float
    y_hi: float
    x0: float = MARGIN[0]
    y0: float = MARGIN[1]
    w: float = PANEL[0]
    h: float = PANEL[1]
    log_y: bool = False

    def y_ticks(self) -> list[tuple[float, str]]:
        if self.log_y:
            return [(float(e), f"{10.0 ** e:g}") for e in
                    range(math.ceil(self.y_lo), math.floor(self.y_hi) + 1)]
        return [(float(v), f"{v:g}") for v in nice_ticks(self.y_lo, self.y_hi)]

    def px(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        sx = self.x0 + (np.asarray(x, float) - self.x_lo) / (self.x_hi - self.x_lo) * self.w
        sy = self.y0 + self.h - (np.asarray(y, float) - self.y_lo) / (self.y_hi - self.y_lo) \
            * self.h
        return sx, sy

    def axes(self, x_label: str, y_label: str, title: str) -> str:
        """Box, ticks with values, axis labels and title."""
        parts = [f'<rect x="{self.x0}" y="{self.y0}" width="{self.w}" height="{self.h}" '
                 'fill="none" stroke="#444"/>']
        for v in nice_ticks(self.x_lo, self.x_hi):
            sx, _ = self.px(v, self.y_lo)
            parts.append(f'<line x1="{sx:.1f}" y1="{self.y0 + self.h}" x2="{sx:.1f}" '
                         f'y2="{self.y0 + self.h + 4}" stroke="#444"/><text x="{sx:.1f}" '
                         f'y="{self.y0 + self.h + 15}" text-anchor="middle" {FONT}>{v:g}</text>')
        for v, text in self.y_ticks():
            _, sy = self.px(self.x_lo, v)
            parts.append(f'<line x1="{self.x0 - 4}" y1="{sy:.1f}" x2="{self.x0}" y2="{sy:.1f}" '
                         f'stroke="#444"/><text x="{self.x0 - 6}" y="{sy + 4:.1f}" '
                         f'text-anchor="end" {FONT}>{text}</text>')
        cx, cy = self.x0 + self.w / 2, self.y0 + self.h / 2
        parts.append(f'<text x="{cx}" y="{self.y0 + self.h + 32}" text-anchor="middle" {FONT}>'
                     f'{html.escape(x_label)}</text>')
        lx = self.x0 - 42
        parts.append(f'<text x="{lx}" y="{cy}" text-anchor="middle" {FONT} '
                     f'transform="rotate(-90 {lx} {cy})">{html.escape(y_label)}</text>')
        parts.append(f'<text x="{cx}" y="{self.y0 - 12}" text-anchor="middle" '
                     f'font-family="sans-serif" font-size="13">{html.escape(title)}</text>')
        return "".join(parts)


def raster(field: np.ndarray, vmin: float, vmax: float, frame: Frame) -> str:
    """``field`` (rows bottom to top, NaN transparent) on the diverging map, as an embedded
    PNG filling the frame's data range."""
    from toothscan.raster import png_data_uri

    rgba = np.empty((*field.shape, 4), np.uint8)
    rgba[..., :3] = np.rint(diverging_rgb(field, vmin, vmax)).astype(np.uint8)
    rgba[..., 3] = np.where(np.isfinite(field), 255, 0)
    return (f'<image x="{frame.x0}" y="{frame.y0}" width="{frame.w}" height="{frame.h}" '
            f'preserveAspectRatio="none" href="{png_data_uri(rgba[::-1])}"/>')


def segments_path(segments: np.ndarray, frame: Frame, style: str) -> str:
    """Line segments (S, 2, 2) in data units as one SVG path with ``style`` attributes."""
    if not len(segments):
        return ""
    sx, sy = frame.px(segments[..., 0], segments[..., 1])
    d = "".join(f"M{a:.1f} {b:.1f}L{c:.1f} {e:.1f}"
                for a, b, c, e in zip(sx[:, 0], sy[:, 0], sx[:, 1], sy[:, 1], strict=True))
    return f'<path d="{d}" fill="none" {style}/>'


def colour_bar(vmin: float, vmax: float, label: str, x0: float, frame: Frame,
               marks: tuple[float, ...] = ()) -> str:
    """A vertical bar of the diverging map from vmin (bottom) to vmax (top) at x0 px, with a
    black line across it at each of ``marks`` (a tolerance band)."""
    steps = 64
    edges = np.linspace(vmin, vmax, steps + 1)
    colours = diverging(0.5 * (edges[1:] + edges[:-1]), vmin, vmax)
    h = frame.h / steps
    parts = [f'<rect x="{x0}" y="{frame.y0 + frame.h - (k + 1) * h:.2f}" width="14" '
             f'height="{h + 0.3:.2f}" fill="{c}"/>' for k, c in enumerate(colours)]
    for v in nice_ticks(vmin, vmax):
        y = frame.y0 + frame.h - (v - vmin) / (vmax - vmin) * frame.h
        parts.append(f'<text x="{x0 + 18}" y="{y + 4:.1f}" {FONT}>{v:g}</text>')
    for v in marks:
        y = frame.y0 + frame.h - (v - vmin) / (vmax - vmin) * frame.h
        parts.append(f'<line x1="{x0 - 3}" y1="{y:.1f}" x2="{x0 + 17}" y2="{y:.1f}" '
                     'stroke="black" stroke-width="2"/>')
    cy = frame.y0 + frame.h / 2
    parts.append(f'<text x="{x0 + 58}" y="{cy}" text-anchor="middle" {FONT} '
                 f'transform="rotate(-90 {x0 + 58} {cy})">{html.escape(label)}</text>')
    return "".join(parts)


def line_chart(series: list[tuple[np.ndarray, np.ndarray, str, str]], frame: Frame,
               labels: tuple[str, str, str]) -> str:
    """Series (x, y, colour, legend) as polylines with dots; NaN breaks a line."""
    parts = []
    for k, (x, y, colour, name) in enumerate(series):
        yy = np.log10(y) if frame.log_y else np.asarray(y, float)
        sx, sy = frame.px(x, yy)
        ok = np.isfinite(sy)
        runs = np.split(np.flatnonzero(ok), np.flatnonzero(np.diff(np.flatnonzero(ok)) > 1) + 1)
        for run in runs:
            if len(run):
                pts = " ".join(f"{a:.1f},{b:.1f}" for a, b in zip(sx[run], sy[run], strict=True))
                parts.append(f'<polyline points="{pts}" fill="none" stroke="{colour}"/>')
        parts += [f'<circle cx="{a:.1f}" cy="{b:.1f}" r="1.6" fill="{colour}"/>'
                  for a, b in zip(sx[ok], sy[ok], strict=True)]
        ly = frame.y0 + 14 + 14 * k
        parts.append(f'<line x1="{frame.x0 + 8}" y1="{ly}" x2="{frame.x0 + 24}" y2="{ly}" '
                     f'stroke="{colour}" stroke-width="2"/><text x="{frame.x0 + 28}" '
                     f'y="{ly + 4}" {FONT}>{html.escape(name)}</text>')
    return "".join(parts) + frame.axes(*labels)


def document(body: str, width: float, height: float) -> str:
    """A standalone SVG document."""
    return (f'<svg xmlns="http://www.w3.org/2000/svg" width="{width:.0f}" '
            f'height="{height:.0f}" viewBox="0 0 {width:.0f} {height:.0f}">'
            f'<rect width="100%" height="100%" fill="white"/>{body}</svg>\n')
