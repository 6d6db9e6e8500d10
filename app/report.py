"""The report: one static ``report.html`` for every reconstruction (``reconstruct``,
``reprocess``, ``report`` and ``demo`` all write it with :func:`write_report`).

Design and plan summary with the plan picture, the deviation topography (face x profile, µm)
with the five form terms, the wear segmentation with its area ratio, the comparison table in
the form of the source paper's Table 4 (docs/reconstruction.md, Source), the error plots,
and, for a stored run, its sessions, faults and line timings. It sits beside the
reconstruction's data files (model.json, mesh.ply, ...) and links them.
"""

from __future__ import annotations

import datetime
import html
from pathlib import Path
from typing import TYPE_CHECKING, Any

from toothscan.geometry.plan import ScanPlan

if TYPE_CHECKING:
    from toothscan.rebuild import Rebuilt
    from toothscan.reconstruct.pipeline import Result

# The source paper's Table 4 after 5000 km (area-weighted interpolation, its method).
PAPERS_5000KM = {
    "points": ("135", "231"),
    "meshes": ("112", "314"),
    "time_s": ("3", "8"),
    "area_ratio": ("0 %", "40.1 %"),
    "mean_de_um": ("4.64", "2.42"),
    "max_de_um": ("9.40", "3.57"),
}

ROWS = [
    ("points", "Number of points"),
    ("meshes", "Number of meshes"),
    ("time_s", "Calculation time / s"),
    ("area_ratio", "Area ratio of local segmented regions"),
    ("mean_de_um", "Average absolute error Δe / µm"),
    ("max_de_um", "Maximum absolute error Δe / µm"),
    ("mean_normal_um", "Average normal error / µm"),
    ("max_normal_um", "Maximum normal error / µm"),
    ("mean_true_um", "Average error vs true flank / µm"),
    ("max_true_um", "Maximum error vs true flank / µm"),
    ("validation_points", "Validation points used"),
    ("validation_outside", "Validation points outside the measured area"),
]


def _cell(key: str, value: Any) -> str:
    if value is None:
        return "—"
    if key == "area_ratio":
        return f"{100 * value:.1f} %"
    if key == "time_s":
        return f"{value:.3f}"
    if isinstance(value, float):
        return f"{value:.2f}"
    return str(value)


def comparison_rows(summary: dict[str, Any]) -> list[list[str]]:
    """Rows of the Table-4 comparison: label, baseline, toothscan, the source paper (baseline /
    its method)."""
    rows = []
    for key, label in ROWS:
        base, ours = summary["baseline"].get(key), summary["toothscan"].get(key)
        if base is None and ours is None:
            continue
        papers = PAPERS_5000KM.get(key)
        rows.append([label, _cell(key, base), _cell(key, ours),
                     f"{papers[0]} / {papers[1]}" if papers else "—"])
    return rows


def write_report(result: Result, out_dir: str | Path, *, built: Rebuilt | None = None,
                 source: str = "", step: bool = False) -> dict[str, Path]:
    """The reconstruction's data files, its pictures and the one report page (report.html) in
    ``out_dir``; ``built`` is the stored run it came from (None for a points CSV, named by
    ``source``). Every command that reconstructs writes this same page."""
    from toothscan.maps import result_maps
    from toothscan.reconstruct.outputs import write_json, write_outputs

    out = Path(out_dir)
    files = write_outputs(result, out, step=step)
    files.update(result_maps(result, out))
    plan = None
    if built is not None:
        info = built.info
        if info.get("plan"):
            plan = ScanPlan.from_dict(info["plan"], "stored plan")
        if plan is not None and built.design is not None:
            from toothscan.plots import plot_plan

            files["plan_png"] = out / "plan.png"
            plot_plan(plan, built.design, files["plan_png"])
        files["run"] = out / "run.json"
        write_json(files["run"], {k: v for k, v in info.items() if k != "plan"})
    files["report"] = out / "report.html"
    files["report"].write_text(_html(result, built, source, plan, files))
    return files


def _truth_note(summary: dict[str, Any]) -> str:
    if "segmentation_iou_vs_truth" not in summary:
        return ""
    return (f" Against the simulator's ground truth (true worn area "
            f"{100 * summary['true_wear_area_ratio']:.1f} %): intersection over union "
            f"{summary['segmentation_iou_vs_truth']:.2f}.")


