"""Fixtures of the robustness suite: a store with good runs, the CLI in process, and the
assertions every case makes (exit code, one line naming what and where, no traceback, every
good run still listed)."""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.robustness.helpers import cli, store_runs


@dataclass(frozen=True)
class Good:
    """A store holding good runs: its path and run id -> samples of each run."""

    path: Path
    runs: dict[str, int]


@pytest.fixture(scope="session")
def plan_path(design_path, tmp_path_factory) -> Path:
    """A contact-line plan of the convex gear flank: 4 lines of 6 points."""
    path = tmp_path_factory.mktemp("plan") / "plan.json"
    code, _, err = cli("plan", str(design_path), "--lines", "4", "--points", "6", "-o",
                       str(path))
    assert code == 0, err
    return path


@pytest.fixture(scope="session")
def template(plan_path, tmp_path_factory) -> Good:
    """A store with two good runs (a scan of sim:// and a CSV import), and their exports."""
    root = tmp_path_factory.mktemp("store")
    db = root / "runs.db"
    code, out, err = cli("scan", "--plan", str(plan_path), "--instrument",
                         "sim://?accel=0&seed=2", "--db", str(db), "--part", "P-1")
    assert code == 0, err
    run_id = out.split()[0]
    csv, jsonl = root / "run.csv", root / "run.jsonl"
    assert cli("export", run_id, "--db", str(db), "--format", "csv", "-o", str(csv))[0] == 0
    assert cli("export", run_id, "--db", str(db), "--format", "jsonl", "-o", str(jsonl))[0] == 0
    code, _, err = cli("import", str(csv), "--db", str(db), "--probe-radius", "1")
    assert code == 0, err
    return Good(db, store_runs(db))


@pytest.fixture
def good(template, tmp_path) -> Good:
    """A copy of the template store for one case."""
    path = tmp_path / "runs.db"
    shutil.copy(template.path, path)
    return Good(path, dict(template.runs))


@pytest.fixture
def good_target(template, store_target) -> str:
    """The template's runs in a new store of each backend (copied with sync into
    PostgreSQL)."""
    if "://" not in store_target:
        shutil.copy(template.path, store_target)
        return store_target
    from toothscan.acquisition.store import RunStore
    from toothscan.acquisition.store.copy import sync_runs

    with RunStore(template.path, create=False) as src, RunStore(store_target) as dst:
        assert len(sync_runs(src, dst).copied) == len(template.runs)
    return store_target


@pytest.fixture(scope="session")
def exports(template) -> dict[str, Path]:
    """The template's first run exported as CSV and JSONL."""
    root = template.path.parent
    return {"csv": root / "run.csv", "jsonl": root / "run.jsonl"}
