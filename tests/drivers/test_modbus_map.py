"""Register-map encodings: round trips, word order, and fuzzed decoders that never crash."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from toothscan.drivers import modbus_map as mm
from toothscan.geometry.errors import BadInput


def test_int32_is_high_word_first():
    assert mm.i32_to_regs([1_500_000, -1]) == [0x0016, 0xE360, 0xFFFF, 0xFFFF]
    assert mm.regs_to_i32([0x0016, 0xE360, 0xFFFF, 0xFFFF]).tolist() == [1_500_000, -1]
    assert mm.u32_to_regs(0x12345678) == [0x1234, 0x5678]
    with pytest.raises(BadInput):
        mm.i32_to_regs([2**31])


def test_records_targets_and_strings_round_trip():
    rec = mm.record_regs(2**32 - 1, 7, np.array([1.0, -2.5, 150.000001]))
    seq, idx, xyz = mm.regs_to_records(rec)
    assert (seq.tolist(), idx.tolist()) == ([2**32 - 1], [7])
    np.testing.assert_allclose(xyz, [[1.0, -2.5, 150.000001]], atol=5e-7)
    c, n = mm.regs_to_targets(mm.target_regs(np.array([[1.0, 2.0, 3.0]]),
                                             np.array([[0.0, 0.6, 0.8]])))
    np.testing.assert_allclose(np.r_[c[0], n[0]], [1, 2, 3, 0, 0.6, 0.8], atol=1e-9)
    assert mm.regs_to_str(mm.str_to_regs("abc", 4)) == "abc"
    assert len(mm.str_to_regs("x" * 40, 4)) == 4
    assert mm.slot_address(4096 + 3) == 1000 + 27


@settings(max_examples=300, deadline=None)
@given(st.lists(st.integers(0, 0xFFFF), max_size=300))
def test_decoders_take_any_registers_without_crashing(regs):
    for decode in (mm.regs_to_records, mm.regs_to_targets, mm.regs_to_i32, mm.regs_to_str):
        try:
            decode(regs)
        except (BadInput, ValueError):
            pass
