"""Reconstruction accuracy on the simulator (docs/reconstruction.md §4.5, §4.7): the baseline,
the source paper's near-interpolating fit (before) and the REML penalized fit (toothscan).

The 6 x 37 hypoid gear (examples/hypoid-6x37.toml), convex flank of tooth 0, simulator
scenarios mild / severe / pitted, seeds 1-5, ball radius 1 mm. A 33-line contact-line plan
(31 points per line): the 17 even lines build the model, 4 odd lines (9, 13, 19, 23, midway
between build lines, through the worn band) are validation lines, measured and never used to
build. Per method: the error against the true flank at the validation feet (mean over the
seeds of each seed's mean, and the worst seed's max), the normal distance from the
validation points, the share of validation points whose true flank lies within the model's
95 % band, the effective degrees of freedom, the time of the model fit (the fit, fairing and
local interpolation; wall clock) and of the whole pipeline; the model's error against the
true flank at the dent centres (the deepest true point of the wear with |face|, |profile| <=
0.7, and every pit centre); the noise estimate at σ = 0.1, 0.3 and 1.0 µm (before: second
differences along the lines; toothscan: σ̂ from the residuals of the penalized fit).

Goals (σ = 0.3 µm, five seeds): mild and severe mean <= 0.15 µm and max <= 0.5 µm in every
seed, pitted no worse than before; dent centres within 0.3 µm; σ̂ within 15 % of σ in every
seed; band coverage 90-98 % of the validation points of the five seeds together.

Run: ``.venv/bin/python benchmarks/bench_reconstruct_accuracy.py``; writes
benchmarks/out/reconstruct_accuracy.md (and reconstruct_dents, reconstruct_noise,
reconstruct_variants); the form terms are bench_form_terms.py's.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(ROOT))
from _table import write_table  # noqa: E402

from toothscan.geometry.design import load_design  # noqa: E402
from toothscan.geometry.flank import nominal_flank  # noqa: E402
from toothscan.geometry.planning import contact_line_plan  # noqa: E402
from toothscan.reconstruct.pipeline import Options, Result, reconstruct  # noqa: E402
from toothscan.reconstruct.scan import Scan  # noqa: E402
from toothscan.simulator.instrument import SimInstrument, Timing  # noqa: E402

DESIGN = ROOT / "examples" / "hypoid-6x37.toml"
SIDE = "convex"
RADIUS = 1.0
BUILD = list(range(0, 33, 2))
VALIDATION = [9, 13, 19, 23]
SCENARIOS = ("mild", "severe", "pitted")
SEEDS = (1, 2, 3, 4, 5)
NOISES = (0.1, 0.3, 1.0)
BEFORE = "before: interpolating fit"
METHODS = {BEFORE: Options(fit="interpolating"), "toothscan": Options()}
VARIANTS = {
    "toothscan, source paper's segmentation": Options(segmentation="papers"),
    "toothscan, source paper's chord parameters": Options(parametrization="chord"),
}

def scan_lines(sim: SimInstrument, lines: list) -> Scan:
    """Scan plan lines on the simulator into a Scan (probe centres, nominal normals)."""
    cen, ids, idx, nrm = [], [], [], []
    for ln in lines:
        samples = list(sim.scan_samples(ln.id, ln.probe_centres, ln.normals))
        j = np.array([s[1] for s in samples])
        cen.append(np.array([s[2] for s in samples]))
        ids.append(np.full(len(j), ln.id))
        idx.append(j)
        nrm.append(ln.normals[j])
    return Scan.from_arrays(np.concatenate(cen), np.concatenate(ids), np.concatenate(idx),
                            np.concatenate(nrm), source="simulator", min_lines=1)


@dataclass
class Runs:
    """Per-seed figures of one method in one scenario at one noise level."""

    mean_true: list[float] = field(default_factory=list)
    max_true: list[float] = field(default_factory=list)
    mean_normal: list[float] = field(default_factory=list)
    max_normal: list[float] = field(default_factory=list)
    coverage: list[float] = field(default_factory=list)
    sigma: list[float] = field(default_factory=list)
    edf: list[float] = field(default_factory=list)
    fit_s: list[float] = field(default_factory=list)
    time_s: list[float] = field(default_factory=list)
    dents: list[tuple[str, float, float]] = field(default_factory=list)  # kind, depth, error

    def add(self, row: dict, summary: dict) -> None:
        self.mean_true.append(row["mean_true_um"])
        self.max_true.append(row["max_true_um"])
        self.mean_normal.append(row["mean_normal_um"])
        self.max_normal.append(row["max_normal_um"])
        self.time_s.append(row["time_s"])
        if "band_coverage" in row:
            self.coverage.append(row["band_coverage"])
        self.sigma.append(summary.get("sigma_hat_um", summary.get("sigma_um", np.nan)))
        if "smoothing" in summary:
            self.edf.append(summary["smoothing"]["edf"])
        if "time_fit_s" in summary:
            self.fit_s.append(summary["time_fit_s"])


class Bench:
    """The simulator, plan and nominal flank shared by every run."""

    def __init__(self) -> None:
        self.design = load_design(DESIGN)
        self.plan = contact_line_plan(self.design, SIDE, lines=33, points=31,
                                      probe_radius=RADIUS)
        self.flank = nominal_flank(self.design, "gear", SIDE)

    def measure(self, scenario: str, seed: int, noise: float):
        sim = SimInstrument(self.design, scenario, seed=seed, noise_um=noise,
                            probe_radius=RADIUS, timing=Timing(accel=None))
        sim.home()
        build = scan_lines(sim, [self.plan.lines[i] for i in BUILD])
        val = scan_lines(sim, [self.plan.lines[i] for i in VALIDATION])
        flank = self.flank

        def truth(points: np.ndarray) -> np.ndarray:
            _, _, f, p, d = flank.project(points)
            return d - sim.truth.deviation(f, p, SIDE)

        return sim, build, val, truth


def dent_centres(sim: SimInstrument) -> list[tuple[str, float, float]]:
    """(kind, face, profile) of the deepest true wear point with |face|, |profile| <= 0.7 and
    of every pit centre."""
    g = np.linspace(-0.7, 0.7, 141)
    f, p = (a.ravel() for a in np.meshgrid(g, g))
    wear = sim.truth.flanks[SIDE].deviation.wear.evaluate(f, p)[0]
    k = int(np.argmin(wear))
    pits = sim.truth.flanks[SIDE].deviation.pits
    return [("wear", f[k], p[k])] + [("pit", a, b) for a, b in zip(pits.face, pits.profile,
                                                                     strict=True)]


def dent_errors(res: Result, sim: SimInstrument, truth) -> list[tuple[str, float, float]]:
    """(kind, true depth µm, model error against the true flank µm) at the dent centres."""
    dev = res.deviation
    lo = np.array([dev.profile.min(), dev.face.min()])
    hi = np.array([dev.profile.max(), dev.face.max()])
    out = []
    for kind, f, p in dent_centres(sim):
        uv = (np.array([[p, f]]) - lo) / (hi - lo)
        err = float(truth(res.model.points(uv))[0]) * 1e3
        depth = float(sim.truth.depth(np.array(f), np.array(p), SIDE)) * 1e3
        out.append((kind, depth, err))
    return out


def span(values: list[float], fmt: str = "{:.2f}") -> str:
    if not values:
        return "—"
    return f"{fmt.format(np.mean(values))} ({fmt.format(min(values))}–{fmt.format(max(values))})"


def worst(values: list[float]) -> str:
    return f"{max(values):.2f} ({min(values):.2f}–{max(values):.2f})"


def main() -> None:
    bench = Bench()
    runs: dict[tuple[str, str, float], Runs] = {}
    variant_rows: list[list[str]] = []
    for scenario in SCENARIOS:
        for noise in NOISES:
            for seed in SEEDS:
                sim, build, val, truth = bench.measure(scenario, seed, noise)
                for name, opts in METHODS.items():
                    res = reconstruct(build, RADIUS, bench.flank, val, truth, opts)
                    s = res.summary
                    runs.setdefault((scenario, name, noise), Runs()).add(s["toothscan"], s)
                    if noise == 0.3:
                        base = runs.setdefault((scenario, "baseline", noise), Runs())
                        if name == BEFORE:
                            base.add(s["baseline"], {})
                        runs[(scenario, name, noise)].dents += dent_errors(res, sim, truth)
                    if noise == 0.3 and seed == 1 and name == "toothscan":
                        variant_rows += variants(scenario, bench, sim, build, val, truth, res)
                print(scenario, noise, seed, flush=True)
    write_tables(runs, variant_rows)


def variants(scenario: str, bench: Bench, sim: SimInstrument, build: Scan, val: Scan, truth,
             res: Result) -> list[list[str]]:
    """Seed 1 rows of the method variants with the segmentation's IoU against the truth."""
    rows = []
    fmt = "{:.2f}".format
    for name, r in [("toothscan", res)] + [
            (k, reconstruct(build, RADIUS, bench.flank, val, truth, o))
            for k, o in VARIANTS.items()]:
        dev, faces = r.deviation, r.comp.faces
        worn = sim.truth.depth(dev.face, dev.profile, SIDE)[faces].mean(axis=1) < -1e-3
        wear = r.segmentation.wear
        iou = (worn & wear).sum() / max((worn | wear).sum(), 1)
        s = r.summary["toothscan"]
        rows.append([scenario, name, str(s["points"]), f"{100 * s['area_ratio']:.1f}",
                     fmt(s["mean_de_um"]), fmt(s["max_de_um"]), fmt(s["mean_normal_um"]),
                     fmt(s["max_normal_um"]), fmt(s["mean_true_um"]), fmt(s["max_true_um"]),
                     f"{iou:.2f}"])
    return rows


