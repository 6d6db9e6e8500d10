"""Fixtures of the reconstruction tests: synthetic flank patches with planted wear (mm)."""

from __future__ import annotations

import pytest

from toothscan.reconstruct.synthetic import Patch, SyntheticFlank

FORM = {"pressure_angle": 3e-3, "lengthwise_crowning": -4e-3}


@pytest.fixture(scope="session")
def worn() -> SyntheticFlank:
    """A flank patch with two planted wear patches, 8 and 6 µm deep."""
    return SyntheticFlank(form=FORM, patches=[Patch(0.35, -0.4, 0.45, 0.45, 0.008, edge=0.3),
                                              Patch(-0.45, 0.45, 0.35, 0.4, 0.006, edge=0.3)])


@pytest.fixture(scope="session")
def unworn() -> SyntheticFlank:
    return SyntheticFlank(form=FORM)