def _table(header: list[str], rows: list[list[str]]) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in row) + "</tr>"
                   for row in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def _when(t: float | None) -> str:
    if t is None:
        return "—"
    return datetime.datetime.fromtimestamp(t, datetime.UTC).strftime("%Y-%m-%d %H:%M:%S UTC")


def _html(result: Result, built: Rebuilt | None, source: str, plan: ScanPlan | None,
          files: dict[str, Path]) -> str:
    summary = result.summary
    images = {k: files[k].name for k in ("plan_png", "deviation_map", "segmentation_map",
                                         "errors_map") if k in files}

    def img(key: str) -> str:
        return f'<p><img src="{images[key]}" alt="{key}"></p>' if key in images else ""

    links = "".join(f'<li><a href="{html.escape(p.name)}">{html.escape(p.name)}</a></li>'
                    for k, p in files.items() if k != "report")
    title = f"run {built.run_id}" if built is not None else Path(source).name or "scan"
    form = [[k.replace("_", " "), f"{v:.3f}"] for k, v in summary["form_terms_um"].items()]
    return f"""<!doctype html>
<html><head><meta charset="utf-8"><title>toothscan report {html.escape(title)}</title>
<style>
body {{ font-family: sans-serif; margin: 2em; max-width: 1200px; }}
table {{ border-collapse: collapse; margin: 0.5em 0 1.5em; }}
td, th {{ padding: 3px 10px; border: 1px solid #bbb; text-align: left; }}
th {{ background: #eee; }} img {{ max-width: 100%; }}
</style></head><body>
<h1>Digital real tooth surface — {html.escape(title)}</h1>
{_header(result, built, source)}
{_design_and_plan(built, plan)}
{img("plan_png")}
<h2>Comparison (the source paper's Table 4)</h2>
<p>Baseline: area-weighted interpolation on the measured mesh. Errors at the validation
lines. Δe = | |p| − |p′| | is the source paper's measure and depends on the origin; the normal
error is the distance from each validation point to the model. Last column: the source
paper's figures after 5000 km (area-weighted / theirs).</p>
{_table(["", "baseline", "toothscan", "source paper 5000 km"], comparison_rows(summary))}
{_flexibility(summary)}
<h2>Deviation topography against {html.escape(result.deviation.reference)}</h2>
<p>Signed normal deviation, µm (material beyond the reference &gt; 0), over face × profile;
split into the five form terms and the residual (wear, pits, noise).</p>
{img("deviation_map")}
{_table(["form term", "µm"], form)}
<h2>Wear segmentation</h2>
<p>Method {html.escape(result.segmentation.method)}: wear area ratio
<b>{100 * result.segmentation.area_ratio:.1f} %</b> of the measured flank.{_truth_note(summary)}
</p>
{img("segmentation_map")}
<h2>Errors at the validation lines</h2>
{img("errors_map") or "<p>No validation lines in this scan.</p>"}
{_run_sections(built.info) if built is not None else ""}
<h2>Files</h2><ul>{links}</ul>
<p><small>Written by toothscan {_when(datetime.datetime.now(datetime.UTC).timestamp())}.
</small></p>
</body></html>
"""


def flexibility_rows(summary: dict[str, Any]) -> list[list[str]]:
    """Rows of the model-flexibility block: the smoothing chosen from the data, its effective
    degrees of freedom, the noise σ̂ from the residuals and the uncertainty band (µm)."""
    sm, band = summary.get("smoothing"), summary.get("band_um")
    if sm is None or band is None:
        return [["fit", "the source paper's near-interpolating net (no smoothing chosen)"]]
    rows = [["fit", f"penalized B-spline, smoothing by {sm['method']}, "
                    f"{sm['net'][0]} × {sm['net'][1]} net"],
            ["effective degrees of freedom", f"{sm['edf']:.1f} of {sm['points']} points"],
            ["smoothing λ along profile / face", f"{sm['lambda_u']:.3g} / {sm['lambda_v']:.3g}"],
            ["sharp features (pits)", f"{sm['sharp_coefficients']} coefficients, "
                                      f"κ = {sm['kappa_sharp']:.3g}"],
            ["noise σ̂ from the residuals", f"{summary['sigma_hat_um']:.3f} µm"],
            [f"uncertainty band ({100 * band['level']:.0f} %), median / p95 / max",
             f"± {band['median']:.2f} / {band['p95']:.2f} / {band['max']:.2f} µm"],
            ["points brought in by local interpolation", str(sm["local_points"])]]
    coverage = summary["toothscan"].get("band_coverage")
    if coverage is not None:
        rows.append(["band covers the true flank (validation points)", f"{100 * coverage:.1f} %"])
    return rows


