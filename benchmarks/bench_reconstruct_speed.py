"""Reconstruction speed: the whole pipeline (compensation, triangulation, normals, deviations,
segmentation, the REML penalized fit, local interpolation) against the number of points, and
the model fit alone (base surface, penalized fit with its smoothing search, local
interpolation: ``time_fit_s``).

Synthetic worn flank patch (reconstruct.synthetic), noise 0.3 µm, nominal flank known.
Goals: paper scale 17 x 31: fit < 0.1 s and pipeline < 0.2 s (the source paper: 5-8 s);
10^5 points < 5 s; 10^6 points < 60 s and < 4 GB; near-linear growth (time / point roughly
constant). Times are the best of three runs up to 20,000 points (one run above): wall clock
(``time s``, ``fit s``) and the process's CPU time for the whole pipeline (``cpu s``; on a
loaded machine the wall clock exceeds it).

Run: ``.venv/bin/python benchmarks/bench_reconstruct_speed.py [--max-points N]``; writes
benchmarks/out/reconstruct_speed.md. Each size runs in its own process so that the peak
memory (ru_maxrss) belongs to that size.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from _table import write_table  # noqa: E402

SIZES = [(17, 31), (33, 61), (65, 153), (100, 1000), (317, 1000), (1000, 1000)]
GOALS = {527: 0.2, 100_000: 5.0, 1_000_000: 60.0}
FIT_GOALS = {527: 0.1}

CHILD = """
import json, resource, sys, time
from toothscan.reconstruct.pipeline import reconstruct
from toothscan.reconstruct.synthetic import Patch, SyntheticFlank
n, m = int(sys.argv[1]), int(sys.argv[2])
flank = SyntheticFlank(form={"pressure_angle": 3e-3, "lengthwise_crowning": -4e-3},
                       patches=[Patch(0.35, -0.4, 0.45, 0.45, 0.008, edge=0.3),
                                Patch(-0.45, 0.45, 0.35, 0.4, 0.006, edge=0.3)])
f, p = flank.lines(n, m)
scan = flank.scan(f, p, 1.0, sigma=3e-4, seed=1)
best = fit = cpu = float("inf")
for _ in range(3 if n * m < 20000 else 1):
    t, c = time.perf_counter(), time.process_time()
    result = reconstruct(scan, 1.0, flank)
    best = min(best, time.perf_counter() - t)
    cpu = min(cpu, time.process_time() - c)
    fit = min(fit, result.summary["time_fit_s"])
sm = result.summary["smoothing"]
print(json.dumps({"time": best, "fit": fit, "cpu": cpu, "rss_gb": resource.getrusage(
    resource.RUSAGE_SELF).ru_maxrss / 1e6, "area": result.summary["area_ratio"],
    "net": result.summary["local_interpolation"]["control_net"], "smooth_net": sm["net"],
    "edf": sm["edf"]}))
"""


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--max-points", type=int, default=1_000_000)
    args = ap.parse_args()
    root = Path(__file__).resolve().parents[1]
    rows = []
    for n, m in SIZES:
        if n * m > args.max_points:
            continue
        out = subprocess.run([sys.executable, "-c", CHILD, str(n), str(m)], cwd=root,
                             capture_output=True, text=True)
        if out.returncode:
            error = (out.stderr.strip().splitlines() or ["killed"])[-1]
            rows.append([f"{n} x {m}", f"{n * m:,}", "failed: " + error[:80]] + [""] * 9)
            print(rows[-1], flush=True)
            continue
        r = json.loads(out.stdout.strip().splitlines()[-1])
        goals = []
        if n * m in FIT_GOALS:
            goals.append(("yes" if r["fit"] < FIT_GOALS[n * m] else "NO")
                         + f" (fit < {FIT_GOALS[n * m]} s)")
        if n * m in GOALS:
            goals.append(("yes" if r["time"] < GOALS[n * m] else "NO")
                         + f" (< {GOALS[n * m]} s)")
        rows.append([f"{n} x {m}", f"{n * m:,}", f"{r['time']:.3f}", f"{r['cpu']:.3f}",
                     f"{r['fit']:.3f}",
                     f"{1e6 * r['time'] / (n * m):.1f}", f"{r['rss_gb']:.2f}",
                     f"{r['smooth_net'][0]} x {r['smooth_net'][1]}",
                     f"{r['net'][0]} x {r['net'][1]}", f"{r['edf']:.0f}",
                     f"{100 * r['area']:.1f}", "; ".join(goals)])
        print(rows[-1], flush=True)
    write_table("reconstruct_speed", "Reconstruction speed (whole pipeline)",
                ["lines x points", "points", "time s", "cpu s", "fit s", "µs / point",
                 "peak RSS GB",
                 "smoothing net", "final net", "edf", "wear area %", "goal met"], rows)


if __name__ == "__main__":
    main()
