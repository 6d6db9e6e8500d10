"""``toothscan correct``: corrective machine settings from a stored run of a simulated member
cut by a mis-set machine, the closed loop end to end, the report section and bad input."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from tests.acquisition.helpers import ROOT, cli
from tests.robustness.helpers import cli as run_cli
from toothscan.acquisition.store import RunStore
from toothscan.closed_loop import closed_loop, scan_cut
from toothscan.correct import correct_run
from toothscan.examples import DEFAULT_DESIGN, example
from toothscan.geometry.design import load_design
from toothscan.geometry.plan import ScanPlan
from toothscan.geometry.planning import contact_line_plan, grid_plan
from toothscan.geometry.variables import changed_design
from toothscan.simulator.mis_set import machine_error

DESIGN_PATH = example(DEFAULT_DESIGN)
DESIGN = load_design(DESIGN_PATH)
ERROR = {(s, k): v for s in ("concave", "convex")
         for k, v in (("radial_setting", 0.06), ("cradle_angle", -0.03),
                      ("machine_root_angle", 0.02))}


def _scan(tmp: Path, db: Path, cut_text: str, plan: Path, name: str,
          scenario: str = "severe", seed: int = 1) -> str:
    cut = tmp / f"{name}.toml"
    cut.write_text(cut_text)
    url = f"sim://?scenario={scenario}&seed={seed}&accel=0&cut={cut}"
    code, out, err = run_cli("scan", "--plan", str(plan), "--instrument", url, "--db", str(db))
    assert code == 0, err
    return out.splitlines()[0]


@pytest.fixture(scope="module")
def loop_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("loop")


@pytest.fixture(scope="module")
def gear_plan(loop_dir) -> Path:
    path = loop_dir / "plan.json"
    contact_line_plan(DESIGN, "both", lines=9, points=15).save(path)
    return path


@pytest.fixture(scope="module")
def first_loop(loop_dir, gear_plan) -> dict:
    """A gear cut by a mis-set machine, scanned and corrected; then re-cut with the corrected
    settings plus the same machine error and corrected again (both outputs kept)."""
    db = loop_dir / "runs.db"
    run = _scan(loop_dir, db, changed_design(DESIGN, "gear", ERROR)[1], gear_plan, "cut")
    first = run_cli("correct", run, "--db", str(db), "-o",
                    str(loop_dir / "first" / "corrected.toml"))
    assert first[0] == 0, first[2]
    corrected = load_design(loop_dir / "first" / "corrected.toml")
    recut = changed_design(corrected, "gear", ERROR)[1]
    run2 = _scan(loop_dir, db, recut, gear_plan, "recut", seed=2)
    second = run_cli("correct", run2, "--db", str(db), "-o",
                     str(loop_dir / "second" / "corrected.toml"))
    assert second[0] == 0, second[2]
    return {"run": run, "out": first[1]}


def test_correct_writes_the_corrected_design_and_closes_the_loop(loop_dir, first_loop):
    run, out, out_dir = first_loop["run"], first_loop["out"], loop_dir / "first"
    assert "the run is worn" in out and "wear is not a machine error" in out
    assert "sliding_base" in out and "not separable from" in out
    text = (out_dir / "corrected.toml").read_text()
    assert text.startswith(f"# Corrected by `toothscan correct` from run {run}")
    data = json.loads((out_dir / "correction.json").read_text())
    assert data["run_id"] == run and data["member"] == "gear" and data["worn"]
    assert data["flanks"] == ["concave", "convex"]
    kept = {v["label"]: v for v in data["variables"] if v["kept"]}
    assert {"radial_setting", "cradle_angle"} <= set(kept)
    assert {v["unit"] for v in data["variables"]} == {"mm", "deg"}
    assert kept["radial_setting"]["correction"] == pytest.approx(-0.06, abs=5e-3)
    assert all(v["uncertainty"] > 0 for v in kept.values())
    assert len(data["singular_values_um"]) == len(kept) and data["condition"] >= 1
    before = max(f["rms_um"] for f in data["form_before"].values())
    assert before > 20 and max(f["rms_um"] for f in data["form_after_predicted"].values()) < 2
    assert len(data["topography"]["face"]) == data["points"]
    # only settings differ, and only those corrected
    raw = tomllib.loads(text)
    for side in ("concave", "convex"):
        for key, value in raw["gear"][side].items():
            name = key.rsplit("_", 1)[0]
            change = kept.get(name, kept.get(f"{side}.{name}", {"correction": 0.0}))
            old = DESIGN.raw["gear"][side].get(key, 0.0)
            assert value == pytest.approx(old + change["correction"], abs=1e-9), key
            assert (value == old) == (change["correction"] == 0.0), key
    assert raw["pinion"] == DESIGN.raw["pinion"] and raw["gear"]["cutter"] == DESIGN.raw[
        "gear"]["cutter"]
    again = json.loads((loop_dir / "second" / "correction.json").read_text())
    after = max(f["rms_um"] for f in again["form_before"].values())
    assert after <= 0.1 * before, (before, after)



def test_the_report_gains_a_correction_section(capsys, loop_dir, first_loop):
    db = loop_dir / "runs.db"
    data = json.loads((loop_dir / "first" / "correction.json").read_text())
    code, _, err = cli(capsys, "report", data["run_id"], "--db", str(db), "--flank", "concave",
                       "-o", str(loop_dir / "first"))
    assert code == 0, err
    page = (loop_dir / "first" / "report.html").read_text()
    assert "<h2>Correction</h2>" in page and "corrected.toml" in page
    assert "radial_setting" in page and "form RMS before" in page
    code, _, err = cli(capsys, "report", data["run_id"], "--db", str(db), "--flank", "concave",
                       "-o", str(loop_dir / "plain"))
    assert code == 0, err
    assert "<h2>Correction</h2>" not in (loop_dir / "plain" / "report.html").read_text()
    broken = loop_dir / "broken"
    broken.mkdir()
    (broken / "correction.json").write_text(json.dumps({"run_id": data["run_id"]}))
    code, _, err = cli(capsys, "report", data["run_id"], "--db", str(db), "--flank", "convex",
                       "-o", str(broken))
    assert code == 0, err
    assert "is not a correction written by toothscan correct" in (
        broken / "report.html").read_text()
    other = json.loads((loop_dir / "second" / "correction.json").read_text())["run_id"]
    code, _, err = cli(capsys, "report", other, "--db", str(db), "--flank", "concave",
                       "-o", str(loop_dir / "first"))
    assert code == 0, err
    assert "<h2>Correction</h2>" not in (loop_dir / "first" / "report.html").read_text()


@pytest.fixture(scope="module")
def tiny_run(loop_dir) -> tuple[Path, str]:
    db = loop_dir / "tiny.db"
    plan = loop_dir / "tiny.json"
    grid_plan(DESIGN, "gear", "convex", rows=4, cols=4).save(plan)
    with RunStore(db) as store:
        run, _ = scan_cut(DESIGN, DESIGN, ScanPlan.load(plan), store, "new", 0)
    return db, run


@pytest.mark.parametrize(("args", "message"), [
    (["--variables", "radial_setting,radial"], "variable 'radial': unknown (known: radial_"),
    (["--variables", "ratio_of_roll"], "the formate member has no roll"),
    (["--free", "cradle_angle", "--variables", "radial_setting"],
     "--free cradle_angle: not among the variables asked"),
    (["--member", "pinion"], "measured the gear, not the pinion"),
    (["--flank", "concave"], "no committed lines on the concave flank"),
    (["--design", str(example("spiral-bevel-38x51.toml"))], "is not the run's design"),
    (["--design", "CORRUPT"], "not valid TOML"),
    ([], "16 measured points for 8 unknowns"),
    (["-o", "/proc/no/such/dir/c.toml", "--variables", "radial_setting"], "cannot create"),
])
def test_bad_input_is_one_line_and_exit_2(capsys, tiny_run, tmp_path, args, message):
    db, run = tiny_run
    if "CORRUPT" in args:
        (tmp_path / "corrupt.toml").write_text("[gear\nteeth = 37\n")
        args = [a.replace("CORRUPT", str(tmp_path / "corrupt.toml")) for a in args]
    if "-o" not in args:
        args = ["-o", str(tmp_path / "c.toml"), *args]
    code, out, err = cli(capsys, "correct", run, "--db", str(db), *args)
    assert code == 2 and message in err, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "c.toml").exists()


def test_no_machine_error_gives_zero_within_the_stated_uncertainty(tmp_path):
    plan = contact_line_plan(DESIGN, "convex", lines=9, points=15)
    with RunStore(tmp_path / "runs.db") as store:
        for seed in (5, 6):
            run, _ = scan_cut(DESIGN, DESIGN, plan, store, "new", seed)
            corr = correct_run(store, run).correction
            assert not corr.worn and corr.kept
            for e in corr.kept:
                assert abs(e.correction) <= 3.0 * e.uncertainty + 1e-5, e


def _loop(tmp_path, member, scenario, seeds, plan):
    rows = []
    with RunStore(tmp_path / f"{member}-{scenario}.db") as store:
        for seed in seeds:
            error = machine_error(DESIGN, member, seed)
            loop = closed_loop(DESIGN, plan, store, error, scenario, seed)
            rows.append(loop)
            assert loop.after.rms_um <= 0.1 * loop.before.rms_um, (seed, loop)
            assert loop.true_after_um <= 0.1 * loop.true_before_um, (seed, loop)
            assert loop.correction.correction.worn == (scenario != "new")
            if scenario == "new":
                assert loop.after.rms_um < 0.5 and loop.true_after_um < 0.5, (seed, loop)
    return rows


@pytest.mark.slow
def test_closed_loop_of_the_formate_gear(tmp_path):
    plan = contact_line_plan(DESIGN, "both", lines=9, points=15)
    _loop(tmp_path, "gear", "new", (0, 1), plan)
    _loop(tmp_path, "gear", "severe", (2,), plan)


@pytest.mark.slow
def test_closed_loop_of_the_generated_pinion(tmp_path):
    _loop(tmp_path, "pinion", "new", (0,), grid_plan(DESIGN, "pinion", "both", 7, 9))
    _loop(tmp_path, "pinion", "severe", (1,), grid_plan(DESIGN, "pinion", "both", 11, 15))


def test_the_loop_keeps_the_truth_honest(tmp_path):
    """The true form before a correction is what the machine error makes, and the
    reconstruction measures it (the form part, µm RMS, agrees within 2 %)."""
    plan = contact_line_plan(DESIGN, "convex", lines=9, points=15)
    with RunStore(tmp_path / "runs.db") as store:
        run, sim = scan_cut(DESIGN, changed_design(DESIGN, "gear", ERROR)[0], plan, store,
                            "new", 3)
        rc = correct_run(store, run)
    d = rc.correction.d
    f, p = rc.correction.face, rc.correction.profile
    true = sim.truth.form(f, p, "convex")
    assert np.sqrt(np.mean((d - true) ** 2)) < 0.5e-3
    assert rc.form_before["convex"].rms_um == pytest.approx(
        np.sqrt(np.mean(true**2)) * 1e3, rel=0.02)


def test_simulate_serves_a_part_cut_with_other_settings(capsys, tmp_path):
    """``toothscan simulate --cut-with`` over Modbus TCP, scanned and corrected by the tool:
    the correction undoes the radial setting the cut file changed."""
    cut = tmp_path / "cut.toml"
    cut.write_text(changed_design(DESIGN, "gear", {(s, "radial_setting"): 0.05
                                                   for s in ("concave", "convex")})[1])
    plan = tmp_path / "plan.json"
    contact_line_plan(DESIGN, "convex", lines=6, points=12).save(plan)
    server = subprocess.Popen(
        [sys.executable, "-m", "toothscan.cli", "simulate", "--design", str(DESIGN_PATH),
         "--cut-with", str(cut), "--scenario", "new", "--modbus-tcp", "127.0.0.1:0",
         "--accel", "0"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = server.stdout.readline()
        assert line.startswith("modbus-tcp: 127.0.0.1:"), server.stderr.read()
        db = tmp_path / "runs.db"
        code, out, err = cli(capsys, "scan", "--plan", str(plan), "--instrument",
                             f"modbus+tcp://{line.split(': ', 1)[1].strip()}", "--db", str(db))
        assert code == 0, err
    finally:
        server.send_signal(signal.SIGINT)
        server.communicate(timeout=20)
    assert server.returncode == 0
    code, out, err = cli(capsys, "correct", out.splitlines()[0], "--db", str(db), "--variables",
                         "radial_setting", "-o", str(tmp_path / "corrected.toml"))
    assert code == 0, err
    data = json.loads((tmp_path / "correction.json").read_text())
    assert data["variables"][0]["correction"] == pytest.approx(-0.05, abs=1e-3)
    bad = subprocess.run([sys.executable, "-m", "toothscan.cli", "simulate", "--design",
                          str(DESIGN_PATH), "--cut-with", str(tmp_path / "none.toml"),
                          "--modbus-tcp", "127.0.0.1:0"], cwd=ROOT, capture_output=True,
                         text=True, timeout=60)
    assert bad.returncode == 2 and "none.toml: no such file" in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1


def test_every_tooth_of_a_flank_goes_into_one_fit(tmp_path):
    plan = contact_line_plan(DESIGN, "both", lines=4, points=8, teeth=(0, 5))
    cut, _ = changed_design(DESIGN, "gear", ERROR)
    with RunStore(tmp_path / "runs.db") as store:
        run, _ = scan_cut(DESIGN, cut, plan, store, "new", 4)
        rc = correct_run(store, run)
    assert sorted((b.tooth, b.flank) for b in rc.rebuilt) == [
        (0, "concave"), (0, "convex"), (5, "concave"), (5, "convex")]
    assert len(rc.correction.d) == sum(len(b.result.deviation.d) for b in rc.rebuilt)
    radial = next(e for e in rc.correction.kept if e.unknown.name == "radial_setting")
    assert radial.correction == pytest.approx(-0.06, abs=5 * radial.uncertainty + 2e-3)
