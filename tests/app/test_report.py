"""The one report page: every reconstruction writes the data files, the maps and report.html
with :func:`toothscan.report.write_report`; the page's sections, its fixed colour scale and
its verdict."""

from __future__ import annotations

import json
import re
from xml.etree import ElementTree

import numpy as np
import pytest

from tests.reconstruct.test_pipeline import _scans
from toothscan.reconstruct.pipeline import Options, reconstruct
from toothscan.reconstruct.topography import GridSpec
from toothscan.report import SECTIONS, ReportSettings, write_report
from toothscan.report_sections import flexibility_rows
from toothscan.tolerances import load_tolerance

TOLERANCE = """
name = "synthetic"
[form]
pressure_angle = 5.0
[topography]
point = 4.0
[wear]
area_percent = 50.0
"""


@pytest.fixture(scope="module")
def worn_result(worn):
    build, val = _scans(worn)
    return reconstruct(build, 1.0, worn, val, worn.true_distance, Options())


def test_report_of_a_points_csv_links_every_file(worn, worn_result, tmp_path):
    files = write_report(worn_result, tmp_path, source="scan.csv", nominal=worn, side="convex")
    for name in ("model.json", "mesh.ply", "segmentation.json", "deviations.csv",
                 "summary.json", "topography.svg", "segmentation.svg", "errors.svg",
                 "report.html"):
        assert (tmp_path / name).stat().st_size > 0
    page = files["report"].read_text()
    for key, path in files.items():
        if key != "report":
            assert f'href="{path.name}"' in page
    assert "Tooth flank topography — scan.csv" in page
    assert "<h2>Run</h2>" not in page  # no stored run behind a CSV
    assert f"{100 * worn_result.segmentation.area_ratio:.1f} %" in page
    assert "NO TOLERANCE GIVEN" in page and files.status is None
    for svg in tmp_path.glob("*.svg"):
        assert ElementTree.parse(svg).getroot().tag == "{http://www.w3.org/2000/svg}svg"


def test_the_grid_and_the_summary_agree(worn, worn_result, tmp_path):
    write_report(worn_result, tmp_path, source="scan.csv", nominal=worn,
                 settings=ReportSettings(grid=GridSpec(15, 15)))
    summary = json.loads((tmp_path / "summary.json").read_text())
    topo = summary["topography"]
    assert topo["grid"] == [15, 15] and len(topo["values_um"]) == 15
    assert len(topo["face_mm"]) == 15 and np.all(np.diff(topo["face_mm"]) > 0)
    page = (tmp_path / "report.html").read_text()
    cells = re.findall(r'data-summary="topography\.values_um\.(\d+)\.(\d+)"[^>]*>([^<]*)<', page)
    assert len(cells) == 15 * 15
    for j, i, text in cells:
        value = topo["values_um"][int(j)][int(i)]
        assert text == ("—" if value is None else f"{value:.1f}".replace("-0.0", "0.0"))


def test_the_colour_scale_is_fixed(worn, worn_result, tmp_path):
    """The same scale whatever the data: the default, a tolerance's band x 1.5, or --scale."""
    tol = tmp_path / "tol.toml"
    tol.write_text(TOLERANCE)
    assert ReportSettings().scale() == 10.0
    assert ReportSettings(load_tolerance(tol)).scale() == 6.0
    assert ReportSettings(load_tolerance(tol), scale_um=25.0).scale() == 25.0
    write_report(worn_result, tmp_path / "a", nominal=worn,
                 settings=ReportSettings(load_tolerance(tol)))
    svg = (tmp_path / "a" / "topography.svg").read_text()
    assert "fixed at ± 6 µm" in svg and "tolerance band -4 / +4 µm" in svg
    assert json.loads((tmp_path / "a" / "summary.json").read_text())["colour_scale_um"] == 6.0


def test_the_verdict_heads_the_page(worn, worn_result, tmp_path):
    tol = tmp_path / "tol.toml"
    tol.write_text(TOLERANCE)
    files = write_report(worn_result, tmp_path / "r", nominal=worn,
                         settings=ReportSettings(load_tolerance(tol)))
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    verdict = summary["verdict"]
    # an 8 µm deep planted wear patch is outside a ± 4 µm band
    assert verdict["status"] == "fail" and files.status == "fail"
    grid = [i for i in verdict["items"] if i["item"].startswith("grid.")]
    assert any(i["status"] == "fail" for i in grid)
    for item in verdict["items"]:
        if item["measured"] is not None:
            lo = -np.inf if item["lower"] is None else item["lower"]
            hi = np.inf if item["upper"] is None else item["upper"]
            assert (item["status"] == "pass") == (lo <= item["measured"] <= hi)
            assert item["margin"] == pytest.approx(min(item["measured"] - lo,
                                                       hi - item["measured"]), abs=1e-3)
    page = files["report"].read_text()
    assert page.index('badge fail') < page.index("<h2>Topography")
    assert 'class="out"' in page  # the failing grid cells are outlined


def test_sections_are_a_list_others_can_extend(worn_result, worn, tmp_path, monkeypatch):
    """Another block (a correction section, say) slots in by name and position."""
    before = write_report(worn_result, tmp_path / "a", nominal=worn)["report"].read_text()
    sections = list(SECTIONS)
    names = [name for name, _ in sections]
    sections.insert(names.index("appendix"), ("correction", lambda page: "<h2>Correction</h2>"))
    monkeypatch.setattr("toothscan.report.SECTIONS", sections)
    page = write_report(worn_result, tmp_path / "b", nominal=worn)["report"].read_text()
    assert page.index("<h2>Correction</h2>") < page.index("Appendix A.")
    assert page.index("<h2>Form terms") < page.index("<h2>Correction</h2>")
    assert "<h2>Correction</h2>" not in before


def test_report_shows_the_chosen_flexibility_and_the_band(worn, tmp_path):
    build, val = _scans(worn)
    res = reconstruct(build, 1.0, worn, val, worn.true_distance, Options())
    page = write_report(res, tmp_path, source="scan.csv")["report"].read_text()
    s = res.summary
    assert "Model flexibility and uncertainty" in page
    assert f"{s['smoothing']['edf']:.1f} of {s['smoothing']['points']} points" in page
    assert f"{s['sigma_hat_um']:.3f} µm" in page
    assert f"± {s['band_um']['median']:.2f}" in page
    assert f"{100 * s['toothscan']['band_coverage']:.1f} %" in page
    interp = reconstruct(build, 1.0, worn, val, worn.true_distance, Options(fit="interpolating"))
    assert flexibility_rows(interp.summary)[0][1].startswith("the source paper's")
