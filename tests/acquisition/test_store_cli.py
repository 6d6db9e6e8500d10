"""Run store, export/import round trips and the store commands, in process, on both
backends (``store_target``: a SQLite file, a PostgreSQL database) where the test is not
about the SQLite file itself."""

from __future__ import annotations

import sqlite3

import pytest

from tests.acquisition.helpers import ScriptedInstrument, cli, flat_plan
from toothscan.acquisition.resume import ResumeState
from toothscan.acquisition.store import RunStore
from toothscan.run import run_scan


@pytest.fixture
def db(store_target):
    """A store with one complete run (with a re-scanned line) and one failed run."""
    path = store_target
    with RunStore(path) as store:
        ok = run_scan(flat_plan(n_lines=5, teeth=(0, 2)), ScriptedInstrument(timeouts={3: 1}),
                      store, progress=False, retry_delay=0, operator="ann", part={"serial": "P7"})
        bad = run_scan(flat_plan(n_lines=5), ScriptedInstrument(alarm_line=2), store,
                       progress=False)
    return path, ok.run_id, bad.run_id


def test_jsonl_export_import_export_is_identical(db, other_target, tmp_path, capsys):
    path, run_id, _ = db
    first, again = tmp_path / "a.jsonl", tmp_path / "b.jsonl"
    assert cli(capsys, "export", run_id, "--db", str(path), "--format", "jsonl", "-o",
               str(first))[0] == 0
    code, out, _ = cli(capsys, "import", str(first), "--db", other_target)
    assert code == 0 and out.strip() == run_id
    assert cli(capsys, "export", run_id, "--db", other_target, "--format", "jsonl",
               "-o", str(again))[0] == 0
    assert first.read_bytes() == again.read_bytes()
    text = first.read_text()
    assert text.count('"name":"fault"') == 1 and text.count('"name":"line_start"') == 11


def test_csv_export_import_export_is_identical(db, tmp_path, capsys):
    path, run_id, _ = db
    first, again = tmp_path / "a.csv", tmp_path / "b.csv"
    cli(capsys, "export", run_id, "--db", str(path), "--format", "csv", "-o", str(first))
    code, out, _ = cli(capsys, "import", str(first), "--db", str(path), "--probe-radius", "1")
    assert code == 0
    new_id = out.strip()
    cli(capsys, "export", new_id, "--db", str(path), "--format", "csv", "-o", str(again))
    # the same file but for the run it names (the import is a new run)
    assert first.read_text().replace(run_id, new_id) == again.read_text()
    rows = first.read_text().splitlines()
    assert rows[:2] == ["# format,toothscan points CSV 1", f"# run_id,{run_id}"]
    assert "# member,gear" in rows and "# probe_radius,1.0" in rows and "# units,mm" in rows
    head = rows.index("line,index,x,y,z,nx,ny,nz,seq,tooth,flank,role")
    assert len(rows) == head + 1 + 10 * 9


def test_csv_export_reads_back_in_reconstruct(db, tmp_path, capsys):
    scan_module = pytest.importorskip("toothscan.reconstruct.scan")
    path, run_id, _ = db
    out = tmp_path / "a.csv"
    cli(capsys, "export", run_id, "--db", str(path), "--format", "csv", "-o", str(out),
        "--tooth", "2", "--flank", "convex")
    scan = scan_module.read_points_csv(out)
    assert scan.n_lines == 5 and len(scan.centres) == 45 and scan.normals is not None
    assert list(scan.line_ids) == [5, 6, 7, 8, 9]


def test_runs_and_show(db, capsys):
    path, ok, bad = db
    code, out, _ = cli(capsys, "runs", "--db", str(path))
    assert code == 0 and ok in out and bad in out and "success" in out and "fail" in out
    assert "10/10" in out and "P7" in out
    prefix = next(ok[:k] for k in range(1, len(ok)) if not bad.startswith(ok[:k]))
    code, out, _ = cli(capsys, "show", prefix, "--db", str(path))
    assert code == 0 and "lines 10/10 committed, 90 samples" in out and "timeout" in out
    code, out, _ = cli(capsys, "show", bad, "--db", str(path))
    assert "probe collision" in out


@pytest.mark.parametrize("content, message", [
    (b"hello, not sqlite" * 100, "not a usable toothscan run store"),
    (None, "not a toothscan run store"),
])
def test_foreign_or_garbage_db_is_bad_input(tmp_path, capsys, content, message):
    path = tmp_path / "x.db"
    if content is None:
        with sqlite3.connect(path) as con:
            con.execute("CREATE TABLE t (a)")
    else:
        path.write_bytes(content)
    code, _, err = cli(capsys, "runs", "--db", str(path))
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1


def test_corrupt_store_is_bad_input(tmp_path, capsys):
    path = tmp_path / "runs.db"
    with RunStore(path) as store:
        run_id = run_scan(flat_plan(n_lines=5), ScriptedInstrument(), store,
                          progress=False).run_id
    capsys.readouterr()
    with RunStore(path):
        pass  # checkpoint the WAL into the main file
    data = bytearray(path.read_bytes())
    data[4096 * 2:4096 * 6] = b"\xa5" * (4096 * 4)
    path.write_bytes(bytes(data))
    code, _, err = cli(capsys, "export", run_id, "--db", str(path), "--format", "csv", "-o",
                       str(path.with_suffix(".csv")))
    assert code == 2 and "run store" in err and len(err.strip().splitlines()) == 1


def test_missing_db_and_unknown_run(tmp_path, db, capsys):  # db: an unknown run on both
    code, _, err = cli(capsys, "runs", "--db", str(tmp_path / "none.db"))
    assert code == 2 and "no such run store" in err
    code, _, err = cli(capsys, "show", "nope", "--db", str(db[0]))
    assert code == 2 and "no run 'nope'" in err