def accuracy_goal(scenario: str, name: str, r: Runs, before: Runs | None) -> str:
    if name != "toothscan":
        return ""
    if scenario == "pitted":
        ok = before is not None and np.mean(r.mean_true) <= np.mean(before.mean_true) \
            and max(r.max_true) <= max(before.max_true)
        return ("yes" if ok else "NO") + " (no worse than before)"
    ok = max(r.mean_true) <= 0.15 and max(r.max_true) <= 0.5
    return ("yes" if ok else "NO") + " (every seed: mean <= 0.15, max <= 0.5)"


def write_tables(runs: dict[tuple[str, str, float], Runs],
                 variant_rows: list[list[str]]) -> None:
    rows, dent_rows, noise_rows = [], [], []
    for scenario in SCENARIOS:
        for name in ("baseline", BEFORE, "toothscan"):
            r = runs[(scenario, name, 0.3)]
            label = "baseline (area-weighted)" if name == "baseline" else name
            rows.append([scenario, label, span(r.mean_true), worst(r.max_true),
                         span(r.mean_normal), worst(r.max_normal),
                         span([100 * c for c in r.coverage], "{:.1f}"), span(r.edf, "{:.0f}"),
                         span(r.fit_s, "{:.3f}"), span(r.time_s, "{:.3f}"),
                         accuracy_goal(scenario, name, r, runs.get((scenario, BEFORE, 0.3)))])
            if name == "baseline":
                continue
            for kind in ("wear", "pit"):
                d = [(depth, err) for k, depth, err in r.dents if k == kind]
                if not d:
                    continue
                depth, err = np.array(d).T
                worst_err = float(np.abs(err).max())
                dent_rows.append([scenario, name, kind, str(len(d)),
                                  f"{depth.min():.1f} – {depth.max():.1f}",
                                  f"{np.abs(err).mean():.2f}", f"{worst_err:.2f}",
                                  ("yes" if worst_err <= 0.3 else "NO") + " (<= 0.3 µm)"])
        for noise in NOISES:
            before, after = runs[(scenario, BEFORE, noise)], runs[(scenario, "toothscan", noise)]
            rel = [abs(s / noise - 1) for s in after.sigma]
            noise_rows.append([scenario, f"{noise:.1f}", span(before.sigma, "{:.3f}"),
                               span(after.sigma, "{:.3f}"), f"{100 * max(rel):.1f} %",
                               ("yes" if max(rel) <= 0.15 else "NO") + " (<= 15 %)",
                               span([100 * c for c in after.coverage], "{:.1f}"),
                               ("yes" if 0.90 <= np.mean(after.coverage) <= 0.98 else "NO")
                               + " (90-98 % over the seeds)"])
    write_table("reconstruct_accuracy",
                "Error against the true flank at the validation lines, µm (σ 0.3 µm, seeds "
                "1-5: mean over seeds (range); max: the worst seed (range))",
                ["scenario", "method", "mean true", "max true", "mean normal", "max normal",
                 "band coverage %", "edf", "fit s", "pipeline s", "goal"], rows)
    write_table("reconstruct_dents",
                "Model error against the true flank at the dent centres, µm (σ 0.3 µm, seeds "
                "1-5)",
                ["scenario", "method", "dent", "centres", "true depth µm", "mean abs error",
                 "max abs error", "goal"], dent_rows)
    write_table("reconstruct_noise",
                "Noise estimate σ̂ against the simulator's σ, µm (seeds 1-5; before: second "
                "differences along the lines, toothscan: residuals of the penalized fit)",
                ["scenario", "σ", "before σ̂", "toothscan σ̂", "worst abs(σ̂/σ - 1)", "goal",
                 "band coverage %", "coverage goal"], noise_rows)
    write_table("reconstruct_variants",
                "Method variants at seed 1, σ 0.3 µm (validation errors µm; IoU of the wear "
                "segmentation against the simulator's labels)",
                ["scenario", "method", "points", "area %", "mean Δe", "max Δe", "mean normal",
                 "max normal", "mean true", "max true", "IoU"], variant_rows)


if __name__ == "__main__":
    main()
