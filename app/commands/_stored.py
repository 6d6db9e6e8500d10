"""Options shared by the commands that use a run store (``--db``) and by those that rebuild a
stored run (reprocess, report)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import click

DB_HELP = "Run store: a SQLite file, or postgresql://USER@HOST:PORT/DBNAME (docs/plant.md)."


def db_option(**options: Any) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """``--db FILE|URL``: the run store (a SQLite file or a PostgreSQL URL; RunStore opens
    either)."""
    return click.option("--db", required=options.pop("required", True), metavar="FILE|URL",
                        help=options.pop("help", DB_HELP), **options)


def stored_run_options(command: Callable[..., Any] | None = None, *,
                       optional_run: bool = False) -> Any:
    """RUN, --db, -o, --design, --tooth, --flank (``optional_run``: RUN may be left out, for
    ``reprocess --all``)."""
    def decorate(command: Callable[..., Any]) -> Callable[..., Any]:
        for option in reversed([
            click.argument("run", required=not optional_run),
            db_option(),
            click.option("-o", "--output", required=True, type=click.Path(file_okay=False),
                         help="Output directory."),
            click.option("--design", "design_path", type=click.Path(dir_okay=False),
                         default=None,
                         help="Design file of the run (default: the shipped example with the "
                              "run's design hash, if any): deviations and segmentation "
                              "against nominal." + (" With --all: a design file or a "
                                                    "shipped example's name; only its runs."
                                                    if optional_run else "")),
            click.option("--tooth", type=int, default=None, help="The tooth (if several)."),
            click.option("--flank", type=click.Choice(["concave", "convex"]), default=None,
                         help="The flank (if both)."),
        ]):
            command = option(command)
        return command
    return decorate if command is None else decorate(command)
