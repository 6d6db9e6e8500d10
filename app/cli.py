"""The ``toothscan`` command line: one click group; subcommands live in ``commands/``.

Exit codes: 0 success, 1 run failed, 2 bad input (one line on stderr, no traceback), 3
measured and out of tolerance.
"""

from __future__ import annotations

import importlib
import os
import sys
import warnings

import click

from toothscan.geometry.errors import BadInput

# (module under toothscan.commands, command name, one-line help): each module owns its
# subcommand(s); the help is here so that ``toothscan --help`` imports none of them (a test
# checks it against each command's own help).
COMMANDS: list[tuple[str, str, str]] = [
    ("plan", "plan", "Plan a scan of a design's flank along contact lines or on a grid."),
    ("design", "design", "Design files: derive machine settings, check a design."),
    ("scan", "scan", "Scan a plan on an instrument into a run store."),
    ("scan", "resume", "Continue an interrupted, aborted or failed run."),
    ("runs", "runs", "List the runs of a store."),
    ("runs", "show", "Show one run: summary, sessions, lines and faults."),
    ("transfer", "export", "Export a run as CSV, JSONL or QIF 3.0 results."),
    ("transfer", "import", "Import a run from JSONL, CSV or QIF."),
    ("reprocess", "reprocess", "Rebuild a stored run offline: model, files and report."),
    ("simulate", "simulate", "Serve a simulated instrument until stopped."),
    ("instrument", "instrument", "Identify an instrument, show its status, or home it."),
    ("reconstruct", "reconstruct", "Reconstruct a scan given as a points CSV."),
    ("demo", "demo", "The whole job on the embedded defaults, end to end."),
    ("report", "report", "Rebuild a stored run offline and write its report (and verdict)."),
    ("correct", "correct", "Corrective machine settings from a run's form deviation."),
    ("db", "db", "The run store's schema: create it, upgrade it, show its version."),
    ("sync", "sync", "Copy a machine's runs into another store (the plant's)."),
    ("compare", "compare", "Difference of two runs of one design, or of a run and a master."),
    ("config", "config", "Show the effective settings (toothscan.toml) and where each came from."),
]


class ToothscanGroup(click.Group):
    """Loads subcommands lazily so that ``toothscan --help`` stays fast."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(name for _, name, _ in COMMANDS)

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        for module, name, _ in COMMANDS:
            if name == cmd_name:
                mod = importlib.import_module(f"toothscan.commands.{module}")
                return next(obj for obj in vars(mod).values()
                            if isinstance(obj, click.Command) and obj.name == name)
        return None

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        rows = sorted((name, text) for _, name, text in COMMANDS)
        with formatter.section("Commands"):
            formatter.write_dl(rows)


@click.group(cls=ToothscanGroup)
@click.version_option(package_name="toothscan")
@click.option("--config", "config_path", type=click.Path(dir_okay=False), default=None,
              help="Settings file (default: ./toothscan.toml over the user config "
                   "directory's); command-line options win.")
@click.pass_context
def cli(ctx: click.Context, config_path: str | None) -> None:
    """toothscan: scan hypoid and spiral bevel gear flanks and build their digital real surface."""
    from toothscan.config import load_settings

    settings = load_settings(config_path)
    ctx.obj = settings
    ctx.default_map = settings.default_map([name for _, name, _ in COMMANDS])


def run(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit code. BadInput (and an OSError no command
    caught) is one line on stderr and exit code 2, an abort 130; a command's own
    ``SystemExit`` gives its code."""
    try:
        with warnings.catch_warnings():
            # numpy's floating-point warnings are not messages for the user: every command
            # checks its inputs and results and says in one line what is wrong
            warnings.simplefilter("ignore", RuntimeWarning)
            cli.main(args=argv, prog_name="toothscan", standalone_mode=False)
    except BadInput as exc:
        click.echo(f"toothscan: error: {exc}", err=True)
        return 2
    except (click.exceptions.Abort, KeyboardInterrupt):
        click.echo("toothscan: aborted", err=True)
        return 130
    except OSError as exc:  # a file the commands did not check (each names its own first)
        where = f"{exc.filename}: " if exc.filename else ""
        click.echo(f"toothscan: error: {where}{exc.strerror or exc}", err=True)
        return 2
    except click.UsageError as exc:  # one line, like every other bad input
        command = exc.ctx.command_path if exc.ctx is not None else "toothscan"
        click.echo(f"toothscan: error: {exc.format_message()} (see {command} --help)", err=True)
        return 2
    except click.ClickException as exc:
        click.echo(f"toothscan: error: {exc.format_message()}", err=True)
        return 2 if exc.exit_code in (1, 2) else exc.exit_code
    except click.exceptions.Exit as exc:
        return exc.exit_code
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    return 0


def main(argv: list[str] | None = None) -> None:
    """The command line in this process: raises SystemExit with the exit code."""
    sys.exit(run(argv))


def entry() -> None:
    """The ``toothscan`` console script: runs the command line, flushes, and leaves without
    tearing the interpreter down (numpy's and scipy's module teardown costs about
    0.1 s of a 1 s command). Every command has closed its files, stores and servers by the
    time it returns, and nothing toothscan uses relies on atexit handlers."""
    code = run()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


if __name__ == "__main__":
    entry()
