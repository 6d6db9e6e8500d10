"""End to end: the demo path on a short plan (simulator on a pty and Modbus TCP, serial scan
with live reconstruction, SQLite store, offline reprocessing, report)."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from pathlib import Path
from xml.etree import ElementTree

import numpy as np
import pytest

from tests.app.qif_schema import validate
from toothscan.acquisition.store import RunStore
from toothscan.demo import run_demo
from toothscan.examples import NEW_GEAR_TOLERANCE, example
from toothscan.report import ReportSettings
from toothscan.tolerances import load_tolerance


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory):
    out = tmp_path_factory.mktemp("demo")
    settings = ReportSettings(load_tolerance(str(example(NEW_GEAR_TOLERANCE))))
    return run_demo(out, lines=7, points=13, validation=2, accel=None, progress=False,
                    say=lambda _: None, settings=settings), out


def test_the_severe_demo_fails_the_new_gear_tolerance(demo) -> None:
    res, out = demo
    assert res.files.status == "fail" and res.summary["verdict"]["status"] == "fail"
    assert "wear.area_percent" in res.summary["verdict"]["failing"]
    assert '<span class="badge fail">FAIL</span>' in (out / "report.html").read_text()


def test_the_demo_run_exports_valid_qif(demo, tmp_path: Path) -> None:
    res, out = demo
    qif = tmp_path / "demo.qif"
    cmd = [sys.executable, "-m", "toothscan.cli", "export", res.run_id, "--db",
           str(out / "runs.db"), "--format", "qif", "-o", str(qif), "--tolerance",
           str(example(NEW_GEAR_TOLERANCE))]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    validate(qif)


def test_offline_reprocessing_gives_the_live_model(demo) -> None:
    res, _ = demo
    assert res.exit_status == "success"
    assert res.live_offline_max_diff <= 1e-9


def test_report_files_and_figures(demo) -> None:
    res, out = demo
    for name in ("report.html", "model.json", "mesh.ply", "segmentation.json", "deviations.csv",
                 "summary.json", "plan.svg", "topography.svg", "segmentation.svg", "errors.svg",
                 "run.json", "runs.db", "run.jsonl", "plan.json"):
        assert (out / name).stat().st_size > 0, name
    for png in out.glob("*.png"):
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    for svg in out.glob("*.svg"):  # well-formed XML with an SVG root
        assert ElementTree.parse(svg).getroot().tag == "{http://www.w3.org/2000/svg}svg"
    page = (out / "report.html").read_text()
    sections = ["Topography", "Form terms", "Wear segmentation", "Errors at the validation lines",
                "Design and plan", "Faults", "Line timings",
                "Appendix A. Comparison with the source paper"]
    at = [page.index(f">{section}") for section in sections]
    assert at == sorted(at)  # in this order, the source paper's table last
    for img in ("plan.svg", "topography.svg", "segmentation.svg", "errors.svg"):
        assert f'src="{img}"' in page
    summary = json.loads((out / "summary.json").read_text())
    assert summary["toothscan"]["points"] >= 7 * 13
    # The demo scores against the simulator's ground truth as well.
    assert 0.0 <= summary["segmentation_iou_vs_truth"] <= 1.0
    assert summary["toothscan"]["max_true_um"] < summary["baseline"]["max_true_um"]
    assert "Against the simulator's ground truth" in page
    assert summary["baseline"]["meshes"] == 2 * (13 - 1) * (7 - 1)
    model = json.loads((out / "model.json").read_text())
    assert model["type"] == "nurbs_surface" and model["units"] == "mm"
    assert np.asarray(model["control_points"]).shape[2] == 3


def test_the_run_is_stored_with_every_line(demo) -> None:
    res, out = demo
    with RunStore(out / "runs.db", create=False) as store:
        info = store.run(res.run_id)
    assert info["status"] == "success"
    assert len(info["lines"]) == 9 and all(li["n_samples"] == 13 for li in info["lines"])


def test_servers_are_released(demo) -> None:
    res, _ = demo
    for endpoint in res.endpoints:
        kind, _, where = endpoint.partition(": ")
        if kind == "modbus-tcp":
            host, port = where.rsplit(":", 1)
            with pytest.raises(OSError), socket.create_connection((host, int(port)), timeout=1):
                pass
        elif kind == "serial":
            assert not Path(where).exists() or where.startswith("socket://")


def test_report_command_rewrites_the_report(demo, tmp_path: Path) -> None:
    res, out = demo
    cmd = [sys.executable, "-m", "toothscan.cli", "report", res.run_id, "--db",
           str(out / "runs.db"), "-o", str(tmp_path / "again")]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    first = json.loads((out / "model.json").read_text())
    again = json.loads((tmp_path / "again" / "model.json").read_text())
    assert np.max(np.abs(np.asarray(first["control_points"]) -
                         np.asarray(again["control_points"]))) <= 1e-9
