"""QIF 3.0 results: every document toothscan writes validates against the official schema,
carries the form terms and grid with tolerances and status, and reads back into a run with
the points and metadata it was written from."""

from __future__ import annotations

import json
from xml.etree import ElementTree as ET

import numpy as np
import pytest

from tests.app.qif_schema import validate
from toothscan.acquisition.store import RunStore
from toothscan.cli import run
from toothscan.qif import NS
from toothscan.qif_read import read_qif

Q = f"{{{NS}}}"


@pytest.fixture(scope="module")
def exported(sim_runs, tmp_path_factory):
    """QIF documents of the new gear (both flanks, with the tolerance), of the worn flank
    (without one) and of the 5 x 9 grid."""
    out = tmp_path_factory.mktemp("qif")
    docs = {
        "new": (sim_runs.new_both, ["--tolerance", sim_runs.tolerance]),
        "severe": (sim_runs.severe, []),
        "grid59": (sim_runs.grid59, ["--tolerance", sim_runs.tolerance]),
    }
    for name, (run_id, extra) in docs.items():
        assert run(["export", run_id, "--db", str(sim_runs.db), "--format", "qif", "-o",
                    str(out / f"{name}.qif"), *extra]) == 0
    return out


def test_every_document_validates_against_the_schema(exported):
    validate(*sorted(exported.glob("*.qif")))


def test_characteristics_carry_values_tolerances_and_status(sim_runs, exported, tmp_path):
    root = ET.parse(exported / "new.qif").getroot()
    defs = root.findall(f"{Q}Characteristics/{Q}CharacteristicDefinitions/"
                        f"{Q}UserDefinedLinearCharacteristicDefinition")
    meas = root.findall(f".//{Q}CharacteristicMeasurements/"
                        f"{Q}UserDefinedLinearCharacteristicMeasurement")
    assert len(defs) == len(meas) == 2 * (6 + 9 * 5)  # two flanks: form terms and the grid
    assert all(d.find(f"{Q}Tolerance/{Q}MaxValue").get("linearUnit") == "um" for d in defs)
    status = {m.findtext(f"{Q}Status/{Q}CharacteristicStatusEnum") for m in meas}
    assert status <= {"PASS", "INDETERMINATE"} and "PASS" in status
    assert root.findtext(f".//{Q}InspectionStatus/{Q}InspectionStatusEnum") == "PASS"
    # the values are those of the report's summary
    assert run(["report", sim_runs.new_both, "--db", str(sim_runs.db), "-o", str(tmp_path),
                "--tolerance", sim_runs.tolerance]) == 0
    s = json.loads((tmp_path / "tooth0-convex" / "summary.json").read_text())
    items = {i.get("id"): i.findtext(f"{Q}Name") for i in
             root.findall(f".//{Q}UserDefinedLinearCharacteristicItem")}
    by_name = {items[m.findtext(f"{Q}CharacteristicItemId")]: m for m in meas}
    twist = by_name["tooth 0, convex: twist"]
    assert float(twist.findtext(f"{Q}Value")) == pytest.approx(s["form_terms_um"]["twist"],
                                                               abs=1e-6)
    grid = by_name["tooth 0, convex: grid 2.4"]
    assert float(grid.findtext(f"{Q}Value")) == pytest.approx(
        s["topography"]["values_um"][2][4], abs=1e-3)


def test_without_a_tolerance_nothing_is_judged(exported):
    root = ET.parse(exported / "severe.qif").getroot()
    assert root.find(f".//{Q}UserDefinedLinearCharacteristicDefinition/{Q}NonTolerance") \
        is not None
    assert root.findtext(f".//{Q}InspectionStatus/{Q}InspectionStatusEnum") == "NOT_CALCULATED"


def test_a_failing_part_fails_in_qif(exported):
    root = ET.parse(exported / "grid59.qif").getroot()
    assert root.findtext(f".//{Q}InspectionStatus/{Q}InspectionStatusEnum") == "FAIL"
    status = [m.findtext(f"{Q}Status/{Q}CharacteristicStatusEnum") for m in
              root.iterfind(f".//{Q}UserDefinedLinearCharacteristicMeasurement")]
    assert "FAIL" in status


def test_the_round_trip_gives_back_the_points_and_metadata(sim_runs, exported, tmp_path,
                                                           capsys):
    db = tmp_path / "imported.db"
    assert run(["import", str(exported / "new.qif"), "--db", str(db)]) == 0
    run_id = capsys.readouterr().out.strip()
    assert run_id == sim_runs.new_both
    with RunStore(sim_runs.db, create=False) as a, RunStore(db, create=False) as b:
        before, after = a.run(run_id), b.run(run_id)
        for key in ("operator", "part", "design_hash", "probe_radius", "status", "created",
                    "n_lines", "n_samples"):
            assert after[key] == before[key], key
        assert after["sessions"][0]["instrument"] == before["sessions"][0]["instrument"]
        lines_a, lines_b = list(a.committed_lines(run_id)), list(b.committed_lines(run_id))
        assert len(lines_a) == len(lines_b) == 42
        for (la, _, sa), (lb, _, sb) in zip(lines_a, lines_b, strict=True):
            assert (la.line_id, la.tooth, la.flank) == (lb.line_id, lb.tooth, lb.flank)
            assert np.array_equal(sa, sb)  # bit for bit: seq, index and xyz
            assert np.array_equal(la.normals[sa["idx"]], lb.normals[sb["idx"]])
    # a second import of the same run is refused, in one line
    assert run(["import", str(exported / "new.qif"), "--db", str(db)]) == 2
    assert "already in" in capsys.readouterr().err


def test_the_reader_gives_the_nominal_and_measured_sets(exported):
    qif = read_qif(exported / "severe.qif")
    assert qif.part == {"serial": "P-severe"} and qif.operator == "anna"
    assert qif.probe_radius == 1.0 and qif.instrument["model"] == "toothscan-sim"
    assert len(qif.lines) == 21 and all(len(ln.xyz) == 31 for ln in qif.lines)
    assert [ln.role for ln in qif.lines].count("validation") == 4
    root = ET.parse(exported / "severe.qif").getroot()
    nominal = root.findall(f"{Q}Features/{Q}NominalPointSets/{Q}NominalPointSet")
    assert len(nominal) == 21
    first = np.array(nominal[0].find(f"{Q}MeasurePoint/{Q}Point").text.split(), float)
    # the probe centre lies one ball radius off the nominal surface point
    assert np.linalg.norm(qif.lines[0].xyz[0] - first) == pytest.approx(1.0, abs=0.05)


@pytest.mark.parametrize("damage, message", [
    (lambda t: t.replace("<QIFDocument", "<Other", 1).replace("</QIFDocument>", "</Other>"),
     "not a QIF 3 document"),
    (lambda t: t[: len(t) // 2], "not a readable XML file"),
    (lambda t: t.replace('name="run_id"', 'name="x"', 1), "not written by toothscan"),
    (lambda t: t.replace("<Compensated>false", "<Compensated>true", 1), "compensated points"),
])
def test_damaged_documents_are_bad_input(exported, tmp_path, capsys, damage, message):
    bad = tmp_path / "bad.qif"
    bad.write_text(damage((exported / "severe.qif").read_text()))
    assert run(["import", str(bad), "--db", str(tmp_path / "x.db")]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1
