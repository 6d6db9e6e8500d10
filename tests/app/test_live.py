"""Live reconstruction from the document stream equals the offline path (docs/interfaces.md)."""

from __future__ import annotations

import numpy as np
import pytest

from toothscan.geometry.errors import BadInput
from toothscan.live import LiveReconstruction, reconstruct_documents
from toothscan.reconstruct.pipeline import reconstruct
from toothscan.reconstruct.scan import Scan


def _documents(flank, n_lines=8, m=15, rescan=3):
    """A run: start, lines in batches of samples, one line scanned twice, stop."""
    f, p = flank.lines(n_lines, m)
    first = flank.scan(f, p, 1.0, sigma=3e-4, seed=1)
    again = flank.scan(f, p, 1.0, sigma=3e-4, seed=2)
    normals = first.normals.reshape(n_lines, m, 3)
    plan = {"lines": [{"id": 10 + k, "targets": [{"normal": list(normals[k, j])}
                                                  for j in range(m)]} for k in range(n_lines)]}
    docs = [("start", {"run_id": "r", "probe_radius": 1.0, "plan": plan})]
    seq = 0

    def line(k, scan, attempt):
        nonlocal seq
        lid = 10 + k
        docs.append(("line_start", {"run_id": "r", "line_id": lid, "attempt": attempt}))
        xyz = scan.centres.reshape(n_lines, m, 3)[k]
        for lo in range(0, m, 4):
            idx = np.arange(lo, min(lo + 4, m))
            docs.append(("samples", {"run_id": "r", "line_id": lid, "attempt": attempt,
                                     "seq": seq + idx, "index": idx, "xyz": xyz[idx]}))
        seq += m
        docs.append(("line_end", {"run_id": "r", "line_id": lid, "attempt": attempt,
                                  "n_samples": m}))

    for k in range(n_lines):
        line(k, first, 1)
        if k == rescan:
            docs.append(("fault", {"run_id": "r", "line_id": 10 + k, "kind": "alarm"}))
            line(k, again, 2)
    docs.append(("stop", {"run_id": "r", "exit_status": "success", "n_lines": n_lines}))
    used = first.centres.reshape(n_lines, m, 3).copy()
    used[rescan] = again.centres.reshape(n_lines, m, 3)[rescan]
    expect = Scan.from_arrays(used.reshape(-1, 3), np.repeat(10 + np.arange(n_lines), m),
                              np.tile(np.arange(m), n_lines), first.normals)
    return docs, expect


def test_live_updates_and_matches_offline(worn):
    docs, expect = _documents(worn)
    seen = []
    live = LiveReconstruction(worn, on_update=lambda lv: seen.append(
        None if lv.mesh is None else len(lv.mesh.points)))
    for name, doc in docs:
        live(name, doc)
    # mesh and segmentation follow every line_end from the fourth line on
    assert seen[:5] == [60, 60, 75, 90, 105]  # line 13 scanned twice
    assert live.segmentation is not None and live.result is not None
    offline = reconstruct(expect, 1.0, worn)
    replay = reconstruct_documents(docs, worn)
    for other in (offline, replay):
        assert np.abs(other.model.control - live.result.model.control).max() < 1e-9
        assert np.abs(other.model.weights - live.result.model.weights).max() < 1e-9
        assert np.array_equal(other.model.knots_u, live.result.model.knots_u)


def test_validation_lines_are_kept_out(worn):
    docs, _ = _documents(worn, n_lines=9)
    res = reconstruct_documents(docs, worn, validation=[14])
    assert res.scan.n_lines == 8 and 14 not in res.scan.line_ids
    assert res.summary["toothscan"]["mean_normal_um"] is not None


def test_stream_without_stop_is_bad_input(worn):
    docs, _ = _documents(worn)
    with pytest.raises(BadInput, match="no 'stop' document"):
        reconstruct_documents(docs[:-1], worn)


def test_lines_of_other_teeth_are_ignored(worn):
    docs, _ = _documents(worn)
    plain = reconstruct_documents(docs, worn)
    start = dict(docs[0][1])
    plan = {"lines": [dict(ln, tooth=0, flank="convex") for ln in start["plan"]["lines"]]}
    plan["lines"].append({"id": 99, "tooth": 5, "flank": "convex",
                          "targets": plan["lines"][0]["targets"]})
    start["plan"] = plan
    junk = [("line_start", {"line_id": 99, "attempt": 1}),
            ("samples", {"line_id": 99, "attempt": 1, "index": np.arange(15),
                         "xyz": np.random.default_rng(0).normal(size=(15, 3))}),
            ("line_end", {"line_id": 99, "attempt": 1})]
    mixed = reconstruct_documents([("start", start)] + docs[1:-1] + junk + docs[-1:], worn)
    assert np.array_equal(mixed.model.control, plain.model.control)
    with pytest.raises(BadInput):  # tooth 5 alone: one line, too few for a model
        reconstruct_documents([("start", start)] + junk + docs[-1:], worn)
