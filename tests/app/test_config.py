"""toothscan.toml: defaults from the user config directory and the working directory (or
--config), command-line options winning, and ``toothscan config`` naming each source."""

from __future__ import annotations

import json

import pytest

from tests.acquisition.helpers import ScriptedInstrument, flat_plan
from toothscan.acquisition.store import RunStore
from toothscan.cli import run
from toothscan.run import run_scan


@pytest.fixture
def home(tmp_path, monkeypatch):
    """An empty working directory and user config directory, each with a store of one run."""
    work, xdg = tmp_path / "work", tmp_path / "xdg"
    (xdg / "toothscan").mkdir(parents=True)
    work.mkdir()
    monkeypatch.chdir(work)
    monkeypatch.setenv("XDG_CONFIG_HOME", str(xdg))
    ids = {}
    for name in ("user.db", "work.db", "given.db"):
        with RunStore(tmp_path / name) as store:
            ids[name] = run_scan(flat_plan(n_lines=3), ScriptedInstrument(), store,
                                 progress=False).run_id
    return tmp_path, ids


def _out(capsys, *args: str) -> tuple[int, str, str]:
    code = run(list(args))
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_working_directory_over_user_config_and_options_over_both(home, capsys):
    root, ids = home
    user = root / "xdg" / "toothscan" / "toothscan.toml"
    user.write_text('db = "../../user.db"\noperator = "ann"\n')
    code, out, _ = _out(capsys, "runs")
    assert code == 0 and ids["user.db"] in out  # relative to the file's directory
    (root / "work" / "toothscan.toml").write_text(f'db = "{root / "work.db"}"\n')
    code, out, _ = _out(capsys, "runs")
    assert ids["work.db"] in out and ids["user.db"] not in out
    code, out, _ = _out(capsys, "runs", "--db", str(root / "given.db"))
    assert ids["given.db"] in out and ids["work.db"] not in out
    code, out, _ = _out(capsys, "config")
    assert code == 0
    assert out.splitlines()[:4] == [
        f"db = {root / 'work.db'}  ({root / 'work' / 'toothscan.toml'})",
        "instrument: not set",
        f"operator = ann  ({user})",
        "tolerance: not set"]


def test_config_option_reads_that_file_only(home, capsys, tmp_path):
    root, ids = home
    (root / "work" / "toothscan.toml").write_text(f'db = "{root / "work.db"}"\n')
    given = tmp_path / "site.toml"
    given.write_text(f'db = "{root / "given.db"}"\n')
    code, out, _ = _out(capsys, "--config", str(given), "runs")
    assert code == 0 and ids["given.db"] in out and ids["work.db"] not in out


def test_scan_takes_instrument_and_operator_from_the_file(home, capsys, tmp_path):
    root, _ = home
    plan = tmp_path / "plan.json"
    flat_plan(n_lines=3).save(plan)
    (root / "work" / "toothscan.toml").write_text(
        f'db = "{root / "work.db"}"\ninstrument = "sim://?accel=0"\noperator = "bea"\n')
    code, out, err = _out(capsys, "scan", "--plan", str(plan), "--quiet")
    assert code in (0, 1), err  # a flat plan is no flank of the simulated gear
    run_id = out.splitlines()[0]
    code, out, _ = _out(capsys, "show", run_id, "--json")
    info = json.loads(out)
    assert info["operator"] == "bea"
    assert info["sessions"][0]["instrument"]["model"] == "toothscan-sim"


@pytest.mark.parametrize("text, message", [
    ('colour = "red"\n', "unknown setting 'colour' (known: db, instrument, operator, "
                         "tolerance)"),
    ("db = 3\n", "db = 3: expected a non-empty string"),
    ("db = \n", "not valid TOML"),
])
def test_a_bad_file_is_one_line_and_exit_2(home, capsys, text, message):
    root, _ = home
    path = root / "work" / "toothscan.toml"
    path.write_text(text)
    code, out, err = _out(capsys, "runs")
    assert code == 2 and out == ""
    assert err.startswith(f"toothscan: error: {path.name}: ") or str(path) in err
    assert message in err and err.count("\n") == 1
