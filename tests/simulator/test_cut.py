"""A member cut with other settings than the design's: its true flank is the flank those
settings generate, with the scenario's wear on top; plans and identity stay the design's."""

from __future__ import annotations

import numpy as np
import pytest

from toothscan.examples import DEFAULT_DESIGN, example
from toothscan.geometry.design import load_design
from toothscan.geometry.errors import BadInput
from toothscan.geometry.flank import nominal_flank
from toothscan.geometry.planning import grid_plan
from toothscan.geometry.sensitivity import flank_sensitivity
from toothscan.geometry.variables import changed_design
from toothscan.simulator.instrument import SimInstrument, Timing
from toothscan.simulator.url import open_sim

DESIGN = load_design(example(DEFAULT_DESIGN))
ERROR = {(s, k): v for s in ("concave", "convex")
         for k, v in (("radial_setting", 0.04), ("cradle_angle", -0.02))}
CUT, CUT_TEXT = changed_design(DESIGN, "gear", ERROR)
FAST = Timing(accel=None)


def samples(inst, side="convex"):
    plan = grid_plan(DESIGN, "gear", side, rows=5, cols=4)
    inst.home()
    out = []
    for line in plan.lines:
        out += [xyz for _, _, xyz in inst.scan_samples(line.id, line.probe_centres,
                                                       line.normals)]
    return np.array(out), plan


def test_the_cut_flank_is_generated_by_the_cut_settings():
    inst = SimInstrument(DESIGN, "new", seed=2, noise_um=0.0, timing=FAST, cut=CUT)
    assert inst.identify().design_hash == DESIGN.hash != CUT.hash
    centres, _ = samples(inst)
    cut = nominal_flank(CUT, "gear", "convex").project(centres)
    np.testing.assert_allclose(cut.distance, 1.0, atol=1e-8)  # ball on the cut flank
    design = nominal_flank(DESIGN, "gear", "convex")
    moved = design.project(centres).distance - 1.0
    # the flank moved by what the settings change makes (the linear model, to 1 %)
    lin = flank_sensitivity(design, cut.face, cut.profile, ["radial_setting", "cradle_angle"]
                            ) @ np.array([0.04, -0.02])
    assert np.max(np.abs(moved)) > 5e-3
    np.testing.assert_allclose(moved, lin, atol=0.01 * np.max(np.abs(lin)))
    # the ground truth's form is that displacement, at the design flank's coordinates
    proj = design.project(centres)
    np.testing.assert_allclose(inst.truth.form(proj.face, proj.profile, "convex"), moved,
                               atol=1e-6)


def test_wear_and_noise_go_on_top_and_the_scenario_form_error_goes():
    worn = SimInstrument(DESIGN, "severe", seed=3, noise_um=0.0, timing=FAST, cut=DESIGN)
    clean = SimInstrument(DESIGN, "new", seed=3, noise_um=0.0, timing=FAST, cut=DESIGN)
    f, p = np.meshgrid(np.linspace(-0.9, 0.9, 7), np.linspace(-0.9, 0.9, 7))
    assert np.max(np.abs(clean.truth.form(f, p, "concave"))) < 1e-9
    assert np.max(np.abs(clean.truth.deviation(f, p, "concave"))) < 1e-9
    depth = worn.truth.depth(f, p, "concave")
    assert depth.min() < -5e-3
    np.testing.assert_allclose(worn.truth.deviation(f, p, "concave"), depth, atol=1e-9)
    centres, _ = samples(clean, "concave")
    nominal = nominal_flank(DESIGN, "gear", "concave")
    np.testing.assert_allclose(nominal.project(centres).distance, 1.0, atol=1e-8)
    noisy = SimInstrument(DESIGN, "new", seed=3, noise_um=0.3, timing=FAST, cut=DESIGN)
    spread = nominal.project(samples(noisy, "concave")[0]).distance - 1.0
    assert 0.1e-3 < np.std(spread) < 0.6e-3


def test_a_cut_design_must_have_the_same_blank():
    other = load_design(example("spiral-bevel-38x51.toml"))
    with pytest.raises(BadInput, match="the gear blank differs from the design's"):
        SimInstrument(DESIGN, "new", timing=FAST, cut=other)


def test_the_url_takes_a_cut_design(tmp_path):
    path = tmp_path / "cut.toml"
    path.write_text(CUT_TEXT)
    inst = open_sim(f"sim://?scenario=new&noise_um=0&accel=0&cut={path}")
    assert inst.cut is not None and inst.cut.hash == CUT.hash
    assert inst.identify().design_hash == DESIGN.hash
    with pytest.raises(BadInput, match="no such file"):
        open_sim(f"sim://?cut={tmp_path / 'missing.toml'}")
    (tmp_path / "bad.toml").write_text("[pair\n")
    with pytest.raises(BadInput, match="not valid TOML"):
        open_sim(f"sim://?cut={tmp_path / 'bad.toml'}")
