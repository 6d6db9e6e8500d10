"""Fixtures of the shell tests: the synthetic worn flank of the reconstruction tests, and a
run store with simulated runs of the example hypoid gear (scanned in process, no delays)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.reconstruct.conftest import worn  # noqa: F401
from toothscan.acquisition.store import RunStore
from toothscan.examples import NEW_GEAR_TOLERANCE, example
from toothscan.geometry.design import load_design
from toothscan.geometry.planning import contact_line_plan, grid_plan
from toothscan.run import run_scan
from toothscan.simulator.url import open_sim


@dataclass
class SimRuns:
    """A store (``db``) with the run ids of: both flanks of a new gear, the convex flank of a
    severely worn one (17 x 31 contact lines + 4 validation lines each), and a 5 x 9 grid of
    the severely worn convex flank."""

    db: Path
    new_both: str
    severe: str
    grid59: str
    tolerance: str


@pytest.fixture(scope="session")
def sim_runs(tmp_path_factory: pytest.TempPathFactory) -> SimRuns:
    work = tmp_path_factory.mktemp("sim-runs")
    design = load_design(str(example("hypoid-6x37.toml")))
    db = work / "runs.db"
    ids = {}
    plans = {
        "new_both": ("new", contact_line_plan(design, "both", lines=17, points=31,
                                              probe_radius=1.0, validation=4)),
        "severe": ("severe", contact_line_plan(design, "convex", lines=17, points=31,
                                               probe_radius=1.0, validation=4)),
        "grid59": ("severe", grid_plan(design, flank="convex", rows=5, cols=9, probe_radius=1.0)),
    }
    with RunStore(db) as store:
        for key, (scenario, plan) in plans.items():
            sim = open_sim(f"sim://?scenario={scenario}&seed=1&accel=0")
            try:
                ids[key] = run_scan(plan, sim, store, progress=False, operator="anna",
                                    part={"serial": f"P-{key}"}).run_id
            finally:
                sim.close()
    return SimRuns(db, ids["new_both"], ids["severe"], ids["grid59"],
                   str(example(NEW_GEAR_TOLERANCE)))
