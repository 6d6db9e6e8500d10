"""The command-line shell: its command table, and what starting a command imports."""

from __future__ import annotations

import importlib
import json
import pkgutil
import subprocess
import sys

import click

import toothscan.commands
from toothscan.cli import COMMANDS, ToothscanGroup, cli

HEAVY = ("numpy", "scipy", "matplotlib", "trimesh", "pymodbus", "serial", "rich")


def test_the_command_table_lists_every_command_and_only_those():
    found = {}
    for info in pkgutil.iter_modules(toothscan.commands.__path__):
        module = importlib.import_module(f"toothscan.commands.{info.name}")
        own = [obj for obj in vars(module).values() if isinstance(obj, click.Command)
               and getattr(obj.callback, "__module__", "") == module.__name__]
        subcommands = {id(c) for g in own if isinstance(g, click.Group)
                       for c in g.commands.values()}
        found.update({obj.name: info.name for obj in own if id(obj) not in subcommands})
    listed = {name: module for module, name, _ in COMMANDS}
    assert listed == found
    ctx = click.Context(cli)
    for _, name, _ in COMMANDS:
        assert ToothscanGroup.get_command(cli, ctx, name).name == name


def _imported_after(*args: str) -> set[str]:
    """Top-level modules a fresh interpreter has imported after ``toothscan ARGS``."""
    code = ("import sys, json; from toothscan.cli import run; run(sys.argv[1:]); "
            "print(json.dumps(sorted({m.split('.')[0] for m in sys.modules})))")
    out = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True,
                         check=True)
    return set(json.loads(out.stdout.strip().splitlines()[-1]))


def test_help_imports_no_command_and_no_heavy_library():
    loaded = _imported_after("--help")
    assert not loaded & set(HEAVY), loaded & set(HEAVY)


def test_listing_runs_does_not_load_numpy(tmp_path):
    from toothscan.acquisition.store import RunStore

    RunStore(tmp_path / "runs.db").close()
    loaded = _imported_after("runs", "--db", str(tmp_path / "runs.db"))
    assert "numpy" not in loaded and "scipy" not in loaded
