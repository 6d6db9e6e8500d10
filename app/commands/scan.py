"""``toothscan scan`` and ``toothscan resume``: run a plan on an instrument into a run store."""

from __future__ import annotations

import sys
from contextlib import ExitStack
from typing import Any

import click

from toothscan.acquisition.engine import RunResult
from toothscan.acquisition.resume import ResumeState
from toothscan.acquisition.store import RunStore
from toothscan.commands._stored import db_option
from toothscan.geometry.errors import BadInput
from toothscan.geometry.files import check_output
from toothscan.geometry.plan import ScanPlan
from toothscan.instruments import connect_instrument
from toothscan.progress import PlainProgress
from toothscan.run import run_scan, select_tooth

EXIT_CODES = {"success": 0, "fail": 1, "abort": 130}


def progress_options(command: Any) -> Any:
    """--quiet, --verbose, --log FILE."""
    for option in reversed([
        click.option("-q", "--quiet", is_flag=True,
                     help="No progress: only the run id and the summary."),
        click.option("-v", "--verbose", is_flag=True,
                     help="A plain line per scan line (also on a terminal), each fault and "
                          "re-scan."),
        click.option("--log", "log_path", type=click.Path(dir_okay=False), default=None,
                     help="Append the progress lines, faults and the summary to this file."),
    ]):
        command = option(command)
    return command


class Output:
    """Where a scan's progress goes: the bar on a terminal's stderr, plain lines on stdout
    when it is not a terminal (or with --verbose), and a --log file; the run id first on
    stdout as soon as the run starts."""

    def __init__(self, stack: ExitStack, quiet: bool, verbose: bool, log_path: str | None,
                 done_lines: int = 0) -> None:
        self.log = None
        if log_path is not None:
            check_output(log_path, "log file")
            self.log = stack.enter_context(open(log_path, "a", encoding="utf-8"))
        plain = not quiet and (verbose or not sys.stdout.isatty())
        self.bar = not quiet and not plain
        self.subscribers: list[Any] = [self._announce]
        if plain:
            self.subscribers.append(PlainProgress(sys.stdout, done_lines, verbose))
        if self.log is not None:
            self.subscribers.append(PlainProgress(self.log, done_lines, verbose=True))

    def _announce(self, name: str, doc: dict[str, Any]) -> None:
        if name == "start":
            click.echo(doc["run_id"])
            if self.log is not None:
                self.log.write(f"run {doc['run_id']} started\n")
                self.log.flush()

    def finish(self, result: RunResult) -> None:
        text = summary_line(result)
        if self.log is not None:
            self.log.write(f"run {result.run_id}: {text}\n")
            self.log.flush()
        click.echo(text)
        sys.exit(EXIT_CODES[result.exit_status])


@click.command()
@click.option("--plan", "plan_path", required=True, type=click.Path(dir_okay=False),
              help="Scan plan (JSON).")
@click.option("--instrument", "url", required=True,
              help="Instrument URL, e.g. sim://?scenario=severe or modbus+tcp://host:5020.")
@db_option()
@click.option("--part", default=None, help="Serial number of the part.")
@click.option("--tooth", type=int, default=None, help="Scan only this tooth.")
@click.option("--operator", default="", help="Who runs the scan.")
@click.option("--jsonl", type=click.Path(dir_okay=False), default=None,
              help="Also write the document stream to this JSONL file.")
@progress_options
def scan(plan_path: str, url: str, db: str, part: str | None, tooth: int | None, operator: str,
         jsonl: str | None, quiet: bool, verbose: bool, log_path: str | None) -> None:
    """Scan a plan on an instrument; prints the run id, progress and a summary."""
    plan = ScanPlan.load(plan_path)
    if tooth is not None:
        plan = select_tooth(plan, tooth)
    with RunStore(db) as store, ExitStack() as stack:
        store.check_writable()
        if jsonl is not None:
            check_output(jsonl, "JSONL file")
        out = Output(stack, quiet, verbose, log_path)
        instrument = connect_instrument(url)
        try:
            result = run_scan(plan, instrument, store, jsonl=jsonl, operator=operator,
                              part={"serial": part} if part else {}, progress=out.bar,
                              subscribers=out.subscribers)
        finally:
            instrument.close()
        out.finish(result)


@click.command()
@click.argument("run")
@click.option("--instrument", "url", required=True, help="Instrument URL.")
@db_option()
@click.option("--jsonl", type=click.Path(dir_okay=False), default=None,
              help="Append this session's documents to a JSONL file.")
@click.option("--force", is_flag=True,
              help="Continue on an instrument other than the run's (model or serial number).")
@progress_options
def resume(run: str, url: str, db: str, jsonl: str | None, force: bool, quiet: bool,
           verbose: bool, log_path: str | None) -> None:
    """Continue an interrupted, aborted or failed run from its last committed line."""
    with RunStore(db, create=False) as store:
        run_id = store.resolve(run)
        status = store.status(run_id)
        if status in ("success", "running"):
            raise BadInput(f"run {run_id} is {'complete' if status == 'success' else 'running'}:"
                           " nothing to resume")
        info = store.run(run_id)
        store.check_writable()
        if jsonl is not None:
            check_output(jsonl, "JSONL file")
        if info["plan"] is None:
            raise BadInput(f"run {run_id} was imported without a plan: it cannot be resumed")
        plan = ScanPlan.from_dict(info["plan"], where=f"{store.name}:{run_id}.plan")
        state = ResumeState.from_attempts(info["attempts"])
        with ExitStack() as stack:
            out = Output(stack, quiet, verbose, log_path, len(state.done))
            instrument = connect_instrument(url)
            stack.callback(instrument.close)
            check_same_setup(info, instrument, force)
            result = run_scan(plan, instrument, store, jsonl=jsonl, operator=info["operator"],
                              part=info["part"], run_id=run_id, resume=state,
                              progress=out.bar, subscribers=out.subscribers)
            out.finish(result)


def check_same_setup(info: dict[str, Any], instrument: Any, force: bool) -> None:
    """BadInput if ``instrument`` is not the one the run was measured on (model, serial
    number; allowed with ``force``, with a warning) or has another probe radius (never)."""
    from toothscan.acquisition.engine import identify

    ident = identify(instrument)
    run_id = info["run_id"]
    if abs(ident.probe_radius - float(info["probe_radius"])) > 1e-6:
        raise BadInput(f"run {run_id} was measured with a {info['probe_radius']:g} mm probe; "
                       f"{instrument.url} has {ident.probe_radius:g} mm: it cannot be "
                       "continued with another probe")
    was = (info["sessions"][-1]["instrument"] if info["sessions"] else {})
    before = (was.get("model", ""), was.get("serial_number", ""))
    now = (ident.model, ident.serial_number)
    if before == now:
        return
    text = (f"run {run_id} was measured on {before[0]} serial {before[1] or '?'}; "
            f"{instrument.url} is {now[0]} serial {now[1] or '?'}")
    if not force:
        raise BadInput(f"{text}: give --force to continue it on this instrument")
    click.echo(f"toothscan: warning: {text}: continuing (--force)", err=True)


def summary_line(result: RunResult) -> str:
    """The last line of a scan: how it ended and what was committed."""
    return (f"{result.exit_status}: {result.reason}; {result.n_lines} lines, "
            f"{result.n_samples} samples committed ({result.n_received} received this "
            f"session), {result.n_faults} faults")
