"""Live reconstruction during a scan and offline reprocessing of the stored run agree."""

from __future__ import annotations

import json

import numpy as np

from tests.acquisition.helpers import cli, sim_url
from toothscan.acquisition.store import RunStore
from toothscan.geometry.plan import ScanPlan
from toothscan.instruments import connect_instrument
from toothscan.live import LiveReconstruction, reconstruct_documents
from toothscan.run import run_scan


def test_live_and_offline_build_the_same_model(sim_plan, design_path, tmp_path, capsys):
    plan = ScanPlan.load(sim_plan)
    live = LiveReconstruction()
    db = tmp_path / "runs.db"
    with RunStore(db) as store:
        instrument = connect_instrument(sim_url(design_path, accel=0))
        result = run_scan(plan, instrument, store, subscribers=[live], progress=False)
        offline = reconstruct_documents(store.replay(result.run_id))
    assert live.result is not None and live.exit_status == "success"
    a, b = live.result.model.to_dict(), offline.model.to_dict()
    assert json.dumps(a, default=np.ndarray.tolist) == json.dumps(b, default=np.ndarray.tolist)
    code, out, err = cli(capsys, "reprocess", result.run_id, "--db", str(db), "-o",
                         str(tmp_path / "out"), "--design", str(design_path))
    assert code == 0, err
    assert "tooth 0 convex, 6 lines, 72 points" in out
    assert (tmp_path / "out" / "model.json").exists()
    assert (tmp_path / "out" / "summary.json").exists()
