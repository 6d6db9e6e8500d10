"""``toothscan db init|upgrade|status``: the run store's schema (docs/run-store.md,
docs/plant.md)."""

from __future__ import annotations

import time
from pathlib import Path

import click

from toothscan.acquisition.store import is_url, open_database
from toothscan.acquisition.store.schema import SCHEMA_VERSION, Database
from toothscan.commands._stored import db_option
from toothscan.geometry.errors import BadInput


@click.group()
def db() -> None:
    """The run store's schema: create it, upgrade it, show its version."""


@db.command("init")
@db_option()
def init(db: str) -> None:
    """Make a new run store (a new SQLite file, or the tables in an empty PostgreSQL
    database); a store of this version is left as it is."""
    new_file = not is_url(db) and not Path(db).exists()
    database = open_database(db, create=new_file, check_schema=False)
    try:
        version = database.schema().version
        if version == 0:
            database.upgrade()
        elif not new_file:
            database.require_current(version)
            click.echo(f"{database.name}: already a run store, schema version {version}")
            return
        click.echo(f"{database.name}: new run store, schema version {SCHEMA_VERSION}")
    finally:
        database.close()


@db.command("upgrade")
@db_option()
def upgrade(db: str) -> None:
    """Upgrade a run store to this toothscan's schema version, in one transaction (all of
    it, or nothing)."""
    database = _existing(db)
    try:
        version = database.schema().version
        if version == 0:
            raise BadInput(f"{database.name}: an empty database, not a run store yet "
                           f"(`toothscan db init --db {database.name}` makes one)")
        before, after = database.upgrade()
        if before == after:
            click.echo(f"{database.name}: schema version {after}, up to date")
        else:
            click.echo(f"{database.name}: upgraded from schema version {before} to {after}")
    finally:
        database.close()


@db.command("status")
@db_option()
def status(db: str) -> None:
    """The store's backend, schema version (and history) and number of runs."""
    database = _existing(db)
    try:
        found = database.schema()
        if found.version == 0:
            click.echo(f"{database.name}: an empty database, not a run store yet "
                       f"(`toothscan db init` makes one)")
            return
        (n_runs,), = database.query("SELECT count(*) FROM runs")
        click.echo(f"{database.name}: {database.kind} run store, schema version "
                   f"{found.version} ({_verdict(found.version)}), {n_runs} runs")
        for version, applied, software, note in found.history:
            when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(applied))
            click.echo(f"  version {version}: {note} (applied {when} by toothscan {software})")
    finally:
        database.close()


def _verdict(version: int) -> str:
    if version == SCHEMA_VERSION:
        return "this toothscan's"
    if version < SCHEMA_VERSION:
        return f"older than this toothscan's {SCHEMA_VERSION}: `toothscan db upgrade` upgrades it"
    return f"newer than this toothscan's {SCHEMA_VERSION}: use a newer toothscan"


def _existing(db: str) -> Database:
    return open_database(db, create=False, check_schema=False)
