"""The I++ DME client against scripted peers: NIST's recorded server sessions, byte-level
fault scripts (malformed, over-long and unknown-tag lines, stalls, dropped links) and a
scripted CMM for the driver's error handling."""

from __future__ import annotations

import numpy as np
import pytest

from tests.drivers.ipp_peer import (
    CLOSE,
    LOGS,
    ScriptedCmm,
    ScriptedLink,
    needs_reference,
    parsed_data,
    recorded_session,
)
from toothscan.drivers.instrument import (
    CommandRejected,
    ConnectionLost,
    InstrumentAlarm,
    InstrumentTimeout,
    ProtocolError,
)
from toothscan.drivers.ipp_codec import command_tag
from toothscan.drivers.ipp_session import IppSession
from toothscan.drivers.urls import open_instrument
from toothscan.geometry.errors import BadInput

SERVER_LOGS = sorted(LOGS.glob("*Server.log")) if LOGS.is_dir() else []


def replay(groups: list[tuple[str, list[str]]]):
    """A peer answering each command with the next recorded group, tags renamed to the
    client's; groups the client cannot send (bad tags) are answered after the one before."""
    queue = list(groups)
    names: dict[str, str] = {}

    def rename(line: str) -> str:
        return names.get(line[:5], line[:5]) + line[5:]

    def respond(tag: str, text: str) -> list[str]:
        recorded, lines = queue.pop(0)
        assert recorded[6:] == text
        names[recorded[:5]] = tag
        out = [rename(line) for line in lines]
        while queue and not sendable(queue[0][0]):
            out += [rename(line) for line in queue.pop(0)[1]]
        return out

    return respond, queue


def sendable(command: str) -> bool:
    tag = command[:5]
    return (len(command) > 6 and command[5] == " " and tag != "00000" and tag != "E0000"
            and (tag.isdigit() or (tag[0] == "E" and tag[1:].isdigit())))


@needs_reference
@pytest.mark.parametrize("log", SERVER_LOGS, ids=[p.name for p in SERVER_LOGS])
def test_the_client_parses_every_response_of_nists_recorded_sessions(log):
    groups = recorded_session(log)
    respond, left = replay([g for k, g in enumerate(groups) if k or sendable(g[0])])
    link = ScriptedLink(respond)
    session = IppSession(link, "ipp://nist", timeout=1.0)
    session.open()
    sent = []
    for command, _ in groups:
        if sendable(command):
            sent.append(session.start(command[6:], event=command.startswith("E")))
    for tr in sent:
        session.wait(tr, 1.0)
    assert session.failure is None and not left
    recorded = sum(len(lines) for _, lines in groups)
    routed = sum(tr.acked + tr.done + len(tr.data) + len(tr.errors) for tr in sent)
    assert routed + session.late_events + len(session.unsolicited) == recorded
    for tr in sent:
        assert tr.acked and tr.done
        for body in tr.data:
            assert parsed_data(body)  # every data body has the argument syntax
    assert all(e.text for tr in sent for e in tr.errors)


def session_with(respond, **kw) -> IppSession:
    s = IppSession(ScriptedLink(respond), "ipp://scripted", timeout=kw.pop("timeout", 0.3),
                   **kw)
    s.open()
    return s


def test_tags_wrap_from_99999_to_00001_and_skip_tags_in_flight():
    held = []

    def respond(tag, text):
        if text == "Home()":
            held.append(tag)
            return [f"{tag} &"]  # acknowledged, never completed: stays in flight
        return [f"{tag} &", f"{tag} %"]

    s = session_with(respond, first_tag=99998)
    home = s.start("Home()")
    tags = [s.call("IsHomed()").tag for _ in range(3)]
    assert home.tag == "99998" and tags == ["99999", "00001", "00002"]
    s2 = session_with(respond, first_tag=99999)
    s2.start("Home()")
    for _ in range(99998):  # every other tag once: the next one would be 99999, in flight
        next(s2._tags)
    assert s2.call("IsHomed()").tag == "00001"
    assert [s.start("GetErrStatusE()", event=True).tag for _ in range(2)] == ["E0001",
                                                                              "E0002"]


