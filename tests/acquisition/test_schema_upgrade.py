"""Schema 2's runs.member and lines.role: written by a new store on each backend, and filled
from the plans when a schema-1 store (as toothscan 1 wrote it) is upgraded."""

from __future__ import annotations

import sqlite3
from dataclasses import replace

from tests.acquisition.helpers import ScriptedInstrument, cli, flat_plan
from toothscan.acquisition.store import RunStore
from toothscan.acquisition.store.schema import BASE_SCHEMA
from toothscan.acquisition.store.sqlite import APPLICATION_ID
from toothscan.run import run_scan

VALIDATION = {1, 3}


def _plan():
    plan = flat_plan(n_lines=5)
    lines = [replace(li, role="validation") if li.id in VALIDATION else li for li in plan.lines]
    return replace(plan, member="pinion", lines=lines)


def _scan(target: str) -> str:
    with RunStore(target) as store:
        return run_scan(_plan(), ScriptedInstrument(), store, progress=False).run_id


def _roles(store: RunStore, run_id: str) -> dict[int, str]:
    return {li["line_id"]: li["role"] for li in store.run(run_id)["lines"]}


def test_new_store_keeps_member_and_roles(store_target):
    run_id = _scan(store_target)
    with RunStore(store_target) as store:
        assert store.run(run_id)["member"] == "pinion"
        roles = _roles(store, run_id)
        assert {k for k, v in roles.items() if v == "validation"} == VALIDATION
        assert [li.role for li in store.stored_lines(run_id)] == [roles[k] for k in range(5)]


def _as_schema_1(v2: str, v1: str) -> None:
    """Write ``v1``: the rows of store ``v2`` in schema 1 (no member, no role, no version
    table), marked as toothscan 1 marked its stores."""
    con = sqlite3.connect(v1)
    con.executescript(BASE_SCHEMA)
    con.execute(f"PRAGMA application_id={APPLICATION_ID}")
    con.execute("PRAGMA user_version=1")
    con.execute("ATTACH DATABASE ? AS v2", (v2,))
    con.execute("INSERT INTO runs SELECT id, run_id, created, plan, design_hash, probe_radius,"
                " operator, part, status, reason FROM v2.runs")
    con.execute("INSERT INTO lines SELECT run, line_id, pos, tooth, flank, n_targets"
                " FROM v2.lines")
    for table in ("sessions", "targets", "attempts", "samples", "faults"):
        con.execute(f"INSERT INTO {table} SELECT * FROM v2.{table}")
    con.commit()
    con.close()


def test_schema_1_store_is_refused_then_upgraded_with_member_and_roles(tmp_path, capsys):
    v2, v1 = tmp_path / "v2.db", tmp_path / "v1.db"
    run_id = _scan(str(v2))
    with RunStore(v2) as store:
        before = store.run(run_id)
    _as_schema_1(str(v2), str(v1))
    code, _, err = cli(capsys, "runs", "--db", str(v1))
    assert code == 2
    assert f"{v1}: run store schema version 1 is older than this toothscan's (2)" in err
    assert "toothscan db upgrade" in err
    code, out, _ = cli(capsys, "db", "upgrade", "--db", str(v1))
    assert code == 0 and "upgraded from schema version 1 to 2" in out
    with RunStore(v1) as store:
        after = store.run(run_id)
    assert after["member"] == "pinion"
    assert _roles_of(after) == _roles_of(before)
    assert {k for k, v in _roles_of(after).items() if v == "validation"} == VALIDATION
    con = sqlite3.connect(v1)
    assert con.execute("PRAGMA user_version").fetchone()[0] == 2
    assert [r[0] for r in con.execute("SELECT version FROM toothscan_schema")] == [2]


def _roles_of(info: dict) -> dict[int, str]:
    return {li["line_id"]: li["role"] for li in info["lines"]}


def test_upgrade_of_a_run_without_plan_keeps_defaults(tmp_path, capsys):
    """A run without plan (an import) gets '' and 'measure' on upgrade; the fill skips it."""
    v2, v1 = tmp_path / "v2.db", tmp_path / "v1.db"
    _scan(str(v2))
    _as_schema_1(str(v2), str(v1))
    con = sqlite3.connect(v1)
    con.execute("UPDATE runs SET plan=NULL")
    con.commit()
    con.close()
    assert cli(capsys, "db", "upgrade", "--db", str(v1))[0] == 0
    con = sqlite3.connect(v1)
    assert con.execute("SELECT DISTINCT member FROM runs").fetchall() == [("",)]
    assert con.execute("SELECT DISTINCT role FROM lines").fetchall() == [("measure",)]
