"""Options shared by the commands that use a run store (``--db``) and by those that rebuild a
stored run (reprocess, report)."""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any, NamedTuple

import click

if TYPE_CHECKING:
    from toothscan.rebuild import Rebuilt
    from toothscan.report import ReportFiles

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


class StoredReport(NamedTuple):
    """What :func:`rebuild_and_report` did: the rebuilt flanks and the report's files."""

    builts: list[Rebuilt]
    files: ReportFiles


def rebuild_and_report(run: str, db: str, output: str, design_path: str | None,
                       tooth: int | None, flank: str | None,
                       report: tuple[str | None, str | None, float | None]) -> StoredReport:
    """Rebuild every chosen (tooth, flank) of a stored run and write its report into
    ``output`` (``report``: the --tolerance, --grid and --scale values); the checks come
    before the work."""
    from toothscan.acquisition.store import RunStore
    from toothscan.commands._verdict import needs_nominal, report_settings
    from toothscan.geometry.files import output_dir
    from toothscan.rebuild import rebuild_all
    from toothscan.report import write_run_report

    settings = report_settings(*report)
    output_dir(output, create=False)
    with RunStore(db, create=False) as store:
        builts = rebuild_all(store, run, design_path, tooth, flank)
    needs_nominal(settings, builts[0].nominal is not None, f"run {builts[0].run_id}")
    return StoredReport(builts, write_run_report(builts, output, settings=settings))
