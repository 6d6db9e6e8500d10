"""Conformance with a peer this project did not write: NIST's I++ DME 1.4 command context
checker and response parser over whole sessions of the driver (docs/ipp-dme.md,
Conformance). The tools are built once into the git-ignored ``.cache/nist-ipp``."""

from __future__ import annotations

import re

import numpy as np
import pytest

from tests.drivers.ipp_peer import REFERENCE, needs_reference, nist, wire
from toothscan.acquisition.engine import RunEngine
from toothscan.acquisition.store import RunStore
from toothscan.drivers.ipp_align import PartFrame
from toothscan.drivers.ipp_codec import parse_command, parse_numbers, parse_response
from toothscan.drivers.urls import open_instrument
from toothscan.geometry.planning import contact_line_plan

TEST_FILES = REFERENCE / "nist" / "test-files"
NEW_IN_143 = re.compile(r"^\d{5} (ScanOnCurve|ScanOnCurveDensity|ScanOnCurveHint)\(|"
                        r"Tool\.AvrRadius|Tool\.ScanPar")
"""Commands of I++ DME 1.4.3 that NIST's 1.4 tools do not know."""


def nist_file(path) -> list[str]:
    """The messages of one of NIST's own test files (separated by ``\\\\`` lines)."""
    text = path.read_bytes().decode("latin-1").replace("\r", "")
    return [ln for ln in text.split("\n") if ln.strip() and ln.strip() not in ("\\\\", ":")]


@needs_reference
def test_the_nist_tools_tell_good_from_bad(tmp_path):
    assert nist("commands", nist_file(TEST_FILES / "allCmdOK.prg"), tmp_path)[0] == 0
    assert nist("commands", nist_file(TEST_FILES / "checkerCmdErrors.prg"), tmp_path)[0] == 1
    assert nist("responses", nist_file(TEST_FILES / "allResOK.res"), tmp_path)[0] == 0
    assert nist("responses", nist_file(TEST_FILES / "parserResErrors.res"), tmp_path)[0] == 1


def scan_session(design, make_sim, servers, tmp_path, mode: str, version: str):
    """A whole run of a 17 x 31 contact-line plan over TCP, aligned to a part placed on the
    machine; returns (wire log, plan, stored lines)."""
    plan = contact_line_plan(design, "convex", lines=17, points=31)
    pose = PartFrame.from_axes([40.0, -25.0, 150.0], [0.0, 0.1, 1.0], [1.0, 0.0, 0.0])
    endpoint = servers(make_sim(seed=8)).add_ipp(pose=pose, version=version)
    log = tmp_path / "wire.log"
    origin, axis = ",".join(map(str, pose.origin)), ",".join(map(str, pose.rotation[:, 2]))
    xdir = ",".join(map(str, pose.rotation[:, 0]))
    inst = open_instrument(f"ipp://{endpoint}?tool=Probe1&radius=1&mode={mode}&log={log}"
                           f"&origin={origin}&axis={axis}&xdir={xdir}")
    with RunStore(tmp_path / "runs.db") as store:
        result = RunEngine(inst, [store]).run(plan)
        lines = list(store.committed_lines(result.run_id))
    inst.close()
    assert result.exit_status == "success", result.reason
    assert [len(s) for _, _, s in lines] == [len(line) for line in plan.lines]
    return log, plan, lines


@needs_reference
@pytest.mark.slow
def test_every_command_and_response_of_a_point_mode_scan_passes_nist(design, make_sim, servers,
                                                                     tmp_path, capsys):
    """A CMM speaking I++ DME 1.4 (NIST's version): the whole session, as on the wire."""
    log, plan, _ = scan_session(design, make_sim, servers, tmp_path, "point", "1.4")
    commands, responses = wire(log, ">"), wire(log, "<")
    assert sum(" PtMeas(" in c for c in commands) == plan.n_targets == 527
    assert not any(NEW_IN_143.search(c) for c in commands)
    code, report = nist("commands", commands, tmp_path)
    assert code == 0, report
    assert f"{len(commands)} messages, no errors" in report
    code, report = nist("responses", responses, tmp_path)
    assert code == 0, report
    assert f"{len(responses)} messages, no errors" in report
    with capsys.disabled():
        print(f"\nNIST I++ checker: {len(commands)} commands, parser: {len(responses)} "
              "responses of a 17 x 31 point-mode scan: no errors")


@needs_reference
@pytest.mark.slow
def test_a_scan_mode_session_passes_nist_where_nist_knows_the_commands(design, make_sim,
                                                                       servers, tmp_path,
                                                                       capsys):
    """ScanOnCurve and Tool.AvrRadius are I++ DME 1.4.3: checked against the spec's syntax
    here; everything else of the session goes through NIST's tools."""
    log, plan, lines = scan_session(design, make_sim, servers, tmp_path, "scan", "1.4.3")
    commands, responses = wire(log, ">"), wire(log, "<")
    new = [c for c in commands if NEW_IN_143.search(c)]
    new_tags = {c[:5] for c in new}
    known = [c for c in commands if c[:5] not in new_tags]
    code, report = nist("commands", known, tmp_path)
    assert code == 0, report
    answers = [r for r in responses if r[:5] not in new_tags]
    code, report = nist("responses", answers, tmp_path)
    assert code == 0, report
    with capsys.disabled():
        print(f"\nscan mode: NIST checker {len(known)} commands, parser {len(answers)} "
              f"responses: no errors; {len(new)} I++ 1.4.3 commands and "
              f"{len(responses) - len(answers)} responses to them checked against the spec")
    curves = [parse_command(c) for c in new if " ScanOnCurve(" in c]
    assert len(curves) == len(plan.lines)
    for cmd, line in zip(curves, plan.lines, strict=True):
        closed, fmt, data = cmd.args
        assert closed.args == (0.0,) and [str(a) if isinstance(a, str) else a.name
                                          for a in fmt.args] == ["X", "Y", "Z", "IJK", "tag"]
        nominal = np.array(data.args).reshape(-1, 7)
        np.testing.assert_allclose(nominal[:, :3], line.points, atol=1e-6)  # c - r n
        np.testing.assert_allclose(nominal[:, 3:6], line.normals, atol=1e-6)
        assert (nominal[:, 6] == 1).all()
        data_lines = [parse_response(r) for r in responses if r.startswith(f"{cmd.tag} #")]
        values = [v for d in data_lines for v in parse_numbers(d.body)]
        assert len(values) == 6 * len(line)  # one X, Y, Z, I, J, K per nominal: AtNominals(1)
    assert any("AtNominals(1)" in c for c in new)
