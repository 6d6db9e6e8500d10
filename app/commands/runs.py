"""``toothscan runs`` (a table of the runs in a store) and ``toothscan show RUN``."""

from __future__ import annotations

import datetime
import json

import click
from rich.console import Console
from rich.table import Table

from toothscan.acquisition.store import RunStore
from toothscan.commands._stored import db_option


def _when(t: float | None) -> str:
    """Local date and time with the UTC offset of this machine's time zone."""
    if t is None:
        return ""
    dt = datetime.datetime.fromtimestamp(t).astimezone()
    return dt.isoformat(sep=" ", timespec="seconds")


@click.command()
@db_option()
def runs(db: str) -> None:
    """List the runs of a store."""
    with RunStore(db, create=False) as store:
        rows = store.runs()
    table = Table("run", "started", "status", "part", "operator", "lines", "samples", "faults",
                  "reason")
    for r in rows:
        table.add_row(r["run_id"], _when(r["created"]), r["status"], r["part"].get("serial", ""),
                      r["operator"], f"{r['n_lines']}/{r['n_lines_planned']}",
                      str(r["n_samples"]), str(r["n_faults"]), r["reason"])
    Console(width=160).print(table)


@click.command()
@click.argument("run")
@db_option()
@click.option("--json", "as_json", is_flag=True, help="Print everything as JSON.")
def show(run: str, db: str, as_json: bool) -> None:
    """Show one run: summary, sessions, lines and faults."""
    with RunStore(db, create=False) as store:
        info = store.run(store.resolve(run))
    plan = info.pop("plan")
    if as_json:
        click.echo(json.dumps(info, indent=1))
        return
    console = Console(width=160)
    console.print(f"[bold]run {info['run_id']}[/]  {info['status']}  {info['reason']}")
    kind = "imported, no plan" if plan is None else (
        f"{plan['member']} {plan['flank']}, {plan['kind']}, teeth {plan['teeth']}")
    console.print(f"plan: {kind}; probe radius {info['probe_radius']} mm; design "
                  f"{info['design_hash'][:12] or '-'}")
    console.print(f"part: {info['part'].get('serial', '-')}  operator: {info['operator'] or '-'}")
    console.print(f"lines {info['n_lines']}/{info['n_lines_planned']} committed, "
                  f"{info['n_samples']} samples")
    sessions = Table("session", "started", "stopped", "status", "instrument", "reason")
    for s in info["sessions"]:
        inst = s["instrument"]
        sessions.add_row(str(s["session"]), _when(s["started"]), _when(s["stopped"]),
                         s["exit_status"] or "-", f"{inst.get('model', '')} "
                         f"{inst.get('serial_number', '')}", s["reason"] or "")
    console.print(sessions)
    lines = Table("line", "tooth", "flank", "targets", "attempts", "committed", "samples")
    for li in info["lines"]:
        lines.add_row(str(li["line_id"]), str(li["tooth"]), li["flank"], str(li["n_targets"]),
                      str(li["attempts"]), str(li["committed"] or "-"),
                      str(li["n_samples"] if li["n_samples"] is not None else "-"))
    console.print(lines)
    if info["faults"]:
        faults = Table("time", "line", "kind", "command", "detail", "action")
        for f in info["faults"]:
            faults.add_row(_when(f["time"]), str(f["line_id"]), f["kind"], f["command"],
                           f["detail"], f["action"])
        console.print(faults)
