"""Shared by the reconstruction tests: scans of the simulated instrument as a :class:`Scan`."""

from __future__ import annotations

import numpy as np

from toothscan.reconstruct.scan import Scan
from toothscan.simulator.instrument import SimInstrument


def simulated_scan(sim: SimInstrument, lines: list) -> Scan:
    """Scan plan ``lines`` on the simulator (machine-level, no driver): probe centres, mm,
    with the targets' nominal normals, in line order."""
    cen, ids, idx, nrm = [], [], [], []
    for line in lines:
        samples = list(sim.scan_samples(line.id, line.probe_centres, line.normals))
        j = np.array([s[1] for s in samples])
        cen.append(np.array([s[2] for s in samples]))
        ids.append(np.full(len(j), line.id))
        idx.append(j)
        nrm.append(line.normals[j])
    return Scan.from_arrays(np.concatenate(cen), np.concatenate(ids), np.concatenate(idx),
                            np.concatenate(nrm), source="simulator")
