"""Simulator throughput: exact ball-probe contacts per second and instrument scan speed.

Run: ``.venv/bin/python benchmarks/bench_simulator.py`` (prints the tables and writes
``benchmarks/out/simulator.md``). Uses the gear of ``examples/hypoid-6x37.toml`` (or the
settings derived from ``hypoid-6x37.blank.toml`` when the full design is not there).
"""

from __future__ import annotations

import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from toothscan.geometry.derive import derive_design  # noqa: E402
from toothscan.geometry.design import Design, load_design, parse_design, read_toml  # noqa: E402
from toothscan.geometry.files import write_text  # noqa: E402
from toothscan.geometry.flank import nominal_flank  # noqa: E402
from toothscan.simulator.instrument import SimInstrument, Timing  # noqa: E402
from toothscan.simulator.probe import touch  # noqa: E402
from toothscan.simulator.scenarios import SCENARIOS  # noqa: E402
from toothscan.simulator.truth import TrueFlank  # noqa: E402

OUT = ROOT / "benchmarks" / "out" / "simulator.md"


def example_design() -> Design:
    full = ROOT / "examples" / "hypoid-6x37.toml"
    if full.exists():
        return load_design(full)
    return parse_design(derive_design(read_toml(ROOT / "examples" / "hypoid-6x37.blank.toml")),
                        "hypoid-6x37 (derived)")


def best_of(fn, repeat: int = 3) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def probe_rows(design: Design) -> list[str]:
    rows = []
    rng = np.random.default_rng(0)
    for side in ("concave", "convex"):
        nominal = nominal_flank(design, member="gear", side=side)
        for name in ("new", "pitted"):
            true = TrueFlank(nominal, SCENARIOS[name].deviation(0, side))
            for n in (527, 5_000, 50_000):
                f, p = rng.uniform(-1, 1, n), rng.uniform(-1, 1, n)
                P, N = nominal.evaluate(f, p)
                a = N + 0.05 * rng.normal(size=N.shape)
                a /= np.linalg.norm(a, axis=1, keepdims=True)
                c0 = P + 1.0 * N
                seconds = best_of(lambda c0=c0, a=a, true=true: touch(true, c0, a, 1.0),
                                  repeat=3 if n < 50_000 else 1)
                con = touch(true, c0, a, 1.0)
                err = np.linalg.norm(np.cross(con.centre - c0, a), axis=1).max()
                rows.append(f"| {side} | {name} | {n} | {seconds * 1e3:.1f} | "
                            f"{n / seconds:,.0f} | {con.ok.mean() * 100:.1f} | {err:.1e} |")
    return rows


def scan_rows(design: Design) -> list[str]:
    rows = []
    for name in ("new", "severe", "pitted"):
        inst = SimInstrument(design, name, seed=1, noise_um=0.3, timing=Timing(accel=None))
        inst.home()
        nominal = inst.true["concave"].nominal
        face = np.linspace(-0.9, 0.9, 17)
        profile = np.linspace(-0.9, 0.9, 31)
        lines = []
        for f in face:
            P, N = nominal.evaluate(np.full(31, f), profile)
            lines.append((P + N, N))

        def run(inst=inst, lines=lines) -> None:
            for k, (c0, a) in enumerate(lines):
                for _ in inst.scan_samples(k, c0, a):
                    pass

        seconds = best_of(run)
        n = 17 * 31
        rows.append(f"| {name} | 17 × 31 | {seconds * 1e3:.0f} | {n / seconds:,.0f} |")
    return rows


def wear_rows(design: Design) -> list[str]:
    rows = []
    f, p = np.meshgrid(np.linspace(-1, 1, 201), np.linspace(-1, 1, 201), indexing="ij")
    weights = {}
    for side in ("concave", "convex"):
        _, _, pf, pp = nominal_flank(design, member="gear", side=side).evaluate(
            f, p, derivatives=True)
        weights[side] = np.linalg.norm(np.cross(pf, pp), axis=-1)
    for name, scenario in SCENARIOS.items():
        for side in ("concave", "convex"):
            dev = scenario.deviation(0, side)
            label = dev.label(f, p)
            area = label.mean() * 100
            flank_area = (weights[side] * label).sum() / weights[side].sum() * 100
            peak = max(0.0, -dev.depth(f, p).min()) * 1e3
            rows.append(f"| {name} | {scenario.km:.0f} | {side} | {area:.1f} | "
                        f"{flank_area:.1f} | {peak:.2f} | {len(dev.pits.face)} |")
    return rows


def main() -> None:
    design = example_design()
    lines = [
        "# Simulator benchmark",
        "",
        f"Design: {design.source}; Python {platform.python_version()}, numpy {np.__version__}, "
        f"{platform.machine()}, {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} at "
        "start (timings are best of 3, 1 for 50 000). Probe radius 1 mm, approach normals "
        "tilted ~3° at random.",
        "",
        "## Exact ball contacts (simulator.probe.touch, vectorized Newton)",
        "",
        "| flank | scenario | targets | time ms | points/s | converged % "
        "| max distance of c from the approach line, mm |",
        "|---|---|---|---|---|---|---|",
        *probe_rows(design),
        "",
        "## Instrument scans (SimInstrument.scan_line, timing off, σ = 0.3 µm)",
        "",
        "| scenario | plan | time ms | points/s |",
        "|---|---|---|---|",
        *scan_rows(design),
        "",
        "## Scenario wear (seed 0; worn = deeper than 1 µm)",
        "",
        "| scenario | km | flank | worn % of (face, profile) square | worn % of gear flank area "
        "| peak depth µm | pits |",
        "|---|---|---|---|---|---|---|",
        *wear_rows(design),
        "",
    ]
    text = "\n".join(lines)
    print(text)
    OUT.parent.mkdir(parents=True, exist_ok=True)
    write_text(OUT, text, "benchmark table")


if __name__ == "__main__":
    main()
