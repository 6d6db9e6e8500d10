"""Fixtures for the driver tests: the real simulator, targets on its flank, servers."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from toothscan.geometry.design import load_design
from toothscan.geometry.flank import nominal_flank
from toothscan.simulator.faults import FaultConfig
from toothscan.simulator.instrument import SimInstrument, Timing
from toothscan.simulator.serve import SimServers

DESIGN = Path(__file__).resolve().parents[2] / "examples" / "hypoid-6x37.toml"


@pytest.fixture(scope="session")
def design():
    return load_design(DESIGN)


@pytest.fixture(scope="session")
def line_targets(design):
    """targets(k, m): probe-centre targets (m, 3) and normals of line k on the convex flank."""
    flank = nominal_flank(design, member="gear", side="convex")

    def targets(k: int, m: int = 40, radius: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        face = np.full(m, -0.7 + 0.35 * (k % 5))
        profile = np.linspace(-0.8, 0.8, m)
        p, n = flank.evaluate(face, profile)
        return p + radius * n, n

    return targets


@pytest.fixture
def make_sim(design):
    """make_sim(faults="corrupt=1e-3", seed=...) -> a real SimInstrument without delays."""

    def make(faults: str = "", seed: int = 1, **kw) -> SimInstrument:
        config = FaultConfig.parse(faults, seed=seed)
        return SimInstrument(design, scenario="severe", seed=seed, faults=config,
                             timing=kw.pop("timing", Timing(accel=None)), **kw)

    return make


@pytest.fixture
def servers() -> Iterator:
    """servers(sim, **kw) -> started SimServers, stopped at teardown."""
    made: list[SimServers] = []

    def start(sim: SimInstrument, **kw) -> SimServers:
        kw.setdefault("pacing", False)
        srv = SimServers(sim, faults=sim.faults, **kw)
        made.append(srv)
        return srv

    yield start
    for srv in made:
        srv.stop()


@pytest.fixture
def check_record():
    """check_record(sim, line_id, batches, m): see :func:`check_against_record`."""
    return check_against_record


def check_against_record(sim: SimInstrument, line_id: int, batches, m: int) -> None:
    """The batches hold each target index once, in order, exactly as the simulator emitted the
    line's latest attempt (sequence numbers and coordinates to the nm grid)."""
    seq = np.concatenate([b.seq for b in batches])
    idx = np.concatenate([b.index for b in batches])
    xyz = np.concatenate([b.xyz for b in batches])
    assert idx.tolist() == list(range(m))
    rec = [r for r in sim.record if r[1] == line_id][-m:]
    assert [r[0] for r in rec] == seq.tolist()
    assert [r[2] for r in rec] == idx.tolist()
    np.testing.assert_allclose(xyz, np.array([r[3] for r in rec]), atol=5.1e-7, rtol=0)


@pytest.fixture
def run_lines(line_targets, check_record):
    """run_lines(inst, sim, lines): scan each line and check it against the record."""

    def run(inst, sim, lines, m=40):
        for k in lines:
            c, n = line_targets(k, m)
            check_record(sim, k, list(inst.scan_line(k, c, n)), m)

    return run
