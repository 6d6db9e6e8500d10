"""The ``toothscan`` command line: one click group; subcommands live in ``acquisition/commands``.

Exit codes: 0 success, 1 run failed, 2 bad input (one line on stderr, no traceback).
"""

from __future__ import annotations

import importlib
import sys

import click

from toothscan.geometry.errors import BadInput

# (module under toothscan.commands, command name): each module owns its subcommand(s).
COMMANDS: list[tuple[str, str]] = [
    ("plan", "plan"),
    ("design", "design"),
    ("scan", "scan"),
    ("scan", "resume"),
    ("runs", "runs"),
    ("runs", "show"),
    ("transfer", "export"),
    ("transfer", "import"),
    ("reprocess", "reprocess"),
    ("simulate", "simulate"),
    ("instrument", "instrument"),
    ("reconstruct", "reconstruct"),
    ("demo", "demo"),
    ("report", "report"),
]


class ToothscanGroup(click.Group):
    """Loads subcommands lazily so ``toothscan --help`` stays fast."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(name for _, name in COMMANDS)

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        for module, name in COMMANDS:
            if name == cmd_name:
                mod = importlib.import_module(f"toothscan.commands.{module}")
                return next(obj for obj in vars(mod).values()
                            if isinstance(obj, click.Command) and obj.name == name)
        return None


@click.group(cls=ToothscanGroup)
@click.version_option(package_name="toothscan")
def cli() -> None:
    """toothscan: scan hypoid and spiral bevel gear flanks and build their digital real surface."""


def main(argv: list[str] | None = None) -> None:
    """Console entry point: maps BadInput to a one-line message and exit code 2."""
    try:
        cli.main(args=argv, prog_name="toothscan", standalone_mode=False)
    except BadInput as exc:
        click.echo(f"toothscan: error: {exc}", err=True)
        sys.exit(2)
    except click.exceptions.Abort:
        click.echo("toothscan: aborted", err=True)
        sys.exit(130)
    except click.ClickException as exc:
        exc.show()
        sys.exit(2 if exc.exit_code in (1, 2) else exc.exit_code)
    except click.exceptions.Exit as exc:
        sys.exit(exc.exit_code)


if __name__ == "__main__":
    main()
