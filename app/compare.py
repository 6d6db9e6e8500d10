"""The difference of two stored runs of one design (``toothscan compare``): run B less run A,
flank by flank, on the topography grid and densely for the map.

Both runs are rebuilt against the design's nominal flank (:func:`toothscan.rebuild.rebuild_all`),
so their deviations are distances from the same surface along the same normals at the same
(face, profile) points; their difference is B's material less A's, µm (> 0: B has more metal,
< 0: B lost material, e.g. wear since A). Runs of different designs, teeth or flanks, or
scanned on different grids, are refused (BadInput). The worn area of the difference is the
share of the area measured in both where B lies more than :data:`WORN_UM` below A.
"""

from __future__ import annotations

import html
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from toothscan.geometry.errors import BadInput
from toothscan.geometry.files import output_dir, write_text
from toothscan.reconstruct.deviations import FORM_TERMS
from toothscan.reconstruct.pipeline import UM
from toothscan.reconstruct.topography import GridSpec, reference_axes, sample_surface, topography

if TYPE_CHECKING:
    from toothscan.acquisition.store import RunStore
    from toothscan.rebuild import Rebuilt

WORN_UM = 1.0
"""B lies this far below A (µm) where the difference counts as worn (the simulator's label)."""
DENSE = (120, 60)
"""Samples of the difference map along the face and the profile."""
COMPARE_JSON = "compare.json"
COMPARE_HTML = "compare.html"


@dataclass
class FlankDifference:
    """One (tooth, flank) of B less A: the grid (``a_um``, ``b_um``, ``difference_um``,
    (n_profile, n_face), NaN where not measured in both) on axes mm, the dense difference
    (DENSE[1], DENSE[0]) µm on ``x_mm``, ``y_mm``, and the form terms and wear of each run."""

    tooth: int
    flank: str
    face_mm: np.ndarray
    profile_mm: np.ndarray
    a_um: np.ndarray
    b_um: np.ndarray
    x_mm: np.ndarray
    y_mm: np.ndarray
    dense_um: np.ndarray
    terms_a: dict[str, float]
    terms_b: dict[str, float]
    area_a: float | None
    area_b: float | None

    @property
    def difference_um(self) -> np.ndarray:
        return self.b_um - self.a_um

    def worn(self) -> dict[str, float | None]:
        """Depth and share of the area where B lies below A by more than WORN_UM."""
        both = np.isfinite(self.dense_um)
        loss = -self.dense_um[both]
        worn = loss > WORN_UM
        return {"area_fraction": float(worn.mean()) if both.any() else None,
                "max_depth_um": float(loss.max()) if both.any() else None,
                "mean_depth_um": float(loss[worn].mean()) if worn.any() else 0.0,
                "threshold_um": WORN_UM}

    def to_dict(self) -> dict[str, Any]:
        def cells(values: np.ndarray) -> list[list[float | None]]:
            return [[None if not np.isfinite(v) else round(float(v), 4) for v in row]
                    for row in values]

        dense = self.dense_um[np.isfinite(self.dense_um)]
        return {
            "tooth": self.tooth, "flank": self.flank,
            "grid": {"face_mm": np.round(self.face_mm, 4).tolist(),
                     "profile_mm": np.round(self.profile_mm, 4).tolist(),
                     "a_um": cells(self.a_um), "b_um": cells(self.b_um),
                     "difference_um": cells(self.difference_um)},
            "difference_um": {"rms": _rms(dense), "min": _pick(dense, np.min),
                              "max": _pick(dense, np.max)},
            "form_terms_um": {k: {"a": self.terms_a[k], "b": self.terms_b[k],
                                  "delta": self.terms_b[k] - self.terms_a[k]}
                              for k in FORM_TERMS},
            "wear_area_percent": {"a": _percent(self.area_a), "b": _percent(self.area_b),
                                  "change": None if None in (self.area_a, self.area_b)
                                  else 100.0 * (self.area_b - self.area_a)},  # type: ignore
            "worn_since_a": self.worn(),
        }


@dataclass
class Comparison:
    """Run B less run A (A: the master with ``--master``)."""

    run_a: str
    run_b: str
    design: str
    design_hash: str
    master: bool
    flanks: list[FlankDifference]

    def to_dict(self) -> dict[str, Any]:
        return {"run_a": self.run_a, "run_b": self.run_b, "master": self.master,
                "design": self.design, "design_hash": self.design_hash,
                "sign": "difference = B - A, µm along the nominal normal: < 0 B has less "
                        "material than A (wear), > 0 more",
                "flanks": [f.to_dict() for f in self.flanks]}


def _rms(values: np.ndarray) -> float | None:
    return float(np.sqrt(np.mean(values ** 2))) if len(values) else None


def _pick(values: np.ndarray, fn: Any) -> float | None:
    return float(fn(values)) if len(values) else None


def _percent(ratio: float | None) -> float | None:
    return None if ratio is None else 100.0 * ratio


