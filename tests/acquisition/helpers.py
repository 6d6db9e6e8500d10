"""Helpers for the acquisition tests: synthetic plans, a scripted instrument, CLI runners."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from toothscan.drivers.instrument import (
    Identity,
    Instrument,
    InstrumentAlarm,
    InstrumentTimeout,
    SampleBatch,
    Status,
)
from toothscan.geometry.plan import GearPair, ScanLine, ScanPlan

ROOT = Path(__file__).resolve().parents[2]


def flat_plan(n_lines: int = 6, m: int = 9, radius: float = 1.0, teeth: tuple[int, ...] = (0,),
              flanks: tuple[str, ...] = ("convex",)) -> ScanPlan:
    """A plan on the plane z = 0: lines toe to heel along x, points root to tip along y."""
    lines = []
    normal = np.array([0.0, 0.0, 1.0])
    for tooth in teeth:
        for flank in flanks:
            for k in range(n_lines):
                pts = np.column_stack([np.full(m, 10.0 + k), np.linspace(0.0, 8.0, m),
                                       np.zeros(m)])
                lines.append(ScanLine(
                    id=len(lines), points=pts, normals=np.tile(normal, (m, 1)),
                    probe_centres=pts + radius * normal, face=np.full(m, -1 + 2 * k / n_lines),
                    profile=np.linspace(-1, 1, m), tooth=tooth, flank=flank))
    pair = GearPair(37, 6, np.array([0.0, 0.0, 1.0]), np.array([0.0, -31.75, 0.0]),
                    np.array([1.0, 0.0, 0.0]), 37 / 6)
    return ScanPlan("gear", flanks[0] if len(flanks) == 1 else "both", radius, pair, lines,
                    teeth=list(teeth))


class ScriptedInstrument(Instrument):
    """A tiny instrument: returns the targets plus noise, with scripted faults per line."""

    def __init__(self, radius: float = 1.0, batch: int = 4, timeouts: dict[int, int] | None = None,
                 alarm_line: int | None = None, on_batch=None) -> None:
        self.url = "scripted://"
        self.radius = radius
        self.batch = batch
        self.timeouts = dict(timeouts or {})  # line id -> number of attempts that time out
        self.alarm_line = alarm_line
        self.on_batch = on_batch  # called as on_batch(line_id, first_index) before each batch
        self.aborted = False
        self.seq = 0
        self.connects = 0
        self.rng = np.random.default_rng(0)

    def connect(self) -> None:
        self.connects += 1

    def identify(self) -> Identity:
        return Identity("scripted", "1.0", "1", "S1", self.radius)

    def home(self) -> None:
        pass

    def set_probe(self, radius: float) -> None:
        self.radius = radius

    def status(self) -> Status:
        return Status("idle", True, self.radius)

    def scan_line(self, line_id: int, probe_centres: np.ndarray,
                  normals: np.ndarray) -> Iterator[SampleBatch]:
        m = len(probe_centres)
        for start in range(0, m, self.batch):
            if self.on_batch is not None:
                self.on_batch(line_id, start)
            if self.aborted:
                raise InstrumentAlarm(self.url, "scan_line", "ABORTED", 9, "aborted")
            if start >= m // 2 and self.timeouts.get(line_id, 0) > 0:
                self.timeouts[line_id] -= 1
                raise InstrumentTimeout(self.url, "scan_line", "", "no sample within 1 s")
            if start >= m // 2 and line_id == self.alarm_line:
                raise InstrumentAlarm(self.url, "scan_line", "ALARM 2", 2, "probe collision")
            idx = np.arange(start, min(m, start + self.batch))
            seq = self.seq + np.arange(len(idx))
            self.seq += len(idx)
            xyz = probe_centres[idx] + 1e-4 * self.rng.standard_normal((len(idx), 3))
            yield SampleBatch(line_id, seq.astype(np.int64), idx.astype(np.int32), xyz)

    def probe_point(self, probe_centre: np.ndarray, normal: np.ndarray) -> np.ndarray:
        return np.asarray(probe_centre, dtype=float)

    def abort(self) -> None:
        self.aborted = True

    def close(self) -> None:
        pass


def cli(capsys, *args: str) -> tuple[int, str, str]:
    """Run the toothscan command line in process: (exit code, stdout, stderr)."""
    from toothscan.cli import main

    with pytest.raises(SystemExit) as exc:
        main(list(args))
        raise SystemExit(0)
    out = capsys.readouterr()
    return exc.value.code or 0, out.out, out.err


def toothscan(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    """Run the toothscan command line in a subprocess."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-m", "toothscan.cli", *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)


def sim_url(design: Path, **options: object) -> str:
    query = "&".join(f"{k}={v}" for k, v in {"seed": 1, **options, "design": design}.items())
    return f"sim://?{query}"
