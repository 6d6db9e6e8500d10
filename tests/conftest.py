"""Shared fixtures: the example designs."""

from __future__ import annotations

import os
from collections.abc import Iterator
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


@pytest.fixture(scope="session")
def design_path() -> Path:
    """The example design, the default design of sim://."""
    return EXAMPLES / "hypoid-6x37.toml"


@pytest.fixture(scope="session")
def sim_plan(design_path, tmp_path_factory) -> Path:
    """A contact-line plan of the convex gear flank: 6 lines of 12 points."""
    from toothscan.geometry.planning import contact_line_plan

    path = tmp_path_factory.mktemp("plan") / "plan.json"
    contact_line_plan(load_design(design_path), "convex", lines=6, points=12).save(path)
    return path


# ---- run stores: SQLite and a throwaway PostgreSQL server --------------------------------

@pytest.fixture(scope="session")
def pg_cluster():
    """A PostgreSQL server for the session (tests/pgcluster.py); skipped, with the reason,
    only where no server can be started (no binaries, no psycopg), and failed instead with
    TOOTHSCAN_REQUIRE_PG=1 (``make test``, so CI never skips them silently)."""
    from tests import pgcluster

    reason = pgcluster.why_not()
    if reason is not None:
        if os.environ.get("TOOTHSCAN_REQUIRE_PG") == "1":
            pytest.fail(f"TOOTHSCAN_REQUIRE_PG=1 but {reason}")
        pytest.skip(reason)
    cluster = pgcluster.start_cluster()
    yield cluster
    cluster.stop()


@pytest.fixture
def pg_url(pg_cluster) -> Iterator[str]:
    """The URL of a new empty database on the session's server (dropped afterwards)."""
    name = pg_cluster.create_database()
    yield pg_cluster.url(name)
    pg_cluster.drop_database(name)


@pytest.fixture(params=["sqlite", "postgresql"])
def store_target(request, tmp_path) -> str:
    """A new run store of each backend: a SQLite file path, or a PostgreSQL URL."""
    if request.param == "sqlite":
        return str(tmp_path / "runs.db")
    return request.getfixturevalue("pg_url")


@pytest.fixture
def other_target(request, tmp_path, store_target) -> Iterator[str]:
    """A second new store of ``store_target``'s backend (for copies between two stores)."""
    if "://" not in store_target:
        yield str(tmp_path / "other.db")
        return
    cluster = request.getfixturevalue("pg_cluster")
    name = cluster.create_database()
    yield cluster.url(name)
    cluster.drop_database(name)
