"""FaultConfig: parsing, validation, seeded per-kind streams, rates, switching, counters."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from toothscan.geometry.errors import BadInput
from toothscan.simulator.faults import KINDS, FaultConfig


def test_parse_sets_rates_and_delay():
    fc = FaultConfig.parse("corrupt=1e-3, drop=0.01,delay=0.5,delay_s=0.25", seed=3)
    assert fc.rates["corrupt"] == 1e-3
    assert fc.rates["drop"] == 0.01
    assert fc.rates["delay"] == 0.5
    assert fc.delay_s == 0.25
    assert fc.rates["alarm"] == fc.rates["stuck"] == fc.rates["disconnect"] == 0.0
    assert fc.seed == 3


@pytest.mark.parametrize("text", ["", "none", "  NONE "])
def test_parse_empty_means_no_faults(text):
    fc = FaultConfig.parse(text)
    assert all(rate == 0.0 for rate in fc.rates.values())
    assert not any(fc.draw(kind) for kind in KINDS for _ in range(10))


@pytest.mark.parametrize(
    "text, named",
    [
        ("corupt=1e-3", "corupt"),
        ("drop=abc", "abc"),
        ("drop=1.5", "drop=1.5"),
        ("alarm=-0.1", "alarm=-0.1"),
        ("stuck=nan", "stuck=nan"),
        ("corrupt", "corrupt"),
        ("delay_s=-1", "delay_s=-1"),
        ("drop=0.1,,corrupt=0.1", "''"),
    ],
)
def test_parse_rejects_bad_items_naming_them(text, named):
    with pytest.raises(BadInput) as err:
        FaultConfig.parse(text)
    message = str(err.value)
    assert named in message
    assert "\n" not in message


def test_constructor_validates():
    with pytest.raises(BadInput):
        FaultConfig({"drop": 2.0})
    with pytest.raises(BadInput):
        FaultConfig({"bogus": 0.1})
    with pytest.raises(BadInput):
        FaultConfig(seed=-1)


def test_same_seed_same_decisions_other_seed_others():
    a = FaultConfig.parse("drop=0.3", seed=5).draw_many("drop", 200)
    b = FaultConfig.parse("drop=0.3", seed=5).draw_many("drop", 200)
    c = FaultConfig.parse("drop=0.3", seed=6).draw_many("drop", 200)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_kinds_draw_from_independent_streams():
    plain = FaultConfig.parse("drop=0.3,corrupt=0.3", seed=1)
    mixed = FaultConfig.parse("drop=0.3,corrupt=0.3", seed=1)
    expected = plain.draw_many("drop", 100)
    got = []
    for _ in range(100):
        mixed.draw("corrupt")
        got.append(mixed.draw("drop"))
    assert np.array_equal(expected, got)


def test_draw_many_is_the_stream_of_draw():
    one = FaultConfig.parse("stuck=0.4", seed=2)
    many = FaultConfig.parse("stuck=0.4", seed=2)
    assert np.array_equal([one.draw("stuck") for _ in range(50)], many.draw_many("stuck", 50))


@pytest.mark.parametrize("kind", KINDS)
def test_each_fault_fires_at_its_rate(kind):
    rate, n = 0.02, 20000
    fc = FaultConfig({kind: rate}, seed=11)
    hits = int(fc.draw_many(kind, n).sum())
    sigma = math.sqrt(n * rate * (1 - rate))
    assert abs(hits - n * rate) < 5 * sigma
    assert fc.fired[kind] == hits
    assert fc.drawn[kind] == n
    assert sum(fc.fired.values()) == hits


def test_switching_off_keeps_rate_and_stream():
    ref = FaultConfig.parse("corrupt=0.5", seed=4).draw_many("corrupt", 40)
    fc = FaultConfig.parse("corrupt=0.5", seed=4)
    first = fc.draw_many("corrupt", 20)
    fc.enable("corrupt", False)
    assert not fc.active("corrupt")
    assert not fc.draw_many("corrupt", 100).any()
    assert fc.rates["corrupt"] == 0.5
    fc.enable("corrupt")
    rest = fc.draw_many("corrupt", 20)
    assert np.array_equal(np.r_[first, rest], ref)
    assert fc.drawn["corrupt"] == 40


def test_rate_one_always_fires_and_choice_in_range():
    fc = FaultConfig({"disconnect": 1.0})
    assert fc.draw_many("disconnect", 30).all()
    picks = {fc.choice("corrupt", 4) for _ in range(100)}
    assert picks == {0, 1, 2, 3}


def test_unknown_kind_in_draw_is_an_error():
    with pytest.raises(KeyError):
        FaultConfig().draw("meteor")


@settings(max_examples=50, deadline=None)
@given(st.dictionaries(st.sampled_from(KINDS), st.floats(0.0, 1.0), min_size=1),
       st.floats(0.0, 10.0))
def test_to_string_round_trips(rates, delay_s):
    fc = FaultConfig(rates, delay_s=delay_s)
    back = FaultConfig.parse(fc.to_string())
    for kind in KINDS:
        assert back.rates[kind] == pytest.approx(fc.rates[kind], rel=1e-5, abs=0)
    if fc.rates["delay"] > 0:
        assert back.delay_s == pytest.approx(delay_s, rel=1e-5)