@pytest.mark.parametrize("reply, kind, words", [
    (["TAG &", "TAG $ X(1)", "TAG %"], ProtocolError, "malformed"),
    (["TAG &", b"TAG # X(1)\x07\r\n"], ProtocolError, "malformed"),
    (["TAG &", "TAG # " + "9" * 70000], ProtocolError, "limit 65536"),
    (["TAG &", "12345 # X(1)", "TAG %"], ProtocolError, "not in flight"),
    (["TAG &", "TAG &"], ProtocolError, "acknowledged twice"),
    (["TAG # X(1)", "TAG %"], ProtocolError, "data before acknowledge"),
    (["TAG &"], InstrumentTimeout, "not complete within"),
    ([], InstrumentTimeout, "not acknowledged"),
    (["TAG &", CLOSE], ConnectionLost, "closed by the server"),
    (["TAG &", "TAG ! Error(3, 1008)", "TAG %"], ProtocolError, "malformed error"),
])
def test_broken_replies_end_the_session_naming_the_command_and_the_reply(reply, kind, words):
    def respond(tag, text):
        if text.startswith("Get("):
            return [r.replace("TAG", tag) if isinstance(r, str) else
                    r.replace(b"TAG", tag.encode()) if isinstance(r, bytes) else r
                    for r in reply]
        return [f"{tag} &", f"{tag} %"]

    s = session_with(respond)
    s.call("StartSession()")
    with pytest.raises(kind) as err:
        s.call("Get(X(), Y(), Z())")
    assert words in str(err.value) and "Get" in str(err.value)
    assert not s.alive
    with pytest.raises(kind):  # the session stays failed: the driver reconnects
        s.call("IsHomed()")


def test_unsolicited_errors_and_late_event_data_are_kept_apart():
    def respond(tag, text):
        if text == "OnMoveReportE(Time(1), X())":
            return [f"{tag} &", f"{tag} %", f"{tag} # X(1)"]  # data after the completion
        return [f"{tag} &", 'E0000 ! Error(3, 500, HealthCheck, "Emergency stop")', f"{tag} %"]

    s = session_with(respond)
    daemon = s.call("OnMoveReportE(Time(1), X())", event=True)
    s.call("IsHomed()")
    assert daemon.done and s.late_events == 1 and s.alive
    assert [(e.code, e.method) for e in s.unsolicited] == [(500, "HealthCheck")]


def driver(cmm: ScriptedCmm, query: str = "", on_open: tuple = ()) -> tuple:
    link = ScriptedLink(cmm, on_open)
    inst = open_instrument(f"ipp://cmm.example:1294?timeout=0.3&motion_timeout=0.5"
                           f"&clearance=0{query}", link_factory=lambda: link)
    return inst, link


def targets(m: int = 8) -> tuple[np.ndarray, np.ndarray]:
    normals = np.tile([0.0, 0.0, 1.0], (m, 1))
    return np.c_[np.linspace(0, 7, m), np.zeros(m), np.full(m, 1.0)], normals


def test_a_server_error_on_one_point_keeps_the_points_before_and_clears_the_error():
    cmm = ScriptedCmm()
    calls = {"n": 0}

    def ptmeas(tag, text):
        calls["n"] += 1
        if calls["n"] == 4:
            return [f"{tag} &", f'{tag} ! Error(2, 1006, "PtMeas", "Surface not found")',
                    f"{tag} %"]
        if calls["n"] > 4:  # the rest of the window: aborted by the server
            return [f"{tag} &", f'{tag} ! Error(2, 0006, "PtMeas", "Transaction aborted")',
                    f"{tag} %"]
        return [f"{tag} &", f"{tag} # {cmm.point(text)}", f"{tag} %"]

    cmm.override["PtMeas"] = ptmeas
    inst, link = driver(cmm)
    events = []
    inst.fault_listener = events.append
    inst.connect()
    centres, normals = targets()
    got = []
    with pytest.raises(CommandRejected) as err:
        for batch in inst.scan_line(7, centres, normals):
            got.append(batch)
    assert err.value.code == 1006 and "Surface not found" in str(err.value)
    index = np.concatenate([b.index for b in got])
    assert index.tolist() == [0, 1, 2]
    np.testing.assert_allclose(np.concatenate([b.xyz for b in got]), centres[:3], atol=1e-6)
    assert [(e.kind, e.extra["code"]) for e in events] == [("server-error", 1006)]
    assert "target 3 of line 7" in events[0].detail
    ptmeas_sent = [line for line in link.sent if " PtMeas(" in line]
    assert len(ptmeas_sent) == 4 + 3  # the failing point and a full window in flight
    assert "ClearAllErrors()" in link.sent[-1]
    assert inst.status().state == "idle"  # usable again


