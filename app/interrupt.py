"""Ctrl-C during a run: the first asks to stop after the current line, the second aborts."""

from __future__ import annotations

import signal
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType

from toothscan.acquisition.engine import RunEngine


@contextmanager
def ctrl_c_stops(engine: RunEngine) -> Iterator[None]:
    """While active, SIGINT #1 calls ``engine.request_stop`` and SIGINT #2 ``engine.abort``."""
    presses = 0

    def handler(signum: int, frame: FrameType | None) -> None:
        nonlocal presses
        presses += 1
        if presses == 1:
            sys.stderr.write("\ntoothscan: stopping after the current line "
                             "(Ctrl-C again to abort now)\n")
            engine.request_stop("stopped by the operator (Ctrl-C)")
        else:
            sys.stderr.write("\ntoothscan: aborting\n")
            engine.abort("aborted by the operator (Ctrl-C twice)", in_thread=True)

    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
