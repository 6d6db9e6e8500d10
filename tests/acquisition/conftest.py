"""Fixtures for the acquisition tests: the example design and plans of it."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def multi_plan(design_path, tmp_path_factory) -> Path:
    """A plan of both flanks of teeth 0 and 5: 4 contact lines of 8 points each."""
    from toothscan.geometry.design import load_design
    from toothscan.geometry.planning import contact_line_plan

    path = tmp_path_factory.mktemp("plan") / "multi.json"
    contact_line_plan(load_design(design_path), "both", lines=4, points=8, teeth=(0, 5)
                      ).save(path)
    return path
