"""Corrective machine settings for a stored run: the Python API behind ``toothscan correct``.

The run's flanks are rebuilt (:func:`toothscan.rebuild.rebuild`, the live path offline); their
normal deviations against the design, with the reconstruction's wear segmentation as the
first guess of the worn points, go to :func:`toothscan.geometry.correction.fit_correction`.
The form part before and after (predicted) is the reconstruction's own form split
(docs/reconstruction.md, form terms) of the measured deviation and of what the correction
leaves. :func:`write_correction` writes the corrected design and ``correction.json``
(docs/closed-loop.md).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from toothscan.acquisition.store import RunStore
from toothscan.geometry.correction import Correction, FlankData, fit_correction, unknowns
from toothscan.geometry.design import Design
from toothscan.geometry.errors import BadInput
from toothscan.geometry.files import check_output, output_dir, write_text
from toothscan.geometry.variables import changed_design, default_variables, value
from toothscan.rebuild import Rebuilt, rebuild, run_design
from toothscan.rebuild import run_member as member_of

UM = 1e3
CORRECTION_JSON = "correction.json"


@dataclass
class FormStats:
    """RMS and largest |value| of a deviation, µm."""

    rms_um: float
    max_um: float

    @classmethod
    def of(cls, x: np.ndarray) -> FormStats:
        x = np.asarray(x, float)
        return cls(float(np.sqrt(np.mean(x * x))) * UM, float(np.max(np.abs(x))) * UM)


@dataclass
class RunCorrection:
    """A correction computed from a stored run, with what it was computed from."""

    run_id: str
    design: Design
    member: str
    rebuilt: list[Rebuilt]
    correction: Correction
    form_before: dict[str, FormStats]
    form_after: dict[str, FormStats]
    residual: dict[str, FormStats]
    wear_area: float | None


def _sides(info: dict[str, Any], flank: str | None) -> list[tuple[int, str]]:
    """Committed (tooth, flank) of the run, restricted to ``flank`` (concave|convex|both)."""
    combos = sorted({(li["tooth"], li["flank"]) for li in info["lines"]
                     if li["committed"] is not None})
    want = ("concave", "convex") if flank in (None, "both") else (flank,)
    chosen = [c for c in combos if c[1] in want]
    if not chosen:
        raise BadInput(f"run {info['run_id']}: no committed lines on the "
                       f"{' or '.join(want)} flank (it has {sorted({c[1] for c in combos})})")
    return chosen


@dataclass
class Measured:
    """A stored run rebuilt for a correction: its design and member, the (tooth, flank)
    reconstructions, and the variables asked (validated before any rebuild)."""

    run_id: str
    design: Design
    member: str
    rebuilt: list[Rebuilt]
    variables: list[str]


def measured(store: RunStore, run: str, design_path: str | Path | None = None,
             member: str | None = None, flank: str | None = None,
             design: Design | None = None, variables: Sequence[str] | None = None,
             free: Sequence[str] = ()) -> Measured:
    """Rebuild the run's flanks (the design from ``design``, else the file ``design_path``,
    else the run's shipped example); ``variables`` default to every setting it holds."""
    run_id = store.resolve(run)
    info = store.run(run_id)
    if design is not None and info["design_hash"] and design.hash != info["design_hash"]:
        raise BadInput(f"{design.source}: design {design.hash[:12]} is not the run's design "
                       f"{info['design_hash'][:12]}")
    design = design or run_design(info, design_path)
    if design is None:
        raise BadInput(f"run {run_id}: its design ({info['design_hash'][:12] or 'none'}) is "
                       "not a shipped example: give it with --design")
    run_member = member_of(info)
    if member is not None and member != run_member:
        raise BadInput(f"run {run_id} measured the {run_member}, not the {member}")
    combos = _sides(info, flank)
    sides = sorted({side for _, side in combos})
    names = list(variables) if variables else default_variables(design.member(run_member),
                                                                 sides)
    unknowns(design.member(run_member), sides, names, free)
    rebuilt = [rebuild(store, run_id, tooth=tooth, flank=side, design=design)
               for tooth, side in combos]
    return Measured(run_id, design, run_member, rebuilt, names)


def _flank_data(rebuilt: Sequence[Rebuilt]) -> list[FlankData]:
    out = []
    for side in ("concave", "convex"):
        parts = [b.result for b in rebuilt if b.flank == side]
        if not parts:
            continue
        worn = [r.segmentation.wear_vertices(r.comp.faces, len(r.comp.points)) for r in parts]
        out.append(FlankData(
            side, np.concatenate([r.deviation.face for r in parts]),
            np.concatenate([r.deviation.profile for r in parts]),
            np.concatenate([r.deviation.d for r in parts]), np.concatenate(worn)))
    return out


def form_of(rebuilt: Sequence[Rebuilt]) -> dict[str, FormStats]:
    """The reconstruction's form part of each flank (all teeth together)."""
    sides = sorted({b.flank for b in rebuilt})
    return {s: FormStats.of(np.concatenate([b.result.form for b in rebuilt if b.flank == s]))
            for s in sides}


