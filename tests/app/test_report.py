"""The one report page: every reconstruction writes the data files, the pictures and
report.html with :func:`toothscan.report.write_report`."""

from __future__ import annotations

from tests.reconstruct.test_pipeline import _scans
from toothscan.reconstruct.pipeline import Options, reconstruct
from toothscan.report import flexibility_rows, write_report


def test_report_of_a_points_csv_links_every_file(worn, tmp_path):
    build, val = _scans(worn)
    res = reconstruct(build, 1.0, worn, val, worn.true_distance, Options())
    files = write_report(res, tmp_path, source="scan.csv")
    for name in ("model.json", "mesh.ply", "segmentation.json", "deviations.csv",
                 "summary.json", "deviation.svg", "segmentation.svg", "errors.svg",
                 "report.html"):
        assert (tmp_path / name).stat().st_size > 0
    page = files["report"].read_text()
    for key, path in files.items():
        if key != "report":
            assert f'href="{path.name}"' in page
    assert "Digital real tooth surface — scan.csv" in page
    assert "<h2>Run</h2>" not in page  # no stored run behind a CSV
    assert f"{100 * res.segmentation.area_ratio:.1f} %" in page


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