def compare_runs(store_a: RunStore, run_a: str, store_b: RunStore, run_b: str,
                 design_path: str | Path | None = None, tooth: int | None = None,
                 flank: str | None = None, spec: GridSpec | None = None,
                 master: bool = False) -> Comparison:
    """Rebuild both runs and difference them flank by flank; BadInput (before the work) if
    they are not two runs of one design on the same grid, teeth and flanks."""
    from toothscan.rebuild import rebuild_all

    info_a = store_a.run(store_a.resolve(run_a))
    info_b = store_b.run(store_b.resolve(run_b))
    _check_comparable(info_a, info_b, tooth, flank)
    a = rebuild_all(store_a, info_a["run_id"], design_path, tooth, flank)
    b = rebuild_all(store_b, info_b["run_id"], design_path, tooth, flank)
    if a[0].nominal is None or b[0].nominal is None:
        raise BadInput(f"runs {a[0].run_id} and {b[0].run_id}: their design "
                       f"({info_a['design_hash'][:12] or 'none'}) is not known: give it with "
                       "--design (a comparison needs the nominal flank)")
    spec = spec or GridSpec()
    return Comparison(a[0].run_id, b[0].run_id, a[0].design.name,  # type: ignore[union-attr]
                      info_a["design_hash"], master,
                      [_difference(x, y, spec) for x, y in zip(a, b, strict=True)])


def _check_comparable(a: dict[str, Any], b: dict[str, Any], tooth: int | None,
                      flank: str | None) -> None:
    names = f"runs {a['run_id']} and {b['run_id']}"
    ha, hb = a["design_hash"], b["design_hash"]
    if ha != hb:
        raise BadInput(f"{names} are of different designs (hash {ha[:12] or 'none'} vs "
                       f"{hb[:12] or 'none'}): not comparable")
    sides_a, sides_b = _sides(a, tooth, flank), _sides(b, tooth, flank)
    if sides_a != sides_b:
        raise BadInput(f"{names} measured different teeth or flanks ({_side_text(sides_a)} "
                       f"vs {_side_text(sides_b)}): choose one with --tooth / --flank")
    for side in sides_a:
        ga, gb = _scan_grid(a, side), _scan_grid(b, side)
        if ga != gb:
            raise BadInput(f"{names} were scanned on different grids ({ga} vs {gb}): not "
                           "comparable")


def _sides(info: dict[str, Any], tooth: int | None, flank: str | None) -> list[tuple[int, str]]:
    """The (tooth, flank) the run measured (committed lines), of those chosen."""
    return sorted({(li["tooth"], li["flank"]) for li in info["lines"]
                   if li["committed"] is not None and tooth in (None, li["tooth"])
                   and flank in (None, li["flank"])})


def _side_text(sides: list[tuple[int, str]]) -> str:
    return ", ".join(f"tooth {t} {f}" for t, f in sides) or "none"


def _scan_grid(info: dict[str, Any], side: tuple[int, str]) -> str:
    """The scan's layout on one flank: measure lines x targets (and validation lines)."""
    lines = [li for li in info["lines"] if (li["tooth"], li["flank"]) == side]
    measure = [li["n_targets"] for li in lines if li.get("role", "measure") == "measure"]
    n_val = len(lines) - len(measure)
    points = "/".join(str(n) for n in sorted(set(measure)))
    return f"{len(measure)} lines x {points} points" + (f" + {n_val} validation lines"
                                                         if n_val else "")


def _difference(a: Rebuilt, b: Rebuilt, spec: GridSpec) -> FlankDifference:
    axes = reference_axes(a.result, a.nominal)
    ta = topography(a.result, a.nominal, spec, axes)
    tb = topography(b.result, b.nominal, spec, axes)
    face = np.linspace(-1.0, 1.0, DENSE[0])
    profile = np.linspace(-1.0, 1.0, DENSE[1])
    ff, pp = np.meshgrid(face, profile)
    dense = (sample_surface(b.result, b.nominal, ff, pp).deviation
             - sample_surface(a.result, a.nominal, ff, pp).deviation).reshape(ff.shape) * UM
    if not np.isfinite(dense).any():
        raise BadInput(f"runs {a.run_id} and {b.run_id}: no area of tooth {a.tooth} {a.flank} "
                       "is measured in both: nothing to compare")
    return FlankDifference(
        a.tooth, a.flank, ta.face_mm, ta.profile_mm, ta.values_um, tb.values_um,
        axes.face(face), axes.profile(profile), dense,
        {k: float(a.result.form_terms[k] * UM) for k in FORM_TERMS},
        {k: float(b.result.form_terms[k] * UM) for k in FORM_TERMS},
        a.result.summary["segmentation"]["area_ratio"],
        b.result.summary["segmentation"]["area_ratio"])


# ---- files ---------------------------------------------------------------------------------

