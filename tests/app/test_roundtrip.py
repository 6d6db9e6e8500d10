"""Same data, same verdict: a run exported as CSV, JSONL or QIF and imported again reports
exactly as the original (verdict, form terms, wear area, model); a reconstruction without
design says that its deviations are against a best-fit surface."""

from __future__ import annotations

import json
from typing import Any

import pytest

from toothscan.cli import run
from toothscan.examples import example
from toothscan.reconstruct.pipeline import BEST_FIT_NOTE


def _timeless(value: Any) -> Any:
    """``value`` without the keys that time the work (they differ run to run)."""
    if isinstance(value, dict):
        return {k: _timeless(v) for k, v in value.items() if "time" not in k}
    if isinstance(value, list):
        return [_timeless(v) for v in value]
    return value


def _report(db, run_id: str, out, tolerance: str) -> tuple[int, dict, str]:
    code = run(["report", run_id, "--db", str(db), "-o", str(out), "--tolerance", tolerance])
    return code, json.loads((out / "summary.json").read_text()), (out / "model.json").read_text()


@pytest.fixture(scope="module")
def original(sim_runs, tmp_path_factory):
    out = tmp_path_factory.mktemp("original")
    return _report(sim_runs.db, sim_runs.severe, out, sim_runs.tolerance)


@pytest.mark.parametrize("fmt", ["csv", "jsonl", "qif"])
def test_export_import_report_gives_the_same_verdict(sim_runs, original, tmp_path, capsys, fmt):
    exported, db = tmp_path / f"run.{fmt}", tmp_path / "other.db"
    assert run(["export", sim_runs.severe, "--db", str(sim_runs.db), "--format", fmt, "-o",
                str(exported)]) == 0
    capsys.readouterr()
    assert run(["import", str(exported), "--db", str(db)]) == 0  # CSV: no --probe-radius
    imported = capsys.readouterr().out.split()[-1]
    code, summary, model = _report(db, imported, tmp_path / "report", sim_runs.tolerance)
    want_code, want, want_model = original
    assert code == want_code == 3  # the worn flank fails the new-gear tolerance
    assert summary["reference"] == "nominal" and summary["reference_note"] == ""
    for term, value in want["form_terms_um"].items():
        assert abs(summary["form_terms_um"][term] - value) <= 1e-9, term
    assert summary["area_ratio"] == want["area_ratio"] and 0.3 < want["area_ratio"] < 0.8
    assert summary["toothscan"]["validation_points"] == want["toothscan"]["validation_points"] > 0
    assert _timeless(summary) == _timeless(want)  # verdict, grid, segmentation, everything
    assert model == want_model


def test_csv_import_keeps_design_member_and_roles(sim_runs, tmp_path, capsys):
    exported, db = tmp_path / "run.csv", tmp_path / "other.db"
    assert run(["export", sim_runs.severe, "--db", str(sim_runs.db), "--format", "csv", "-o",
                str(exported)]) == 0
    assert run(["import", str(exported), "--db", str(db)]) == 0
    new_id = capsys.readouterr().out.split()[-1]
    assert run(["show", sim_runs.severe, "--db", str(sim_runs.db), "--json"]) == 0
    before = json.loads(capsys.readouterr().out)
    assert run(["show", new_id, "--db", str(db), "--json"]) == 0
    after = json.loads(capsys.readouterr().out)
    assert after["design_hash"] == before["design_hash"] != ""
    assert after["member"] == "gear" and after["probe_radius"] == before["probe_radius"]
    roles = [(li["line_id"], li["role"]) for li in before["lines"]]
    assert [(li["line_id"], li["role"]) for li in after["lines"]] == roles
    assert sum(role == "validation" for _, role in roles) == 4


def test_reconstruct_without_design_says_best_fit(sim_runs, tmp_path, capsys):
    exported = tmp_path / "run.csv"
    assert run(["export", sim_runs.severe, "--db", str(sim_runs.db), "--format", "csv", "-o",
                str(exported)]) == 0
    capsys.readouterr()
    assert run(["reconstruct", str(exported), "-o", str(tmp_path / "free")]) == 0
    out = capsys.readouterr().out
    assert out.splitlines()[0] == (f"note: {BEST_FIT_NOTE} (the file names design "
                                   "hypoid-6x37: give it with --design)")
    free = json.loads((tmp_path / "free" / "summary.json").read_text())
    assert free["reference"] == "best-fit" and free["reference_note"] == BEST_FIT_NOTE
    assert BEST_FIT_NOTE in (tmp_path / "free" / "report.html").read_text()
    # with the design, from the same file: the stored run's reconstruction, no note
    assert run(["reconstruct", str(exported), "-o", str(tmp_path / "nominal"), "--design",
                str(example("hypoid-6x37.toml"))]) == 0
    assert "note:" not in capsys.readouterr().out
    nominal = json.loads((tmp_path / "nominal" / "summary.json").read_text())
    assert nominal["reference_note"] == "" and nominal["toothscan"]["validation_points"] > 0
    assert BEST_FIT_NOTE not in (tmp_path / "nominal" / "report.html").read_text()
    assert run(["report", sim_runs.severe, "--db", str(sim_runs.db), "-o",
                str(tmp_path / "stored")]) == 0
    stored = json.loads((tmp_path / "stored" / "summary.json").read_text())
    assert nominal["form_terms_um"] == stored["form_terms_um"]
    assert nominal["area_ratio"] == stored["area_ratio"] != free["area_ratio"]
