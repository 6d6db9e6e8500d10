"""Data files of a reconstruction: model.json, mesh.ply, segmentation.json, deviations.csv
and summary.json (and model.step where the CAD extra is installed); no plots, no HTML (the
application shell's report adds those).

Lengths in the files are mm; deviations and errors are µm.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np

from toothscan.geometry.files import atomic_path, atomic_write, output_dir, write_text
from toothscan.reconstruct.mesh import write_ply
from toothscan.reconstruct.nurbs import NurbsSurface
from toothscan.reconstruct.pipeline import UM, Result


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def json_text(data: Any) -> str:
    """``data`` as the JSON text of the data files (numpy arrays and scalars as lists and
    numbers, one-space indent, a final newline)."""
    return json.dumps(_jsonable(data), indent=1) + "\n"


def write_json(path: Path, data: Any) -> None:
    """Write ``data`` as JSON, atomically."""
    write_text(path, json_text(data), path.name)


def write_outputs(result: Result, out_dir: str | Path, step: bool = False) -> dict[str, Path]:
    """Write the data files of ``result`` into ``out_dir``; returns name -> path.

    ``step`` also writes model.step when cadquery-ocp is importable (skipped otherwise;
    ``summary.json`` says which).
    """
    out = output_dir(out_dir)
    files: dict[str, Path] = {}
    files["model"] = out / "model.json"
    write_json(files["model"], result.model.to_dict())
    files["mesh"] = out / "mesh.ply"
    with atomic_path(files["mesh"], "mesh") as tmp:
        write_ply(tmp, result.comp.points, result.comp.faces)
    seg = result.segmentation
    files["segmentation"] = out / "segmentation.json"
    write_json(files["segmentation"], {
        "method": seg.method,
        "area_ratio": seg.area_ratio if seg.determined else None,
        "determined": seg.determined,
        "why_not": seg.note,
        "labels": seg.labels,
        "wear": seg.wear.astype(int),
        "thresholds": seg.thresholds,
        "note": "one label per triangle of mesh.ply (-1 = wear region, else smooth region id)",
    })
    files["deviations"] = out / "deviations.csv"
    _write_deviations(result, files["deviations"])
    summary = dict(result.summary)
    if step:
        step_path = out / "model.step"
        summary["step"] = "written" if write_step(result.model, step_path) else (
            "skipped: cadquery-ocp is not installed")
        if step_path.exists():
            files["step"] = step_path
    files["summary"] = out / "summary.json"
    write_json(files["summary"], summary)
    return files


def _write_deviations(result: Result, path: Path) -> None:
    scan, comp, dev = result.scan, result.comp, result.deviation
    wear_v = result.segmentation.wear_vertices(comp.faces, len(comp.points))
    line = scan.line_ids[scan.line_of_point()]
    with atomic_write(path, "deviations", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["line", "index", "x", "y", "z", "nx", "ny", "nz", "face", "profile",
                    "deviation_um", "form_um", "residual_um", "wear", "band_um"])
        band = result.band(result.uv)
        band_txt = [""] * len(comp.points) if band is None else [f"{b * UM:.4f}" for b in band]
        rows = zip(line, scan.index, comp.points, comp.normals, dev.face, dev.profile, dev.d,
                   result.form, wear_v, band_txt, strict=True)
        for ln, ix, p, n, f, pr, d, fm, wv, bt in rows:
            w.writerow([int(ln), int(ix), *(f"{v:.6f}" for v in p), *(f"{v:.8f}" for v in n),
                        f"{f:.6f}", f"{pr:.6f}", f"{d * UM:.4f}", f"{fm * UM:.4f}",
                        f"{(d - fm) * UM:.4f}", int(wv), bt])


def write_step(model: NurbsSurface, path: Path) -> bool:
    """Write the NURBS surface as a STEP face with cadquery-ocp; False if it is missing."""
    try:
        from OCP.BRepBuilderAPI import BRepBuilderAPI_MakeFace
        from OCP.Geom import Geom_BSplineSurface
        from OCP.gp import gp_Pnt
        from OCP.STEPControl import STEPControl_AsIs, STEPControl_Writer
        from OCP.TColgp import TColgp_Array2OfPnt
        from OCP.TColStd import TColStd_Array1OfInteger, TColStd_Array1OfReal, TColStd_Array2OfReal
    except ImportError:
        return False
    nu, nv = model.shape
    poles = TColgp_Array2OfPnt(1, nu, 1, nv)
    weights = TColStd_Array2OfReal(1, nu, 1, nv)
    for i in range(nu):
        for j in range(nv):
            poles.SetValue(i + 1, j + 1, gp_Pnt(*map(float, model.control[i, j])))
            weights.SetValue(i + 1, j + 1, float(model.weights[i, j]))

    def knots(t: np.ndarray) -> tuple[Any, Any]:
        val, mult = np.unique(t, return_counts=True)
        kv = TColStd_Array1OfReal(1, len(val))
        km = TColStd_Array1OfInteger(1, len(val))
        for k, (a, b) in enumerate(zip(val, mult, strict=True)):
            kv.SetValue(k + 1, float(a))
            km.SetValue(k + 1, int(b))
        return kv, km

    ku, mu = knots(model.knots_u)
    kv, mv = knots(model.knots_v)
    surface = Geom_BSplineSurface(poles, weights, ku, kv, mu, mv, model.degree, model.degree)
    face = BRepBuilderAPI_MakeFace(surface, 1e-6).Face()
    writer = STEPControl_Writer()
    writer.Transfer(face, STEPControl_AsIs)
    with atomic_path(path, "STEP model") as tmp:
        writer.Write(str(tmp))
    return True
