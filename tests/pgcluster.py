"""A throwaway PostgreSQL cluster for the tests and benchmarks: initdb in a fresh temporary
directory, a server on a free loopback port (and a Unix socket in that directory), password
authentication over TCP, stopped and removed at the end.

initdb refuses to run as root: as root the cluster runs as the ``postgres`` system user (the
Debian package creates it), otherwise as the current user.
"""

from __future__ import annotations

import glob
import os
import pwd
import secrets
import shutil
import socket
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

USER = "toothscan"
START_TIMEOUT_S = 60


def server_binaries() -> Path | None:
    """The folder of initdb, pg_ctl and postgres (on PATH or Debian's), None if none."""
    found = shutil.which("initdb")
    if found and shutil.which("pg_ctl"):
        return Path(os.path.realpath(found)).parent
    versions = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"),
                      key=lambda p: int(Path(p).parts[-3]) if Path(p).parts[-3].isdigit() else 0)
    return Path(versions[-1]).parent if versions else None


def why_not() -> str | None:
    """Why no cluster can be started here (None: it can)."""
    if server_binaries() is None:
        return ("no PostgreSQL server binaries (initdb, pg_ctl): install the Debian package "
                "postgresql (.ci/run does)")
    if os.geteuid() == 0:
        try:
            pwd.getpwnam("postgres")
        except KeyError:
            return "running as root and there is no 'postgres' user to run initdb as"
    try:
        import psycopg  # noqa: F401
    except ImportError:
        return "psycopg is not installed (pip install -e '.[plant]')"
    return None


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Cluster:
    """A running cluster: its folder, port and the superuser's password."""

    root: Path
    port: int
    password: str
    bin: Path
    runas: list[str]

    def url(self, dbname: str = "postgres", user: str = USER,
            password: str | None = None) -> str:
        secret = self.password if password is None else password
        return f"postgresql://{user}:{secret}@127.0.0.1:{self.port}/{dbname}"

    def admin(self, sql: str) -> None:
        import psycopg

        with psycopg.connect(self.url(), autocommit=True, connect_timeout=10) as conn:
            conn.execute(sql)

    def create_database(self) -> str:
        """A new empty database; returns its name."""
        name = f"t_{secrets.token_hex(6)}"
        self.admin(f'CREATE DATABASE "{name}"')
        return name

    def drop_database(self, name: str) -> None:
        self.admin(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')

    def stop(self) -> None:
        subprocess.run([*self.runas, str(self.bin / "pg_ctl"), "-D", str(self.root / "data"),
                        "-m", "immediate", "-w", "-t", "30", "stop"], capture_output=True,
                       timeout=60)
        shutil.rmtree(self.root, ignore_errors=True)


def start_cluster(durable: bool = False) -> Cluster:
    """initdb and start a server; ``durable``: fsync as configured by default (benchmarks),
    else fsync off (tests: a crash of the server is not what they test)."""
    reason = why_not()
    if reason is not None:
        raise RuntimeError(reason)
    binaries = server_binaries()
    assert binaries is not None
    root = Path(tempfile.mkdtemp(prefix="toothscan-pg-"))
    runas: list[str] = []
    if os.geteuid() == 0:
        owner = pwd.getpwnam("postgres")
        os.chown(root, owner.pw_uid, owner.pw_gid)
        runas = ["runuser", "-u", "postgres", "--"]
    password = secrets.token_hex(12)
    pwfile = root / "pw"
    pwfile.write_text(password + "\n")
    if runas:
        os.chown(pwfile, owner.pw_uid, owner.pw_gid)
    subprocess.run([*runas, str(binaries / "initdb"), "-D", str(root / "data"), "-U", USER,
                    "-E", "UTF8", "--locale=C", "--auth-local=trust",
                    "--auth-host=scram-sha-256", f"--pwfile={pwfile}"],
                   check=True, capture_output=True, timeout=120)
    settings = ["-c listen_addresses=127.0.0.1", f"-k {root}", "-c max_connections=60"]
    if not durable:
        settings += ["-c fsync=off", "-c synchronous_commit=off", "-c full_page_writes=off"]
    for _ in range(5):  # another process may take the free port before the server does
        port = free_port()
        proc = subprocess.run(
            [*runas, str(binaries / "pg_ctl"), "-D", str(root / "data"), "-l",
             str(root / "log"), "-w", "-t", str(START_TIMEOUT_S), "-o",
             " ".join([f"-p {port}", *settings]), "start"], capture_output=True, text=True,
            timeout=START_TIMEOUT_S + 30)
        if proc.returncode == 0:
            return Cluster(root, port, password, binaries, runas)
    log = (root / "log").read_text() if (root / "log").exists() else proc.stderr
    shutil.rmtree(root, ignore_errors=True)
    raise RuntimeError(f"the PostgreSQL server did not start: {log[-2000:]}")
