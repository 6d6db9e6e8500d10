"""A mis-set machine: seeded random errors of the basic machine settings, in operator units.

Realistic errors (docs/closed-loop.md): 0.01-0.1 mm on lengths, 0.005-0.05 degrees on angles,
up to 1e-4 relative on the ratio of roll, each with a random sign, on 3 to 5 settings at once
chosen from those the design holds for the member. A setting the two flanks share (one cutter
position) gets one error for both; a setting of one flank (its blade) an error per flank.
Apply them with :func:`toothscan.geometry.variables.changed_design` to get the design whose
settings cut the part (``SimInstrument(..., cut=...)``).
"""

from __future__ import annotations

import numpy as np

from toothscan.geometry.design import SIDES, Design
from toothscan.geometry.variables import default_variables, shared, variable

LENGTH_MM = (0.01, 0.1)
ANGLE_DEG = (0.005, 0.05)
ROLL_RELATIVE = (1e-5, 1e-4)
COUNT = (3, 5)


def machine_error(design: Design, member: str, seed: int,
                  count: tuple[int, int] = COUNT) -> dict[tuple[str, str], float]:
    """{(side, variable): error} of a machine mis-set by ``seed``: ``count`` (lo, hi) settings
    of ``member`` (both flanks) drawn at random, each with a realistic error."""
    m = design.member(member)
    rng = np.random.default_rng([seed, 13])
    names = default_variables(m, SIDES)
    n = int(rng.integers(count[0], count[1] + 1))
    chosen = rng.choice(len(names), size=min(n, len(names)), replace=False)
    out: dict[tuple[str, str], float] = {}
    for k in sorted(chosen):
        name = names[k]
        draws = 1 if shared(m, name) else len(SIDES)
        errors = [_draw(rng, variable(name).unit, m.settings(SIDES[0]).ratio_of_roll)
                  for _ in range(draws)]
        for i, side in enumerate(SIDES):
            out[side, name] = errors[min(i, draws - 1)]
    return out


def _draw(rng: np.random.Generator, unit: str, ratio: float) -> float:
    lo, hi = {"mm": LENGTH_MM, "deg": ANGLE_DEG}.get(unit, ROLL_RELATIVE)
    size = rng.uniform(lo, hi) * (ratio if unit == "ratio" else 1.0)
    return float(size if rng.random() < 0.5 else -size)
