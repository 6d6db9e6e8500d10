"""Named, seeded wear scenarios: the true flank's deviation from nominal for each flank side.

| name     | running | wear                                   | pits |
|----------|---------|----------------------------------------|------|
| `new`    | 0 km    | none (form error only)                 | 0    |
| `mild`   | 2000 km | peak about 5.6 µm, area about 36 %     | 0    |
| `severe` | 5000 km | peak about 11 µm, area about 40 %      | 0    |
| `pitted` | 4000 km | peak about 9.5 µm, area about 39 %     | 5    |

Areas are of the normalized (face, profile) square where wear + pits are deeper than
:data:`simulator.wear.WEAR_THRESHOLD` (1 µm). Every scenario has a form error drawn from its seed:
pressure and spiral angle and twist uniform in ±2 µm, profile and lengthwise crowning uniform in
[1, 3] µm. The seed also jitters the wear band (centre ±0.05, slope 0.35 ± 0.05) and places the
pits (below the pitch line inside the band: face in [-0.6, 0.6], profile in [-0.7, -0.1], depth
10-20 µm, radii 0.2 along face and 0.12 along profile, i.e. 3-4 points of a 17 × 31 scan each
way, not overlapping). Each flank side draws from its own stream ``(seed, side)``; all teeth of
a member share their side's deviation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from toothscan.geometry.errors import BadInput
from toothscan.simulator.wear import Deviation, FormError, Pits, Wear

SIDES: tuple[str, ...] = ("concave", "convex")
FORM_AMPLITUDE = 2e-3
"""Form error amplitude, mm (pressure, spiral, twist in ±2 µm; crowning 1-3 µm)."""


@dataclass(frozen=True)
class Scenario:
    """A named wear state: running distance km and number of pits."""

    name: str
    km: float
    pits: int = 0

    def deviation(self, seed: int, side: str) -> Deviation:
        """The seeded deviation of flank ``side`` ('concave' | 'convex')."""
        if side not in SIDES:
            raise BadInput(f"flank side {side!r}: expected 'concave' or 'convex'")
        rng = np.random.default_rng([seed, SIDES.index(side), 7])
        a = FORM_AMPLITUDE
        pa, sp, tw = rng.uniform(-a, a, 3)
        pc, lc = rng.uniform(0.5 * a, 1.5 * a, 2)
        form = FormError(pressure=pa, spiral=sp, profile_crowning=pc, lengthwise_crowning=lc,
                         twist=tw)
        centre = rng.uniform(-0.05, 0.05)
        slope = 0.35 + rng.uniform(-0.05, 0.05)
        wear = Wear.at_km(self.km, centre=centre, slope=slope)
        return Deviation(form=form, wear=wear, pits=_place_pits(rng, self.pits))


def _place_pits(rng: np.random.Generator, n: int) -> Pits:
    """``n`` non-overlapping pits below the pitch line (bounded rejection sampling)."""
    pits = Pits()
    faces: list[float] = []
    profiles: list[float] = []
    for _ in range(200 * n):
        if len(faces) == n:
            break
        f, p = rng.uniform(-0.6, 0.6), rng.uniform(-0.7, -0.1)
        clear = all(
            ((f - fo) / (2 * pits.radius_face)) ** 2 + ((p - po) / (2 * pits.radius_profile)) ** 2
            > 1.0
            for fo, po in zip(faces, profiles, strict=True)
        )
        if clear:
            faces.append(f)
            profiles.append(p)
    depths = rng.uniform(10e-3, 20e-3, len(faces))
    return Pits(face=tuple(faces), profile=tuple(profiles), depth=tuple(float(d) for d in depths))


SCENARIOS: dict[str, Scenario] = {
    s.name: s
    for s in (
        Scenario("new", 0.0),
        Scenario("mild", 2000.0),
        Scenario("severe", 5000.0),
        Scenario("pitted", 4000.0, pits=5),
    )
}


def get_scenario(name: str | Scenario) -> Scenario:
    """The scenario called ``name`` (a Scenario passes through); BadInput if unknown."""
    if isinstance(name, Scenario):
        return name
    try:
        return SCENARIOS[name]
    except KeyError:
        raise BadInput(
            f"scenario {name!r}: unknown (one of {', '.join(SCENARIOS)})"
        ) from None