@pytest.mark.parametrize("report", ["centre", "surface"])
def test_centres_are_the_report_or_the_surface_point_plus_er_along_ijk(report):
    cmm = ScriptedCmm(report=report, radius=0.75)
    inst, link = driver(cmm, f"&report={report}")
    inst.connect()
    centres, normals = targets()
    normals[:, :] = [0.6, 0.0, 0.8]
    batches = list(inst.scan_line(1, centres, normals))
    np.testing.assert_allclose(np.concatenate([b.xyz for b in batches]), centres, atol=2e-6)
    report_cmd = next(line for line in link.sent if "OnPtMeasReport" in line)
    assert report_cmd.endswith("IJK(), ER())" if report == "surface" else "IJK())")
    surface_sent = next(line for line in link.sent if "PtMeas(" in line)
    assert "X(-0.450000), Y(0.000000), Z(0.400000)" in surface_sent  # c - r n, not c


def test_a_report_convention_that_does_not_fit_is_refused():
    cmm = ScriptedCmm(report="surface")  # reports surface points: the centres are 1 mm off
    inst, _ = driver(cmm, "&report=centre")
    inst.connect()
    with pytest.raises(ProtocolError, match="report=centre"):
        list(inst.scan_line(1, *targets()))


@pytest.mark.parametrize("script, kind, words", [
    ({"StartSession": ["TAG &", 'TAG ! Error(3, 0008, "StartSession", "Protocol error")',
                       "TAG %"]}, CommandRejected, "Protocol error"),
    ({"StartSession": ["HTTP/1.0 400 Bad request"]}, ProtocolError, "malformed"),
    ({"PtMeas": ["TAG &", 'E0000 ! Error(3, 0500, "HealthCheck", "Emergency stop")',
                 "TAG %"]}, InstrumentAlarm, "Emergency stop"),
    ({"PtMeas": ["TAG &", 'TAG ! Error(3, 2504, "PtMeas", "Collision")', "TAG %"]},
     InstrumentAlarm, "Collision"),
    ({"PtMeas": ["TAG &", "TAG # X(1), Y(2)", "TAG %"]}, ProtocolError, "expected data"),
])
def test_server_answers_become_typed_errors(script, kind, words):
    cmm = ScriptedCmm()
    cmm.override.update(script)
    inst, link = driver(cmm)
    with pytest.raises(kind, match=words):
        inst.connect()
        list(inst.scan_line(1, *targets(2)))
    assert link.opened == 1  # a refused session is not retried


def test_a_busy_server_is_retried_then_reported():
    cmm = ScriptedCmm()
    busy = ('E0000 ! Error(3, 0008, "Connect: the server is controlled by another client", '
            '"Protocol error")', CLOSE)
    inst, link = driver(cmm, "&retries=2", on_open=busy)
    with pytest.raises(ConnectionLost, match="another client"):
        inst.connect()
    assert link.opened == 3


def test_servers_before_143_need_the_radius_and_cannot_scan_curves():
    cmm = ScriptedCmm(version="1.4")
    inst, link = driver(cmm)
    with pytest.raises(BadInput, match="radius=R"):
        inst.connect()
    assert "GetProp(Tool.AvrRadius())" not in " ".join(link.sent)
    inst, _ = driver(cmm, "&radius=1")
    inst.connect()
    assert inst.identify().probe_radius == 1.0
    inst, _ = driver(cmm, "&radius=1&mode=scan")
    with pytest.raises(BadInput, match="ScanOnCurve"):
        inst.connect()
    old = ScriptedCmm()
    old.override["GetDMEVersion"] = ["TAG &", 'TAG ! Error(3, 0501, "x", "Unsupported command")',
                                     "TAG %"]
    inst, link = driver(old, "&radius=1")
    inst.connect()
    assert inst.version == "1.3" and link.sent[1:3] == ["00002 GetDMEVersion()",
                                                         "00003 ClearAllErrors()"]