def _flexibility(summary: dict[str, Any]) -> str:
    return ("<h3>Model flexibility and uncertainty</h3>\n<p>How far to trust the model: the "
            "smoothing chosen from this scan and the pointwise band (deviations.csv, "
            "<code>band_um</code>).</p>\n" + _table(["", ""], flexibility_rows(summary)))


def _header(result: Result, built: Rebuilt | None, source: str) -> str:
    """Who, what and how much: part, operator, tooth and flank, status, lines and points."""
    points = (f"{result.scan.n_lines} lines used to build the model, "
              f"{len(result.scan.centres)} points, probe radius {result.probe_radius:g} mm")
    if built is None:
        return f"<p>Points from {html.escape(source or 'arrays')}: {points}.</p>"
    info = built.info
    part = info.get("part") or {}
    committed = sum(a["status"] == "committed" for a in info["attempts"])
    return (f"<p>Part {html.escape(str(part.get('serial', '—')))}, operator "
            f"{html.escape(info.get('operator') or '—')}, tooth {built.tooth}, "
            f"{html.escape(built.flank)} flank; status <b>{html.escape(info['status'])}</b>. "
            f"{committed} lines committed, {len(built.validation)} validation lines; "
            f"{points}.</p>")


def _design_and_plan(built: Rebuilt | None, plan: ScanPlan | None) -> str:
    if built is None:
        return ""
    design = built.design
    rows = [["design", design.name if design else "(not available)"],
            ["design hash", built.info["design_hash"][:16] or "—"]]
    if design is not None:
        b = design.gear.blank
        rows += [["gear × pinion teeth", f"{b.teeth} × {design.pinion.blank.teeth}"],
                 ["offset", f"{design.offset:g} mm"], ["gear method", b.method]]
    if plan is not None:
        measure = [ln for ln in plan.lines if ln.role == "measure"]
        rows += [["kind", plan.kind], ["member, flank", f"{plan.member}, {plan.flank}"],
                 ["measure lines", f"{len(measure)} × {len(measure[0]) if measure else 0}"],
                 ["validation lines", str(len(plan.lines) - len(measure))],
                 ["probe radius", f"{plan.probe_radius:g} mm"], ["teeth", str(plan.teeth)]]
    return f"<h2>Design and plan</h2>\n{_table(['', ''], rows)}"


def _run_sections(info: dict[str, Any]) -> str:
    """Sessions, faults and line timings of a stored run (from its attempts table)."""
    sessions = [[s["session"], _when(s["started"]), _when(s["stopped"]), s["exit_status"] or
                 "running", s["reason"] or "", s["instrument"].get("model", ""),
                 s["instrument"].get("firmware", "")] for s in info["sessions"]]
    attempts = info["attempts"]
    total = sum(a["ended"] - a["started"] for a in attempts if a["ended"] is not None)
    timing_rows = [[a["line_id"], a["attempt"], a["status"], a["samples"],
                    "—" if a["ended"] is None else f"{a['ended'] - a['started']:.2f}"]
                   for a in attempts]
    faults = [[f["line_id"] if f["line_id"] is not None else "—", f["kind"], f["command"],
               f["detail"], f["action"]] for f in info["faults"]]
    fault_table = (_table(["line", "kind", "command", "detail", "action"], faults) if faults
                   else "<p>None.</p>")
    return f"""<h2>Run</h2>
{_table(["session", "started", "stopped", "exit status", "reason", "instrument", "firmware"],
        sessions)}
<h3>Faults ({len(faults)})</h3>
{fault_table}
<h3>Line timings (total {total:.1f} s)</h3>
{_table(["line", "attempt", "status", "samples", "duration / s"], timing_rows)}"""
