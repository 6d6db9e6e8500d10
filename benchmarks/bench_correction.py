"""The closed loop in the simulator (docs/closed-loop.md): recovery over 20 seeds per member,
and the time of the sensitivity matrix and the solve.

Recovery: for each seed a machine error is drawn (simulator/mis_set.py: 3 to 5 settings,
0.01-0.1 mm, 0.005-0.05 deg, up to 1e-4 relative on the ratio of roll), the member of the
6 x 37 example (examples/hypoid-6x37.toml) is cut with it and scanned (both flanks, sigma
0.3 µm, scenario new), ``correct_run`` computes the correction, the member is re-cut with the
corrected settings plus the same error and re-measured. Before / after: the form part of the
deviation as the reconstruction measures it (RMS and max over the measured points, µm, worst
flank); true: the RMS form error of the unworn flank against the design over a 15 x 15 sample
(µm, worst flank). Plans: the gear along 9 x 15 contact lines, the pinion on a 9 x 11 grid.
Three more seeds per member with the wear scenario `severe` on top.

Goals: after <= 10 % of before and after RMS < 0.5 µm for every seed (scenario new); severe:
after <= 10 % of before; the sensitivity matrix for 10 variables on a 17 x 31 plan plus the
solve < 2 s.

Run: ``.venv/bin/python benchmarks/bench_correction.py``; writes benchmarks/out/correction.md.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _table import best_of, write_table  # noqa: E402

from toothscan.acquisition.store import RunStore  # noqa: E402
from toothscan.closed_loop import Loop, closed_loop  # noqa: E402
from toothscan.geometry.correction import FlankData, fit_correction  # noqa: E402
from toothscan.geometry.design import load_design  # noqa: E402
from toothscan.geometry.flank import nominal_flank  # noqa: E402
from toothscan.geometry.planning import contact_line_plan, grid_plan  # noqa: E402
from toothscan.geometry.sensitivity import check_sensitivity, flank_sensitivity  # noqa: E402
from toothscan.geometry.variables import changed_design, default_variables  # noqa: E402
from toothscan.simulator.mis_set import machine_error  # noqa: E402

DESIGN = load_design(ROOT / "examples" / "hypoid-6x37.toml")
SEEDS = range(20)
SEVERE_SEEDS = range(100, 103)


def plans():
    return {"gear": contact_line_plan(DESIGN, "both", lines=9, points=15),
            "pinion": grid_plan(DESIGN, "pinion", "both", rows=9, cols=11)}


def loop_row(member: str, scenario: str, seed: int, loop: Loop) -> list[str]:
    corr = loop.correction.correction
    error = machine_error(DESIGN, member, seed)
    ratio = loop.after.rms_um / loop.before.rms_um
    return [member, scenario, str(seed), str(len({n for _, n in error})),
            f"{loop.before.rms_um:.2f}", f"{loop.before.max_um:.2f}",
            f"{loop.after.rms_um:.3f}", f"{loop.after.max_um:.3f}", f"{100 * ratio:.2f} %",
            f"{loop.true_before_um:.2f}", f"{loop.true_after_um:.3f}",
            f"{len(corr.kept)} of {len(corr.estimates)}", "yes" if corr.worn else "no"]


def recovery() -> tuple[list[list[str]], list[list[str]]]:
    rows, worst = [], []
    with tempfile.TemporaryDirectory() as tmp, RunStore(Path(tmp) / "runs.db") as store:
        for member, plan in plans().items():
            for scenario, seeds in (("new", SEEDS), ("severe", SEVERE_SEEDS)):
                loops = []
                for seed in seeds:
                    start = time.perf_counter()
                    loop = closed_loop(DESIGN, plan, store, machine_error(DESIGN, member, seed),
                                       scenario, seed)
                    loops.append(loop)
                    rows.append(loop_row(member, scenario, seed, loop))
                    print(" | ".join(rows[-1]), f"({time.perf_counter() - start:.1f} s)",
                          flush=True)
                ratio = max(lp.after.rms_um / lp.before.rms_um for lp in loops)
                goal = "<= 10 %" + (", < 0.5 µm" if scenario == "new" else "")
                worst.append([member, scenario, f"worst of {len(loops)}",
                              f"{100 * ratio:.2f} %",
                              f"{max(lp.after.rms_um for lp in loops):.3f}",
                              f"{max(lp.true_after_um for lp in loops):.3f}", goal])
    return rows, worst


def synthetic(member: str, side: str, face, profile, seed: int = 7) -> FlankData:
    """The deviation of a member cut with a random machine error, exactly through the chain,
    plus 0.3 µm of noise."""
    cut, _ = changed_design(DESIGN, member, machine_error(DESIGN, member, seed))
    points, _ = nominal_flank(DESIGN, member, side).evaluate(face, profile)
    d = -nominal_flank(cut, member, side).project(points).distance
    d = d + np.random.default_rng(seed).normal(0.0, 3e-4, len(d))
    return FlankData(side, face, profile, d, np.zeros(len(d), bool))


def speed() -> list[list[str]]:
    rows = []
    f, p = (x.ravel() for x in np.meshgrid(np.linspace(-0.9, 0.9, 31),
                                           np.linspace(-0.9, 0.9, 17)))
    side = "convex"
    for member in ("gear", "pinion"):
        flank = nominal_flank(DESIGN, member, side)
        names = default_variables(DESIGN.member(member), [side]) + ["tilt", "swivel"]
        names = names[:10]
        data = synthetic(member, side, f, p)
        t_matrix = best_of(lambda m=member, n=names: flank_sensitivity(
            nominal_flank(DESIGN, m, side), f, p, n))
        t_solve = best_of(lambda m=member, d=data, n=names, fl=flank: fit_correction(
            DESIGN, m, [d], n, noise=3e-4, flanks={side: fl}))
        corr = fit_correction(DESIGN, member, [data], names, noise=3e-4, flanks={side: flank})
        rows.append([member, "sensitivity matrix (with the design flank's set-up)",
                     f"{len(names)} variables x {len(f)} points", f"{t_matrix:.3f}", ""])
        rows.append([member, "solve (selection, one-sided fit, Gauss-Newton on the flank)",
                     f"{len(corr.kept)} kept, {corr.iterations} Newton steps",
                     f"{t_solve:.3f}", ""])
        rows.append([member, "matrix + solve", "17 x 31", f"{t_matrix + t_solve:.3f}", "< 2 s"])
        rng = np.random.default_rng(1)
        fs, ps = rng.uniform(-0.9, 0.9, 12), rng.uniform(-0.9, 0.9, 12)
        start = time.perf_counter()
        check = check_sensitivity(flank, fs, ps, names)
        rows.append([member, "check: finite differences through regenerated flanks",
                     f"worst column differs by {max(check.error.values()):.1e} of the "
                     "largest (goal 1e-2)", f"{time.perf_counter() - start:.3f}", ""])
    return rows


def main() -> None:
    write_table("correction_speed", "Closed loop: sensitivity matrix and solve (17 x 31 "
                "points, one flank)", ["member", "what", "size", "time s", "goal"], speed())
    rows, worst = recovery()
    write_table("correction", "Closed loop: corrective machine settings in the simulator",
                ["member", "scenario", "seed", "settings mis-set", "before RMS µm",
                 "before max µm", "after RMS µm", "after max µm", "after/before",
                 "true before µm", "true after µm", "solved for", "worn"], rows)
    write_table("correction_worst", "Closed loop: worst seed per member and scenario",
                ["member", "scenario", "seed", "after/before", "after RMS µm",
                 "true after µm", "goal"], worst)


if __name__ == "__main__":
    main()