def test_the_radius_and_the_tool_are_checked():
    inst, _ = driver(ScriptedCmm(radius=0.5), "&radius=1")
    with pytest.raises(BadInput, match="radius 0.5 mm"):
        inst.connect()
    cmm = ScriptedCmm()
    cmm.override["FindTool"] = ["TAG &", 'TAG ! Error(3, 1502, "FindTool", "Tool not found")',
                                "TAG %"]
    inst, _ = driver(cmm, "&tool=Ruby3")
    with pytest.raises(BadInput, match="'Ruby3' not found.*NoTool, Probe1"):
        inst.connect()
    notool = ScriptedCmm()
    notool.override["GetProp"] = ["TAG &", 'TAG # Tool.Name("NoTool")', "TAG %"]
    inst, _ = driver(notool)
    with pytest.raises(BadInput, match="give tool=NAME"):
        inst.connect()
    inst, _ = driver(ScriptedCmm())
    inst.connect()
    with pytest.raises(BadInput, match="choose the tool"):
        inst.set_probe(2.0)


def test_scan_mode_needs_one_point_per_nominal():
    cmm = ScriptedCmm()

    def scan(tag, text):
        return [f"{tag} &", f"{tag} # 0,0,1,0,0,1, 3.5,0,1,0,0,1", f"{tag} %"]

    cmm.override["ScanOnCurve"] = scan
    inst, link = driver(cmm, "&mode=scan")
    inst.connect()
    with pytest.raises(ProtocolError, match="2 points for 3 nominals"):
        list(inst.scan_line(1, *targets(3)))
    assert "ScanOnCurveDensity(Dis(1), Angle(10), AtNominals(1))" in " ".join(link.sent)
    curve = next(line for line in link.sent if "ScanOnCurve(" in line)
    assert curve.endswith("Data(0.000000,0.000000,0.000000,0.000000,0.000000,1.000000,1,"
                          "3.500000,0.000000,0.000000,0.000000,0.000000,1.000000,1,"
                          "7.000000,0.000000,0.000000,0.000000,0.000000,1.000000,1))")


def test_command_tags_on_the_wire_are_never_00000():
    link = ScriptedLink(ScriptedCmm())
    session = IppSession(link, "ipp://t", first_tag=99990)
    session.open()
    for _ in range(20):
        session.call("IsHomed()")
    tags = [line[:5] for line in link.sent]
    assert "00000" not in tags and tags[9:11] == ["99999", command_tag(1)]


def test_a_server_defined_error_is_explained_with_get_error_info():
    cmm = ScriptedCmm()
    cmm.override["PtMeas"] = ["TAG &", 'TAG ! Error(3, 8123, "Probe", "Vendor error")', "TAG %"]
    cmm.override["GetErrorInfo"] = ["TAG &", 'TAG # "Probe head too warm"', "TAG %"]
    inst, link = driver(cmm)
    inst.connect()
    with pytest.raises(CommandRejected, match=r"error 8123: Vendor error \(Probe head too warm"):
        list(inst.scan_line(1, *targets(1)))
    assert [line[6:] for line in link.sent[-2:]] == ["ClearAllErrors()", "GetErrorInfo(8123)"]


def test_the_ipp_driver_loads_only_for_ipp_urls():
    import subprocess
    import sys

    code = ("import sys; from toothscan.drivers.urls import open_instrument, schemes; "
            "assert 'ipp' in schemes(); open_instrument('modbus+tcp://127.0.0.1:1'); "
            "assert 'toothscan.drivers.ipp_driver' not in sys.modules; "
            "open_instrument('ipp://127.0.0.1'); "
            "assert 'toothscan.drivers.ipp_driver' in sys.modules")
    assert subprocess.run([sys.executable, "-c", code], timeout=60).returncode == 0
