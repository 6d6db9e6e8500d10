"""``toothscan scan`` and ``toothscan resume``: run a plan on an instrument into a run store."""

from __future__ import annotations

import sys

import click

from toothscan.acquisition.engine import RunResult
from toothscan.acquisition.resume import ResumeState
from toothscan.acquisition.store import RunStore
from toothscan.commands._stored import db_option
from toothscan.geometry.errors import BadInput
from toothscan.geometry.files import check_output
from toothscan.geometry.plan import ScanPlan
from toothscan.instruments import connect_instrument
from toothscan.run import run_scan, select_tooth

EXIT_CODES = {"success": 0, "fail": 1, "abort": 130}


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
def scan(plan_path: str, url: str, db: str, part: str | None, tooth: int | None, operator: str,
         jsonl: str | None) -> None:
    """Scan a plan on an instrument; prints the run id and a summary."""
    plan = ScanPlan.load(plan_path)
    if tooth is not None:
        plan = select_tooth(plan, tooth)
    with RunStore(db) as store:
        store.check_writable()
        if jsonl is not None:
            check_output(jsonl, "JSONL file")
        instrument = connect_instrument(url)
        try:
            result = run_scan(plan, instrument, store, jsonl=jsonl, operator=operator,
                              part={"serial": part} if part else {})
        finally:
            instrument.close()
    _finish(result)


@click.command()
@click.argument("run")
@click.option("--instrument", "url", required=True, help="Instrument URL.")
@db_option()
@click.option("--jsonl", type=click.Path(dir_okay=False), default=None,
              help="Append this session's documents to a JSONL file.")
def resume(run: str, url: str, db: str, jsonl: str | None) -> None:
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
        instrument = connect_instrument(url)
        try:
            result = run_scan(plan, instrument, store, jsonl=jsonl, operator=info["operator"],
                              part=info["part"], run_id=run_id, resume=state)
        finally:
            instrument.close()
    _finish(result)


def _finish(result: RunResult) -> None:
    click.echo(result.run_id)
    click.echo(f"{result.exit_status}: {result.reason}; {result.n_lines} lines, "
               f"{result.n_samples} samples committed ({result.n_received} received this "
               f"session), {result.n_faults} faults")
    sys.exit(EXIT_CODES[result.exit_status])
