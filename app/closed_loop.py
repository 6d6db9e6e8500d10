"""The closed loop in the simulator: cut with a mis-set machine, scan, correct, re-cut with
the corrected settings plus the same machine error, re-measure (docs/closed-loop.md).

Used by the tests and by ``benchmarks/bench_correction.py``; every step is the tool's own
path (the simulated instrument cut with other settings, a run store, ``correct_run``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from toothscan.acquisition.store import RunStore
from toothscan.correct import FormStats, RunCorrection, correct_run, form_of, measured
from toothscan.geometry.design import Design
from toothscan.geometry.plan import ScanPlan
from toothscan.geometry.variables import changed_design
from toothscan.run import run_scan
from toothscan.simulator.instrument import SimInstrument, Timing

TRUTH_GRID = np.linspace(-0.9, 0.9, 15)
"""Normalized coordinates of the ground-truth form sample (inside the plans' margins)."""


@dataclass
class Loop:
    """One turn of the loop: the correction, the form part of the first and of the re-cut
    run as the reconstruction measures it (µm, worst flank), and the true form error of the
    unworn flank before and after (µm, RMS over a 15 x 15 sample of the flank, worst flank)."""

    correction: RunCorrection
    before: FormStats
    after: FormStats
    true_before_um: float
    true_after_um: float


def scan_cut(design: Design, cut: Design, plan: ScanPlan, store: RunStore, scenario: str,
             seed: int, noise_um: float = 0.3) -> tuple[str, SimInstrument]:
    """Scan ``plan`` on a simulated member cut with ``cut``'s settings; run id, instrument."""
    sim = SimInstrument(design, scenario=scenario, seed=seed, noise_um=noise_um,
                        probe_radius=plan.probe_radius, member=plan.member,
                        timing=Timing(accel=None), cut=cut)
    sim.home()
    result = run_scan(plan, sim, store, progress=False)
    return result.run_id, sim


def true_form_um(sim: SimInstrument, sides: Sequence[str]) -> float:
    """Worst flank's RMS true form error (µm) of a simulated member."""
    f, p = (x.ravel() for x in np.meshgrid(TRUTH_GRID, TRUTH_GRID))
    return max(float(np.sqrt(np.mean(sim.truth.form(f, p, s) ** 2))) * 1e3 for s in sides)


def _worst(stats: Mapping[str, FormStats]) -> FormStats:
    return max(stats.values(), key=lambda s: s.rms_um)


def closed_loop(design: Design, plan: ScanPlan, store: RunStore,
                error: Mapping[tuple[str, str], float], scenario: str = "new", seed: int = 0,
                variables: Sequence[str] | None = None) -> Loop:
    """Cut with ``error`` {(side, variable): change}, correct, re-cut with correction + error,
    re-measure; the re-cut part has the same wear scenario and a new noise seed."""
    cut, _ = changed_design(design, plan.member, error)
    run, sim = scan_cut(design, cut, plan, store, scenario, seed)
    rc = correct_run(store, run, design=design, variables=variables)
    total = dict(error)
    for key, change in rc.correction.changes().items():
        total[key] = total.get(key, 0.0) + change
    recut, _ = changed_design(design, plan.member, total)
    run2, sim2 = scan_cut(design, recut, plan, store, scenario, seed + 1000)
    again = form_of(measured(store, run2, design=design).rebuilt)
    sides = rc.correction.sides
    return Loop(rc, _worst(rc.form_before), _worst(again),
                true_form_um(sim, sides), true_form_um(sim2, sides))
