"""Files of a reconstruction: model.json, mesh.ply, segmentation.json, deviations.csv,
summary.json, PNG maps and report.html (and model.step where the CAD extra is installed).

Lengths in the files are mm; deviations and errors are µm.
"""

from __future__ import annotations

import csv
import html
import json
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.tri as mtri  # noqa: E402
import numpy as np  # noqa: E402

from toothscan.reconstruct.mesh import to_trimesh  # noqa: E402
from toothscan.reconstruct.nurbs import NurbsSurface  # noqa: E402
from toothscan.reconstruct.pipeline import UM, Result  # noqa: E402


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


def write_json(path: Path, data: Any) -> None:
    path.write_text(json.dumps(_jsonable(data), indent=1) + "\n")


def write_outputs(result: Result, out_dir: str | Path, step: bool = False) -> dict[str, Path]:
    """Write every output file of ``result`` into ``out_dir``; returns name -> path.

    ``step`` also writes model.step when cadquery-ocp is importable (skipped otherwise;
    ``summary.json`` says which).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files: dict[str, Path] = {}
    files["model"] = out / "model.json"
    write_json(files["model"], result.model.to_dict())
    files["mesh"] = out / "mesh.ply"
    to_trimesh(result.comp.points, result.comp.faces).export(files["mesh"])
    seg = result.segmentation
    files["segmentation"] = out / "segmentation.json"
    write_json(files["segmentation"], {
        "method": seg.method,
        "area_ratio": seg.area_ratio,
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
    files.update(_plots(result, out))
    files["report"] = out / "report.html"
    _report(result, summary, files, files["report"])
    return files


def _write_deviations(result: Result, path: Path) -> None:
    scan, comp, dev = result.scan, result.comp, result.deviation
    wear_v = result.segmentation.wear_vertices(comp.faces, len(comp.points))
    line = scan.line_ids[scan.line_of_point()]
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["line", "index", "x", "y", "z", "nx", "ny", "nz", "face", "profile",
                    "deviation_um", "form_um", "residual_um", "wear"])
        rows = zip(line, scan.index, comp.points, comp.normals, dev.face, dev.profile, dev.d,
                   result.form, wear_v, strict=True)
        for ln, ix, p, n, f, pr, d, fm, wv in rows:
            w.writerow([int(ln), int(ix), *(f"{v:.6f}" for v in p), *(f"{v:.8f}" for v in n),
                        f"{f:.6f}", f"{pr:.6f}", f"{d * UM:.4f}", f"{fm * UM:.4f}",
                        f"{(d - fm) * UM:.4f}", int(wv)])


def _plots(result: Result, out: Path) -> dict[str, Path]:
    dev, faces = result.deviation, result.comp.faces
    tri = mtri.Triangulation(dev.face, dev.profile, faces)
    files: dict[str, Path] = {}
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2), constrained_layout=True)
    lim = float(np.abs(dev.d).max() * UM) or 1.0
    for ax, values, title in ((axes[0], dev.d, "deviation from " + dev.reference),
                              (axes[1], result.form, "form terms"),
                              (axes[2], dev.d - result.form, "residual (wear, pits, noise)")):
        im = ax.tripcolor(tri, values * UM, shading="gouraud", cmap="RdBu_r", vmin=-lim,
                          vmax=lim)
        ax.set_title(title)
        ax.set_xlabel("face (toe -1 .. heel +1)")
        ax.set_ylabel("profile (root -1 .. tip +1)")
    fig.colorbar(im, ax=axes, label="µm (material beyond nominal > 0)")
    files["deviation_png"] = out / "deviation.png"
    fig.savefig(files["deviation_png"], dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6.5, 4.2), constrained_layout=True)
    seg = result.segmentation
    ax.tripcolor(tri, facecolors=seg.wear.astype(float), cmap="coolwarm", vmin=0, vmax=1,
                 edgecolors="k", linewidth=0.1)
    ax.set_title(f"segmentation ({seg.method}): wear area {100 * seg.area_ratio:.1f} %")
    ax.set_xlabel("face (toe -1 .. heel +1)")
    ax.set_ylabel("profile (root -1 .. tip +1)")
    files["segmentation_png"] = out / "segmentation.png"
    fig.savefig(files["segmentation_png"], dpi=110)
    plt.close(fig)

    val = result.validation
    if val:
        fig, ax = plt.subplots(figsize=(8, 4.6), layout="constrained")
        k = np.arange(len(val["normal_mesh"]))
        inside = np.asarray(val.get("inside", np.ones(len(k), dtype=bool)), dtype=bool)
        for key, label, colour in (("normal_mesh", "baseline (area-weighted)", "C0"),
                                   ("normal_model", "toothscan (NURBS)", "C1")):
            e = np.maximum(np.abs(val[key]) * UM, 1e-3)
            ax.plot(k, np.where(inside, e, np.nan), ".-", color=colour, label=label)
            if not inside.all():
                ax.plot(k[~inside], e[~inside], "x", color=colour,
                        label=f"{label.split()[0]}, outside (not in the table)")
        ax.set_yscale("log")
        ax.set_xlabel("validation point")
        ax.set_ylabel("normal distance to model, µm")
        fig.legend(fontsize="small", loc="outside lower center", ncols=2)
        ax.set_title(f"error at the validation lines: {int(inside.sum())} points inside the "
                     f"measured area, {int((~inside).sum())} outside")
        files["errors_png"] = out / "errors.png"
        fig.savefig(files["errors_png"], dpi=110)
        plt.close(fig)
    return files


def _report(result: Result, summary: dict, files: dict[str, Path], path: Path) -> None:
    keys = ["points", "meshes", "time_s", "area_ratio", "mean_de_um", "max_de_um",
            "mean_normal_um", "max_normal_um", "mean_true_um", "max_true_um",
            "validation_points", "validation_outside"]
    rows = []
    for key in keys:
        if key not in summary["baseline"] and key not in summary["toothscan"]:
            continue
        cells = [summary[m].get(key) for m in ("baseline", "toothscan")]
        txt = ["n/a" if c is None else (f"{c:.4g}" if isinstance(c, float) else str(c))
               for c in cells]
        rows.append(f"<tr><td>{key}</td><td>{txt[0]}</td><td>{txt[1]}</td></tr>")
    form = "".join(f"<tr><td>{html.escape(k)}</td><td>{v:.3f}</td></tr>"
                   for k, v in summary["form_terms_um"].items())
    links = "".join(f'<li><a href="{p.name}">{p.name}</a></li>' for p in files.values()
                    if p != path)
    images = "".join(f'<p><img src="{files[k].name}" style="max-width:100%"></p>'
                     for k in ("deviation_png", "segmentation_png", "errors_png") if k in files)
    path.write_text(f"""<!doctype html>
<html><head><meta charset="utf-8"><title>toothscan reconstruction</title>
<style>body{{font-family:sans-serif;margin:2em}}td,th{{padding:2px 10px;border:1px solid #ccc}}
table{{border-collapse:collapse;margin-bottom:1em}}</style></head><body>
<h1>Digital real tooth surface</h1>
<p>{result.scan.n_lines} lines, {len(result.scan.centres)} points, probe radius
{result.probe_radius:g} mm, reference: {html.escape(result.deviation.reference)},
segmentation: {html.escape(result.segmentation.method)}.</p>
<h2>Comparison (errors in µm)</h2>
<table><tr><th></th><th>baseline (area-weighted)</th><th>toothscan</th></tr>{''.join(rows)}</table>
<h2>Form terms (µm)</h2><table>{form}</table>
{images}
<h2>Files</h2><ul>{links}</ul>
</body></html>
""")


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
    writer.Write(str(path))
    return True
