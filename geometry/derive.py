"""First-order basic machine settings from blank data (docs/geometry.md §1.3).

With the mean cone distance A_m, mean cutter radius r_c and mean spiral angle beta:
S_r^2 = A_m^2 + r_c^2 - 2 A_m r_c sin(beta), q = atan2(r_c cos beta, A_m - r_c sin beta);
machine root angle = root angle; ratio of roll (cradle per work) of a generated member
R_a = sin(delta) / cos(delta_f), delta the pitch angle and delta_f the dedendum angle
(pitch angle minus root angle). The outside blade (concave flank) has point radius
r_c + W/2, the inside blade (convex flank) r_c - W/2, W the point width.
"""

from __future__ import annotations

import math
from typing import Any

from toothscan.geometry.design import (
    MEMBERS,
    Blank,
    Cutter,
    Settings,
    parse_cutter,
    parse_design,
    settings_to_raw,
)


def radial_setting(a_m: float, r_c: float, beta: float) -> float:
    return math.sqrt(a_m**2 + r_c**2 - 2.0 * a_m * r_c * math.sin(beta))


def cradle_angle(a_m: float, r_c: float, beta: float) -> float:
    return math.atan2(r_c * math.cos(beta), a_m - r_c * math.sin(beta))


def ratio_of_roll(blank: Blank) -> float:
    """Cradle angle per work angle of a generated member."""
    return math.sin(blank.pitch_angle) / math.cos(blank.pitch_angle - blank.root_angle)


def derive_settings(blank: Blank, cutter: Cutter, side: str) -> Settings:
    a_m, r_c, beta = blank.mean_cone_distance, cutter.mean_radius, blank.mean_spiral_angle
    half = 0.5 * cutter.point_width
    concave = side == "concave"
    return Settings(
        cutter_point_radius=r_c + half if concave else r_c - half,
        blade_angle=cutter.concave_blade_angle if concave else cutter.convex_blade_angle,
        radial_setting=radial_setting(a_m, r_c, beta),
        cradle_angle=cradle_angle(a_m, r_c, beta),
        machine_root_angle=blank.root_angle,
        ratio_of_roll=ratio_of_roll(blank) if blank.method == "generated" else 0.0,
    )


def derive_design(data: dict[str, Any], source: str = "blank") -> dict[str, Any]:
    """Complete raw design data: settings derived for every member that has a [member.cutter].

    Members without a cutter table keep the settings they have. The result validates with
    :func:`geometry.design.parse_design`.
    """
    out: dict[str, Any] = {k: (dict(v) if isinstance(v, dict) else v) for k, v in data.items()}
    # Validate the blank part first (settings are not needed for that).
    probe = {k: (dict(v) if isinstance(v, dict) else v) for k, v in data.items()}
    for name in MEMBERS:
        table = probe.get(name)
        if isinstance(table, dict):
            for side in ("concave", "convex"):
                table.pop(side, None)
            table["concave"] = _placeholder(table.get("method"))
    blanks = parse_design(probe, source)
    for name in MEMBERS:
        table = out[name]
        if "cutter" not in table:
            continue
        cutter = parse_cutter(data, name, source)
        blank = blanks.member(name).blank
        for side in ("concave", "convex"):
            table[side] = settings_to_raw(derive_settings(blank, cutter, side), blank.method)
    parse_design(out, source)
    return out


def _placeholder(method: Any) -> dict[str, float]:
    s = Settings(cutter_point_radius=1.0, blade_angle=0.3, radial_setting=1.0, cradle_angle=0.0,
                 machine_root_angle=0.0, ratio_of_roll=1.0)
    return settings_to_raw(s, "generated" if method == "generated" else "formate")