def correct_run(store: RunStore, run: str, design_path: str | Path | None = None,
                member: str | None = None, flank: str | None = None,
                variables: Sequence[str] | None = None, free: Sequence[str] = (),
                design: Design | None = None) -> RunCorrection:
    """Rebuild the run's flanks and fit the correction (docs/closed-loop.md)."""
    from toothscan.reconstruct.deviations import split_form

    m = measured(store, run, design_path, member, flank, design, variables, free)
    run_id, design, member, rebuilt = m.run_id, m.design, m.member, m.rebuilt
    data = _flank_data(rebuilt)
    noise = max(b.result.summary["sigma_um"] for b in rebuilt) / UM
    corr = fit_correction(design, member, data, m.variables, free, noise)
    before, after, resid = form_of(rebuilt), {}, {}
    for fd in data:
        on = corr.side_of_point == fd.side
        unworn = corr.weights[on] == 1.0
        _, left = split_form(fd.face, fd.profile, corr.residual[on], unworn, corr.sigma)
        after[fd.side] = FormStats.of(left)
        resid[fd.side] = FormStats.of(corr.residual[on & (corr.weights == 1.0)])
    areas = [b.result.summary["area_ratio"] for b in rebuilt]
    area = None if None in areas else float(np.mean(areas))  # None: not determined
    return RunCorrection(run_id, design, member, rebuilt, corr, before, after, resid, area)


def amount(x: float, unit: str) -> str:
    """A correction as an operator reads it: mm to 0.01 µm, degrees to 1e-6, the ratio of
    roll in exponent form."""
    if unit == "ratio":
        return f"{x:+.3e}"
    return f"{x:+.5f} mm" if unit == "mm" else f"{x:+.6f} deg"


def summary_line(rc: RunCorrection) -> str:
    """The plain one-line summary for the operator."""
    corr = rc.correction
    kept = corr.kept
    moves = ", ".join(f"{e.unknown.label} {amount(e.correction, e.unknown.unit)}"
                      for e in kept if e.correction != 0.0) or "no change"
    rms = [rc.form_before[s].rms_um for s in corr.sides]
    rms_after = [rc.form_after[s].rms_um for s in corr.sides]
    flanks = " and ".join(corr.sides)
    text = (f"{rc.member} {flanks}: {len(kept)} of {len(corr.estimates)} settings solved for "
            f"({moves}); form RMS {max(rms):.2f} µm -> {max(rms_after):.2f} µm predicted")
    if corr.worn:
        text += (f"; the run is worn ({100 * corr.worn_fraction:.0f} % of the points up to "
                 f"{corr.wear_depth * UM:.1f} µm below the unworn flank): wear is not a machine "
                 "error and is kept out of the fit")
    return text


def header(rc: RunCorrection, source: str) -> str:
    """The corrected design's header comment: the run and the corrections."""
    lines = [f"Corrected by `toothscan correct` from run {rc.run_id} of {source}",
             f"(design {rc.design.name}, {rc.design.hash[:12]}): only these settings differ.",
             "Each change is the correction, ± its 1-sigma uncertainty from the measurement:"]
    for e in rc.correction.kept:
        flanks = " and ".join(f"[{rc.member}.{s}]" for s in e.unknown.sides)
        lines.append(f"  {e.unknown.name} {amount(e.correction, e.unknown.unit)} "
                     f"± {e.uncertainty:.2g} in {flanks}")
    for e in rc.correction.estimates:
        if not e.kept:
            lines.append(f"  {e.unknown.label} unchanged: {e.note}")
    return "\n".join(lines)


def to_json(rc: RunCorrection, corrected: Path) -> dict[str, Any]:
    """The numbers of correction.json (docs/closed-loop.md)."""
    corr = rc.correction
    member = rc.design.member(rc.member)

    def stats(d: dict[str, FormStats]) -> dict[str, dict[str, float]]:
        return {k: vars(v) for k, v in d.items()}

    variables = []
    for e in corr.estimates:
        u = e.unknown
        variables.append({
            "name": u.name, "label": u.label, "flanks": list(u.sides), "unit": u.unit,
            "shared": len(u.sides) > 1, "kept": e.kept,
            "design_value": value(member.settings(u.sides[0]), u.name),
            "correction": e.correction, "uncertainty": e.uncertainty,
            "resolution": u.resolution, "note": e.note, "merged_into": e.merged_into})
    s = corr.singular_values_um
    return {
        "run_id": rc.run_id, "design": rc.design.name, "design_hash": rc.design.hash,
        "member": rc.member, "flanks": corr.sides, "summary": summary_line(rc),
        "corrected_design": str(corrected),
        "worn": corr.worn, "worn_fraction": corr.worn_fraction,
        "wear_depth_um": corr.wear_depth * UM, "reconstruction_wear_area_ratio": rc.wear_area,
        "sigma_um": corr.sigma * UM, "points": int(len(corr.d)),
        "points_used": int((corr.weights == 1.0).sum()), "iterations": corr.iterations,
        "variables": variables, "singular_values_um": s,
        "condition": s[0] / s[-1] if s else None,
        "asked_singular_values_um": corr.asked_singular_values_um,
        "form_before": stats(rc.form_before), "form_after_predicted": stats(rc.form_after),
        "residual_unworn": stats(rc.residual),
        "topography": {
            "flank": corr.side_of_point.tolist(), "face": corr.face.tolist(),
            "profile": corr.profile.tolist(), "before_um": (corr.d * UM).tolist(),
            "after_um": (corr.residual * UM).tolist(),
            "worn": (corr.weights != 1.0).tolist()},
    }


def write_correction(rc: RunCorrection, corrected: str | Path, source: str) -> dict[str, Path]:
    """The corrected design at ``corrected`` and correction.json beside it."""
    output_dir(Path(corrected).parent, "directory of the corrected design")
    path = check_output(corrected, "corrected design")
    _, text = changed_design(rc.design, rc.member, rc.correction.changes(), header(rc, source))
    report = path.parent / CORRECTION_JSON
    data = json.dumps(to_json(rc, path), indent=1, allow_nan=False)
    write_text(path, text, "corrected design")
    write_text(report, data, "correction.json")
    return {"design": path, "correction": report}
