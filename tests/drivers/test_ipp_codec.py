"""The I++ DME wire syntax: numbers, arguments, command and response lines, errors."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from toothscan.drivers import ipp_codec as ic
from toothscan.geometry.errors import BadInput


@given(st.floats(min_value=-1e12, max_value=1e12, allow_nan=False))
def test_numbers_round_trip_within_a_nanometre_and_obey_the_digit_limit(x):
    text = ic.number(x)
    (value,) = ic.parse_items(text)
    tolerance = 5e-7 if abs(x) < 1e9 else abs(x) * 1e-9
    assert math.isclose(value, x, abs_tol=tolerance)
    assert sum(c.isdigit() for c in text.split("e")[0]) <= 16


@given(st.lists(st.one_of(
    st.floats(min_value=-1e6, max_value=1e6, allow_nan=False),
    st.text(st.characters(min_codepoint=32, max_codepoint=126, exclude_characters='"'),
            min_size=1, max_size=12),
    st.sampled_from([ic.Name("PartCsy"), ic.Name("E0042"), ic.Name("tag")])), max_size=6))
def test_calls_round_trip_through_the_parser(args):
    text = ic.call("Data", *args)
    (item,) = ic.parse_items(text)
    assert isinstance(item, ic.Call) and item.name == "Data" and len(item.args) == len(args)
    for got, sent in zip(item.args, args, strict=True):
        if isinstance(sent, float):
            assert math.isclose(got, sent, abs_tol=5e-7)
        else:
            assert got == sent and isinstance(got, ic.Name) == isinstance(sent, ic.Name)


def test_data_bodies_of_every_kind_parse():
    assert ic.parse_items('X(1.5), Y(-2), Z(3e-3), IJK(0,0,1)') == [
        ic.Call("X", (1.5,)), ic.Call("Y", (-2.0,)), ic.Call("Z", (0.003,)),
        ic.Call("IJK", (0.0, 0.0, 1.0))]
    assert ic.parse_items('"Speed", "Number"') == ["Speed", "Number"]
    assert ic.parse_items("CoordSystem(PartCsy)") == [ic.Call("CoordSystem", ("PartCsy",))]
    assert ic.parse_items("(1.0, 0, 0.)") == [ic.Call("", (1.0, 0.0, 0.0))]
    assert ic.parse_items("Tool.PtMeasPar.Speed ( 5 ) , Tool.Name(\"P\")") == [
        ic.Call("Tool.PtMeasPar.Speed", (5.0,)), ic.Call("Tool.Name", ("P",))]
    assert ic.parse_report("X(1), Y(2.5), Z(-3), IJK(0, 0, 1)", ("X", "Y", "Z", "IJK")) == [
        1.0, 2.5, -3.0, 0.0, 0.0, 1.0]
    assert ic.parse_report("X(1), Z(2), Y(3)", ("X", "Y", "Z")) is None
    assert ic.parse_numbers("1.5,2,-3e-2, 4").tolist() == [1.5, 2.0, -0.03, 4.0]
    for bad in ("1,,2", "1,2e", "1,nan", "X(1)"):
        with pytest.raises(BadInput):
            ic.parse_numbers(bad)


@pytest.mark.parametrize("line, code", [
    ("00040 GoTo(X(+1.2 E2))", 502),       # a space inside a number
    ("00070 GoTo(X(0.34.33))", 509),        # two decimal points
    ("00050 GoTo(X(+1.2E))", 509),          # an exponent without digits
    ("00060 GoTo(X(+1.2E0010))", 509),      # an exponent of four digits
    ("00010 GoTo(X(12345678901234567))", 509),  # more than 16 digits
    ("00020 GoTo(X(-.))", 509),
    ("05401 GoTo(X(0.1))2", 502),           # text after the command
    ("01403 Get(X() , Y,)", 502),           # a trailing comma
    ("00000 GoTo(X(1))", 1),                # tag 00000
    ("E0000 AbortE()", 1),                  # event tag E0000
    ("A2345 GoTo(X(3.1))", 1),
    ("012345 GoTo(X(3.1))", 2),             # no space at column 6
    ("00001 Tool.Name()", 502),             # a property is not a command
])
def test_bad_commands_get_the_spec_error_number(line, code):
    with pytest.raises(ic.IppSyntaxError) as err:
        ic.parse_command(line)
    assert err.value.code == code


def test_commands_parse_into_name_and_arguments():
    cmd = ic.parse_command("00012 ScanOnCurve(Closed(0), Format(X(),Y(),Z(),IJK(),tag), "
                           "Data(1,2,3,0,0,1,1))")
    assert (cmd.tag, cmd.name, cmd.is_event) == ("00012", "ScanOnCurve", False)
    assert cmd.args[1] == ic.Call("Format", (*ic.props("X", "Y", "Z", "IJK"), "tag"))
    assert ic.parse_command("E0553 StopDaemon(E0553)").args == ("E0553",)


@pytest.mark.parametrize("raw, code", [(b"00001 Home()\x07\r\n", 7), (b"00001 Ho\rme()\r\n", 7),
                                       (b"00001 H\xe9me()\r\n", 7)])
def test_illegal_characters_are_error_0007(raw, code):
    with pytest.raises(ic.IppSyntaxError) as err:
        ic.decode_line(raw)
    assert err.value.code == code


@pytest.mark.parametrize("line", ["00001 &", "00001 %", "E0000 ! Error(3, 0500, HealthCheck, "
                                  '"Emergency stop")', "00004 # X(99.93), Y(17.148)"])
def test_responses_split_into_tag_kind_and_body(line):
    r = ic.parse_response(line)
    assert r.line == line and r.kind == line[6]


@pytest.mark.parametrize("line", ["0001 &", "00001&", "00001 ?", "00001 #", "00001 & x",
                                  "00001 #X(1)", "HTTP/1.1 400 Bad Request"])
def test_malformed_responses_are_bad_input(line):
    with pytest.raises(BadInput):
        ic.parse_response(line)


def test_errors_follow_the_table_and_parse_back():
    body = ic.error_body(1006, 'PtMeas: no "flank"')
    assert body == 'Error(2,1006,"PtMeas: no ?flank?","Surface not found")'
    err = ic.parse_error(body)
    assert (err.severity, err.code, err.text) == (2, 1006, "Surface not found")
    bare = ic.parse_error('Error(2,0006,GoTo,"Transaction aborted")')
    assert bare.method == "GoTo" and bare.code == 6
    assert ic.ERRORS[504] == (1, "Argument out of range") and ic.ERRORS[2504][1] == "Collision"
    for bad in ["Error(3, 1008)", 'Oops(1, 2, "a", "b")', 'Error(2.5, 1, "a", "b")']:
        with pytest.raises(BadInput):
            ic.parse_error(bad)


def test_lines_to_send_are_checked():
    assert ic.encode("00001", "Home()") == b"00001 Home()\r\n"
    with pytest.raises(BadInput):
        ic.encode("00001", "ChangeTool(\"P\u00e9\")")
    with pytest.raises(BadInput):
        ic.encode("00001", "X" * ic.MAX_LINE)
    with pytest.raises(BadInput):
        ic.number(float("nan"))
    assert ic.command_tag(1) == "00001" and ic.event_tag(9999) == "E9999"
    with pytest.raises(ValueError):
        ic.command_tag(0)
