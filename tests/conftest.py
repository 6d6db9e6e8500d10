"""Shared fixtures: the example designs."""

from __future__ import annotations

from pathlib import Path

import pytest

from toothscan.geometry.design import Design, load_design

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"


@pytest.fixture(scope="session")
def hypoid() -> Design:
    """The source paper's 6 x 37 hypoid set (gear Formate)."""
    return load_design(EXAMPLES / "hypoid-6x37.toml")


@pytest.fixture(scope="session")
def spiral() -> Design:
    """The 38 x 51 spiral bevel set (both members generated)."""
    return load_design(EXAMPLES / "spiral-bevel-38x51.toml")
