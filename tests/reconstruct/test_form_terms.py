"""Form terms of the unworn flank (reconstruct.deviations.unworn_form) against planted and
simulated truth."""

from __future__ import annotations

import numpy as np
import pytest

from tests.reconstruct.helpers import simulated_scan
from tests.reconstruct.test_pipeline import _scans
from toothscan.geometry.flank import nominal_flank
from toothscan.geometry.planning import contact_line_plan
from toothscan.reconstruct.deviations import FORM_TERMS, form_basis, split_form, unworn_form
from toothscan.reconstruct.pipeline import build_surface
from toothscan.reconstruct.synthetic import Patch, SyntheticFlank
from toothscan.simulator.instrument import SimInstrument, Timing

FORM = {"offset": 0.0, "pressure_angle": 0.8e-3, "spiral_angle": -1.2e-3,
        "profile_crowning": 1.5e-3, "lengthwise_crowning": 2.5e-3, "twist": 0.5e-3}
# a wide band through the middle of the flank, fading out over most of its half-width
BAND = [Patch(0.0, 0.0, 1.6, 0.45, 0.008, edge=0.7)]


def test_a_wide_band_is_not_read_as_less_crowning():
    flank = SyntheticFlank(form=FORM, patches=BAND)
    build, _ = _scans(flank, sigma=0.3e-3, seed=3)
    res = build_surface(build, 1.0, flank)
    dev, sigma = res.deviation, res.summary["sigma_um"] * 1e-3
    for k in FORM_TERMS[1:]:
        assert res.form_terms[k] == pytest.approx(FORM[k], abs=0.2e-3), k
    # the one-sided envelope on every point takes in the faint edges of the band
    envelope, _ = split_form(dev.face, dev.profile, dev.d, None, sigma)
    assert FORM["profile_crowning"] - envelope["profile_crowning"] > 0.4e-3
    fit = unworn_form(dev.face, dev.profile, dev.d, res.comp.faces, sigma)
    assert fit.terms == res.form_terms
    # the points the fit used lie outside the band and its fading edge
    assert np.all(flank.wear_depth(dev.face[fit.unworn], dev.profile[fit.unworn]) < 0.6e-3)
    assert fit.iterations >= 1


def test_without_wear_the_fit_is_least_squares():
    flank = SyntheticFlank(form=FORM)
    build, _ = _scans(flank, sigma=0.3e-3, seed=4)
    res = build_surface(build, 1.0, flank)
    dev = res.deviation
    a = form_basis(dev.face, dev.profile)
    coef = np.linalg.lstsq(a, dev.d, rcond=None)[0]
    assert res.summary["form_fit"]["points"] >= 0.98 * len(dev.d)
    assert np.allclose([res.form_terms[k] for k in FORM_TERMS], coef, atol=0.05e-3)


@pytest.mark.parametrize("scenario, bound", [("new", None), ("severe", 0.2)])
def test_simulated_form_terms(hypoid, scenario, bound):
    """new: every term within 0.1 µm of the simulator's; severe: within 20 % or 0.2 µm."""
    plan = contact_line_plan(hypoid, "convex", lines=17, points=31, probe_radius=1.0)
    sim = SimInstrument(hypoid, scenario, seed=1, noise_um=0.3, probe_radius=1.0,
                        timing=Timing(accel=None))
    sim.home()
    scan = simulated_scan(sim, plan.lines)
    res = build_surface(scan, 1.0, nominal_flank(hypoid, "gear", "convex"))
    true = sim.truth.flanks["convex"].deviation.form
    names = {"pressure_angle": "pressure", "spiral_angle": "spiral", "twist": "twist",
             "profile_crowning": "profile_crowning",
             "lengthwise_crowning": "lengthwise_crowning"}
    for key, attr in names.items():
        t_um = 1e3 * getattr(true, attr)
        limit = 0.1 if bound is None else max(bound, 0.2 * abs(t_um))
        assert res.summary["form_terms_um"][key] == pytest.approx(t_um, abs=limit), key
