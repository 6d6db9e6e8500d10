"""Scripted I++ DME peers for the driver tests: a link that answers each command line with
scripted lines, NIST's recorded sessions, and a small scripted CMM."""

from __future__ import annotations

import functools
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path

import pytest

from toothscan.drivers.ipp_codec import number, parse_command, parse_items
from toothscan.drivers.ipp_session import LinkDown

REFERENCE = Path(os.environ.get("TOOTHSCAN_IPP_DME",
                                Path(__file__).resolve().parents[3] / "shared" / "ipp-dme"))
"""The I++ DME reference material (spec text, NIST tools and sessions), outside the repo."""
LOGS = REFERENCE / "nist" / "transcripts" / "ClientServerLogs"
NIST_IPP = REFERENCE / "nist" / "nist-ipp"
CACHE = Path(__file__).resolve().parents[2] / ".cache" / "nist-ipp"
"""Where the NIST tools are built once (git-ignored; never committed)."""
needs_reference = pytest.mark.skipif(not LOGS.is_dir(),
                                     reason=f"I++ DME reference material not at {REFERENCE}")
CLOSE = object()  # in a reply list: the peer closes the connection after what came before


@functools.cache
def _built() -> Path:
    CACHE.mkdir(parents=True, exist_ok=True)
    bindir = CACHE / "nist-ipp-bin"
    tools = ("checkerCmd", "parserRes")
    if not all((bindir / t).exists() for t in tools):
        with tempfile.TemporaryDirectory(dir=CACHE) as tmp:  # built aside, moved in whole
            subprocess.run([sys.executable, str(NIST_IPP), "build", tmp], check=True,
                           capture_output=True, timeout=600)
            bindir.mkdir(exist_ok=True)
            for t in tools:
                os.replace(Path(tmp) / t, bindir / t)
    return CACHE


def nist(kind: str, lines: list[str], where: Path) -> tuple[int, str]:
    """Run ``nist-ipp commands|responses`` over ``lines``: (exit code, its report)."""
    if not NIST_IPP.exists():
        pytest.skip(f"the NIST I++ DME tools are not at {NIST_IPP}")
    if shutil.which("g++") is None:
        pytest.skip("g++ is needed to build the NIST I++ DME tools")
    cache = _built()
    path = where / f"{kind}.txt"
    path.write_text("\n".join(lines) + "\n")
    run = subprocess.run([sys.executable, str(NIST_IPP), kind, str(path)], capture_output=True,
                         text=True, timeout=600, env={**os.environ, "TMPDIR": str(cache)})
    return run.returncode, run.stdout + run.stderr


def wire(log: Path, direction: str) -> list[str]:
    """The lines of a wire log sent (``>``) or received (``<``), as on the wire."""
    marker = f" {direction} "
    return [line.split(marker, 1)[1] for line in log.read_text().splitlines()
            if line[27:30] == marker]


class ScriptedLink:
    """An IppLink whose peer is ``respond(tag, text) -> lines`` (str lines get CR LF, bytes
    are sent raw, CLOSE drops the connection); ``on_open`` lines greet each connection."""

    def __init__(self, respond: Callable[[str, str], list], on_open: tuple = ()) -> None:
        self.respond = respond
        self.on_open = on_open
        self.sent: list[str] = []
        self.opened = 0
        self._pending: deque = deque()
        self._down = False

    def open(self) -> None:
        self.opened += 1
        self._down = False
        self._pending = deque(self.on_open)

    def close(self) -> None:
        self._down = True

    def write(self, data: bytes) -> None:
        if self._down:
            raise LinkDown("closed")
        line = data.decode("ascii").removesuffix("\r\n")
        self.sent.append(line)
        self._pending.extend(self.respond(line[:5], line[6:]))

    def readlines(self, timeout: float) -> list[bytes]:
        out = []
        while self._pending:
            item = self._pending.popleft()
            if item is CLOSE:
                self._pending.clear()
                self._pending.append(CLOSE)
                if out:
                    return out
                raise LinkDown("connection closed by the server")
            out.append(item if isinstance(item, bytes) else item.encode("ascii") + b"\r\n")
        if not out:
            time.sleep(min(timeout, 0.005))
        return out


def recorded_session(path: Path) -> list[tuple[str, list[str]]]:
    """A NIST *_Server.log as (command line received, response lines sent)."""
    text = path.read_bytes().decode("latin-1").replace("\r\n", "\n").replace("\r", "\n")
    groups: list[tuple[str, list[str]]] = []
    for line in text.split("\n"):
        m = re.match(r"^\S+ (received|Sent): (.*)$", line)
        if m and m.group(1) == "received":
            groups.append((m.group(2), []))
        elif m and groups:
            groups[-1][1].append(m.group(2))
    return groups


def recorded_commands(path: Path) -> list[str]:
    """The command lines a NIST *_Client.log sent, in order."""
    text = path.read_bytes().decode("latin-1").replace("\r\n", "\n").replace("\r", "\n")
    return [m.group(1) for m in re.finditer(r"^\S+ Sent: (.*)$", text, re.M)]


class ScriptedCmm:
    """Answers the commands the driver sends as a plain CMM would, with ``override`` replies
    by command name (``override[name](tag, text) -> lines`` or a list of lines)."""

    def __init__(self, version: str = "1.4.3", radius: float = 1.0, report: str = "centre"
                 ) -> None:
        self.version = version
        self.radius = radius
        self.report = report
        self.override: dict[str, Callable[[str, str], list] | list] = {}
        self.log: list[str] = []

    def __call__(self, tag: str, text: str) -> list:
        name = text.split("(", 1)[0]
        self.log.append(text)
        if name in self.override:
            reply = self.override[name]
            return reply(tag, text) if callable(reply) else [r.replace("TAG", tag)
                                                             for r in reply]
        data = self.data(name, text)
        return [f"{tag} &", *(f"{tag} # {d}" for d in data), f"{tag} %"]

    def data(self, name: str, text: str) -> list[str]:
        if name == "GetDMEVersion":
            return [f'DMEVersion("{self.version}")']
        if name == "GetMachineClass":
            return ['GetMachineClass("CartCMM")']
        if text == "GetProp(Tool.Name())":
            return ['Tool.Name("Probe1")']
        if text == "GetProp(Tool.AvrRadius())":
            return [f"Tool.AvrRadius({self.radius})"]
        if name == "EnumTools":
            return ['"NoTool"', '"Probe1"']
        if name == "IsHomed":
            return ["IsHomed(1)"]
        if name == "GetErrStatusE":
            return ["ErrStatus(0)"]
        if name == "Get":
            return ["X(0), Y(0), Z(100)"]
        if name == "PtMeas":
            return [self.point(text)]
        return []

    def point(self, text: str) -> str:
        """The ball centre (or the surface point) a perfect part gives for a PtMeas."""
        args = {c.name: c.args for c in parse_command(f"00001 {text}").args}
        x, y, z, ijk = args["X"][0], args["Y"][0], args["Z"][0], args["IJK"]
        r = 0.0 if self.report == "surface" else self.radius
        i, j, k = ijk
        er = f", ER({number(self.radius)})" if self.report == "surface" else ""
        return (f"X({number(x + r * i)}), Y({number(y + r * j)}), Z({number(z + r * k)}), "
                f"IJK({number(i)}, {number(j)}, {number(k)}){er}")


def parsed_data(body: str) -> list:
    return parse_items(body)