@pytest.mark.parametrize("text, message", [
    ('{"name": "start"\n', "x.jsonl:1: not JSON"),
    ('{"name": "bogus", "doc": {}}\n', "x.jsonl:1: unknown document name"),
    ('{"name": "line_start", "doc": {"run_id": "r"}}\n', "x.jsonl:1: line_start document lacks"),
])
def test_malformed_jsonl_names_file_and_line(tmp_path, capsys, text, message):
    path = tmp_path / "x.jsonl"
    path.write_text(text)
    code, _, err = cli(capsys, "import", str(path), "--db", str(tmp_path / "r.db"))
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1


def test_jsonl_import_is_all_or_nothing(db, other_target, tmp_path, capsys):
    path, run_id, _ = db
    out = tmp_path / "a.jsonl"
    cli(capsys, "export", run_id, "--db", str(path), "--format", "jsonl", "-o", str(out))
    lines = out.read_text().splitlines()
    lines[5] = lines[5].replace('"xyz":[[', '"xyz":[["a",')
    out.write_text("\n".join(lines) + "\n")
    code, _, err = cli(capsys, "import", str(out), "--db", other_target)
    assert code == 2 and "a.jsonl:6:" in err
    with RunStore(other_target) as other:
        assert other.runs() == []
    code, _, err = cli(capsys, "import", str(out), "--db", str(path))
    assert code == 2 and "already in" in err


def _rows(*lines: tuple[int, int, str]) -> str:
    """CSV text: a header and one row per (line, index, z) with x, y distinct per row."""
    return "line,index,x,y,z\n" + "".join(f"{ln},{ix},{ln},{ix},{z}\n" for ln, ix, z in lines)


FOUR = [(0, k, "3") for k in range(4)]


# The same reader and rules as ``toothscan reconstruct`` (docs/csv-format.md).
@pytest.mark.parametrize("text, message", [
    ("line,index,x,y\n", "x.csv:1:1: missing column 'z'"),
    (_rows(*FOUR, (0, 3, "4")), "x.csv:6:2: index 3 out of order in line 0"),
    (_rows(*FOUR, (1, 0, "oops")), "x.csv:6:5: z is not a number ('oops')"),
    (_rows(*FOUR, *[(1, k, "3") for k in range(4)], (0, 9, "3")),
     "x.csv:10:1: line 0 out of order (after line 1"),
    (_rows(*FOUR[:3]), "x.csv:2:1: line 0 has 3 points, at least 4 needed"),
    ("line,index,x,y,z,nx\n", "x.csv:1:1: missing column 'ny' (nx,ny,nz go together)"),
])
def test_malformed_csv_names_file_and_line(tmp_path, capsys, text, message):
    path = tmp_path / "x.csv"
    path.write_text(text)
    code, _, err = cli(capsys, "import", str(path), "--db", str(tmp_path / "r.db"),
                       "--probe-radius", "1")
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1


def test_reprocess_rebuilds_every_tooth_and_flank(db, tmp_path, capsys):
    """A run of two teeth is reported on one page, each tooth's files in its folder;
    --tooth chooses one (and a tooth the run lacks is bad input)."""
    path, run_id, _ = db
    code, out, _ = cli(capsys, "reprocess", run_id, "--db", str(path), "-o", str(tmp_path / "o"))
    assert code == 0 and "tooth 0 convex" in out and "tooth 2 convex" in out
    for folder in ("tooth0-convex", "tooth2-convex"):
        assert (tmp_path / "o" / folder / "model.json").stat().st_size > 0
    assert (tmp_path / "o" / "report.html").stat().st_size > 0
    code, out, _ = cli(capsys, "reprocess", run_id, "--db", str(path), "-o", str(tmp_path / "t"),
                       "--tooth", "2")
    assert code == 0 and "tooth 0" not in out and (tmp_path / "t" / "model.json").exists()
    code, _, err = cli(capsys, "reprocess", run_id, "--db", str(path), "-o", str(tmp_path / "x"),
                       "--tooth", "5")
    assert code == 2 and "no committed (tooth, flank)" in err
    code, _, err = cli(capsys, "report", run_id, "--db", str(path), "-o", str(tmp_path / "r"),
                       "--tooth", "2")
    assert code == 0, err
    assert "tooth 2" in (tmp_path / "r" / "report.html").read_text()


def test_live_jsonl_of_a_resumed_run_imports_as_the_stored_run(store_target, other_target,
                                                              tmp_path, capsys):
    """The JSONL written live (scan, alarm, resume appending) holds the run the store holds."""
    plan, live = flat_plan(n_lines=4), tmp_path / "live.jsonl"
    with RunStore(store_target) as store:
        first = run_scan(plan, ScriptedInstrument(alarm_line=2), store, progress=False,
                         jsonl=live)
        state = ResumeState.from_attempts(store.run(first.run_id)["attempts"])
        again = run_scan(plan, ScriptedInstrument(), store, progress=False, jsonl=live,
                         run_id=first.run_id, resume=state)
    assert (first.exit_status, again.exit_status, again.n_lines) == ("fail", "success", 4)
    assert cli(capsys, "import", str(live), "--db", other_target)[0] == 0
    exports = []
    for k, target in enumerate((store_target, other_target)):
        out = tmp_path / f"{k}.jsonl"
        cli(capsys, "export", first.run_id, "--db", target, "--format", "jsonl", "-o", str(out))
        exports.append(out.read_text())
    assert exports[0] == exports[1] and exports[0].count('"name":"start"') == 2
