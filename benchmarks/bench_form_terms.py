"""Form terms on the simulator (docs/reconstruction.md §4.8): toothscan against the truth.

The 6 x 37 hypoid gear (examples/hypoid-6x37.toml), convex flank of tooth 0, simulator
scenarios new / mild / severe / pitted, noise sigma 0.3 µm, ball radius 1 mm; the 17 even
lines of a 33-line contact-line plan (31 points per line) build the model. The five form
terms (reconstruct.deviations.unworn_form), µm at the flank edge, against the simulator's.
Goals: on ``new`` every term within 0.1 µm; on mild / severe / pitted within 20 % or 0.2 µm
(the larger). The second table repeats this over seeds 1-8 (other parts: other form errors
and wear bands).

Run: ``.venv/bin/python benchmarks/bench_form_terms.py``; writes
benchmarks/out/reconstruct_form_terms.md and reconstruct_form_seeds.md.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(ROOT))
from _table import write_table  # noqa: E402
from bench_reconstruct_accuracy import BUILD, DESIGN, RADIUS, SIDE, scan_lines  # noqa: E402

from toothscan.geometry.design import load_design  # noqa: E402
from toothscan.geometry.flank import nominal_flank  # noqa: E402
from toothscan.geometry.planning import contact_line_plan  # noqa: E402
from toothscan.reconstruct.pipeline import Options, reconstruct  # noqa: E402
from toothscan.simulator.instrument import SimInstrument, Timing  # noqa: E402

FORM = [("pressure", "pressure_angle"), ("spiral", "spiral_angle"),
        ("profile_crowning", "profile_crowning"),
        ("lengthwise_crowning", "lengthwise_crowning"), ("twist", "twist")]
SCENARIOS = ("new", "mild", "severe", "pitted")
SEEDS = range(1, 9)


def form_bound(scenario: str, true_um: float) -> float:
    """The goal for one form term, µm: 0.1 on new, else 20 % of the term or 0.2 µm."""
    return 0.1 if scenario == "new" else max(0.2, 0.2 * abs(true_um))


def form_errors(sim: SimInstrument, got_um: dict[str, float], scenario: str
                ) -> tuple[list[float], list[float], float]:
    """Simulator truth and found terms (µm), and the worst error / bound ratio."""
    true = sim.truth.flanks[SIDE].deviation.form
    t = [1e3 * getattr(true, name) for name, _ in FORM]
    g = [got_um[key] for _, key in FORM]
    worst = max(abs(b - a) / form_bound(scenario, a) for a, b in zip(t, g, strict=True))
    return t, g, worst


def form_over_seeds(design, plan, flank) -> list[list[str]]:
    """Per scenario: how many seeds meet the form goal, and the worst error / bound."""
    rows = []
    for scenario in SCENARIOS:
        ratios = []
        for seed in SEEDS:
            sim = SimInstrument(design, scenario, seed=seed, noise_um=0.3, probe_radius=RADIUS,
                                timing=Timing(accel=None))
            sim.home()
            build = scan_lines(sim, [plan.lines[i] for i in BUILD])
            res = reconstruct(build, RADIUS, flank, None, None, Options())
            ratios.append(form_errors(sim, res.summary["form_terms_um"], scenario)[2])
        rows.append([scenario, f"{sum(r <= 1 for r in ratios)} / {len(ratios)}",
                     f"{max(ratios):.2f}", f"{np.median(ratios):.2f}"])
    return rows


def main() -> None:
    design = load_design(DESIGN)
    plan = contact_line_plan(design, SIDE, lines=33, points=31, probe_radius=RADIUS)
    flank = nominal_flank(design, "gear", SIDE)
    form_rows = []
    for scenario in SCENARIOS:
        sim = SimInstrument(design, scenario, seed=1, noise_um=0.3, probe_radius=RADIUS,
                            timing=Timing(accel=None))
        sim.home()
        build = scan_lines(sim, [plan.lines[i] for i in BUILD])
        res = reconstruct(build, RADIUS, flank, None, None, Options())
        t, g, worst = form_errors(sim, res.summary["form_terms_um"], scenario)
        bound = "0.1 µm" if scenario == "new" else "20 % or 0.2 µm"
        form_rows.append([scenario] + [f"{a:.2f} / {b:.2f}" for a, b in zip(t, g, strict=True)]
                         + [f"{worst:.2f}", f"{bound}: {'met' if worst <= 1 else 'MISSED'}"])
        print(form_rows[-1], flush=True)
    write_table("reconstruct_form_terms",
                "Form terms, µm at the flank edge: simulator truth / toothscan (seed 1)",
                ["scenario"] + [k for _, k in FORM] + ["worst error / bound", "goal"],
                form_rows)
    write_table("reconstruct_form_seeds",
                f"Form terms over seeds {SEEDS.start}-{SEEDS.stop - 1}: worst term error / bound",
                ["scenario", "seeds meeting the goal", "worst", "median"],
                form_over_seeds(design, plan, flank))


if __name__ == "__main__":
    main()
