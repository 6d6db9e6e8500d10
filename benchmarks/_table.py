"""Shared helpers for benchmarks: time a call, print a table and save it under benchmarks/out."""

from __future__ import annotations

import platform
import time
from collections.abc import Callable
from pathlib import Path

from toothscan.geometry.files import write_text

OUT = Path(__file__).resolve().parent / "out"


def best_of(fn: Callable[[], object], repeat: int = 3) -> float:
    """Best wall time of ``repeat`` calls, s."""
    best = float("inf")
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def machine() -> str:
    return f"{platform.machine()}, {platform.python_implementation()} {platform.python_version()}"


def write_table(name: str, title: str, header: list[str], rows: list[list[str]]) -> str:
    """Print a markdown table and save it to benchmarks/out/NAME.md; returns the text."""
    lines = [f"## {title}", "", f"machine: {machine()}", "",
             "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    text = "\n".join(lines) + "\n"
    print(text)
    OUT.mkdir(exist_ok=True)
    write_text(OUT / f"{name}.md", text, "benchmark table")
    return text
