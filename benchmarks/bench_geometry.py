"""Geometry speed: flank evaluation at 10^4 and 10^6 points, and plan generation.

Goals (2-core machine): a 17 x 31 contact-line plan in under 0.5 s; 10^6 flank points in
under 5 s. Run: .venv/bin/python benchmarks/bench_geometry.py
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _table import best_of, write_table  # noqa: E402

from toothscan.geometry.design import load_design  # noqa: E402
from toothscan.geometry.flank import nominal_flank  # noqa: E402
from toothscan.geometry.planning import contact_line_plan, grid_plan  # noqa: E402

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def main() -> None:
    rows = []
    rng = np.random.default_rng(0)
    for name in ("hypoid-6x37", "spiral-bevel-38x51"):
        design = load_design(EXAMPLES / f"{name}.toml")
        flank = nominal_flank(design, "gear", "convex")
        method = design.gear.blank.method
        for n, goal in ((10_000, ""), (1_000_000, "< 5 s")):
            f, p = rng.uniform(-1, 1, n), rng.uniform(-1, 1, n)
            t = best_of(lambda f=f, p=p, fl=flank: fl.evaluate(f, p),
                        repeat=3 if n < 10**6 else 1)
            rows.append([name, f"flank evaluation ({method})", f"{n:,} points", f"{t:.3f} s",
                         f"{n / t:,.0f} points/s", goal])
        t = best_of(lambda d=design: nominal_flank(d, "gear", "convex"))
        rows.append([name, "flank set-up (parameter table)", "27 x 27 nodes", f"{t:.3f} s", "", ""])
        t = best_of(lambda d=design: contact_line_plan(d, "convex", 17, 31, 1.0))
        rows.append([name, "contact-line plan", "17 x 31", f"{t:.3f} s", "", "< 0.5 s"])
        t = best_of(lambda d=design: grid_plan(d, "gear", "convex", 5, 9, 1.0))
        rows.append([name, "grid plan", "5 x 9", f"{t:.3f} s", "", ""])
    write_table("geometry", "Geometry: flank evaluation and scan plans",
                ["design", "what", "size", "time", "rate", "goal"], rows)


if __name__ == "__main__":
    main()