def write_comparison(comp: Comparison, out: str | Path, scale_um: float | None = None
                     ) -> dict[str, Path]:
    """compare.json, compare.html and one difference map per flank in ``out``."""
    import json

    from toothscan.maps import difference_map

    folder = output_dir(out)
    scale = scale_um or _scale(comp)
    files = {"json": write_text(folder / COMPARE_JSON,
                                json.dumps(comp.to_dict(), indent=1, allow_nan=False) + "\n")}
    maps = []
    for f in comp.flanks:
        name = f"difference-tooth{f.tooth}-{f.flank}.svg"
        write_text(folder / name, difference_map(f.x_mm, f.y_mm, f.dense_um, f.face_mm,
                                                 f.profile_mm, f.difference_um, scale,
                                                 f"tooth {f.tooth}, {f.flank}: B − A, µm"))
        maps.append(name)
    files["html"] = write_text(folder / COMPARE_HTML, _page(comp, maps, scale))
    return files


def _scale(comp: Comparison) -> float:
    """± µm of the maps: the largest difference, rounded up to 1, 2 or 5 x 10^k."""
    peak = max((np.nanmax(np.abs(f.dense_um)) for f in comp.flanks
                if np.isfinite(f.dense_um).any()), default=1.0)
    for step in (1, 2, 5, 10, 20, 50, 100, 200, 500):
        if peak <= step:
            return float(step)
    return float(np.ceil(peak))


def _e(value: Any) -> str:
    return html.escape(str(value))


def _num(value: float | None, fmt: str = "+.3f") -> str:
    return "—" if value is None else format(value, fmt).replace("-", "−")


def _page(comp: Comparison, maps: list[str], scale: float) -> str:
    role = "master" if comp.master else "A"
    head = (f"<h1>Comparison — run {_e(comp.run_b)} against {role} {_e(comp.run_a)}</h1>"
            f"<table><tr><td>A{' (master)' if comp.master else ''}</td><td>{_e(comp.run_a)}"
            f"</td></tr><tr><td>B</td><td>{_e(comp.run_b)}</td></tr><tr><td>design</td><td>"
            f"{_e(comp.design)}, hash <code>{_e(comp.design_hash[:16])}</code></td></tr></table>"
            "<p>Difference = B − A, µm along the nominal normal: &lt; 0 B has less material "
            f"than A (wear), &gt; 0 more. Maps on a fixed scale of ± {scale:g} µm; a place "
            "not measured in both runs is blank (—).</p>")
    body = [_flank_html(f, m) for f, m in zip(comp.flanks, maps, strict=True)]
    return ("<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\"><title>toothscan compare "
            f"{_e(comp.run_b)} - {_e(comp.run_a)}</title><style>body{{font-family:sans-serif;"
            "margin:2em}table{border-collapse:collapse}td,th{border:1px solid #bbb;"
            "padding:2px 6px;text-align:right}</style></head><body>"
            + head + "".join(body) + "</body></html>\n")


def _flank_html(f: FlankDifference, svg_name: str) -> str:
    d = f.to_dict()
    grid = "".join(
        f"<tr><th>{p:.1f}</th>" + "".join(f"<td>{_num(v, '+.2f')}</td>"
                                           for v in f.difference_um[k]) + "</tr>"
        for k, p in reversed(list(enumerate(f.profile_mm))))
    grid_head = "<tr><th>profile \\ face mm</th>" + "".join(f"<th>{x:.1f}</th>"
                                                          for x in f.face_mm) + "</tr>"
    terms = "".join(f"<tr><th>{_e(k)}</th><td>{_num(v['a'])}</td><td>{_num(v['b'])}</td>"
                    f"<td>{_num(v['delta'])}</td></tr>" for k, v in d["form_terms_um"].items())
    wear, worn = d["wear_area_percent"], d["worn_since_a"]
    return (f"<h2>Tooth {f.tooth}, {_e(f.flank)}</h2>"
            f'<p><img src="{_e(svg_name)}" alt="difference map"></p>'
            f"<h3>Difference on the grid, µm</h3><table>{grid_head}{grid}</table>"
            "<h3>Form terms, µm</h3><table><tr><th></th><th>A</th><th>B</th><th>B − A</th>"
            f"</tr>{terms}</table>"
            "<h3>Wear</h3><table>"
            f"<tr><th>wear area of A, %</th><td>{_num(wear['a'], '.1f')}</td></tr>"
            f"<tr><th>wear area of B, %</th><td>{_num(wear['b'], '.1f')}</td></tr>"
            f"<tr><th>change, percentage points</th><td>{_num(wear['change'], '+.1f')}</td></tr>"
            f"<tr><th>B below A by more than {worn['threshold_um']:g} µm, % of the area "
            f"measured in both</th><td>{_num(_percent(worn['area_fraction']), '.1f')}</td></tr>"
            f"<tr><th>deepest loss B − A, µm</th><td>{_num(worn['max_depth_um'], '.2f')}</td>"
            "</tr></table>")
