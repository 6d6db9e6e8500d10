"""Signals during a run: Ctrl-C (SIGINT), SIGTERM and SIGHUP each ask the engine to stop after
the current line the first time, and to abort at once (the instrument too) the second time."""

from __future__ import annotations

import signal
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType

from toothscan.acquisition.engine import RunEngine

SIGNALS = {  # signal -> (reason of the stop, reason of the abort)
    signal.SIGINT: ("stopped by the operator (Ctrl-C)", "aborted by the operator (Ctrl-C twice)"),
    signal.SIGTERM: ("stopped by SIGTERM", "aborted by a second SIGTERM"),
    signal.SIGHUP: ("stopped by SIGHUP (the terminal closed)", "aborted by a second SIGHUP"),
}


def _say(text: str) -> None:
    """A note on stderr, which may be gone (SIGHUP: the terminal closed)."""
    try:
        sys.stderr.write(text)
        sys.stderr.flush()
    except (OSError, ValueError):
        pass


@contextmanager
def ctrl_c_stops(engine: RunEngine) -> Iterator[None]:
    """While active, the first SIGINT, SIGTERM or SIGHUP calls ``engine.request_stop`` and the
    second ``engine.abort``."""
    signals = 0

    def handler(signum: int, frame: FrameType | None) -> None:
        nonlocal signals
        signals += 1
        stop, abort = SIGNALS[signal.Signals(signum)]
        if signals == 1:
            again = "Ctrl-C" if signum == signal.SIGINT else "the signal"
            _say(f"\ntoothscan: stopping after the current line ({again} again to abort now)\n")
            engine.request_stop(stop)
        else:
            _say("\ntoothscan: aborting\n")
            engine.abort(abort, in_thread=True)

    previous = {sig: signal.signal(sig, handler) for sig in SIGNALS}
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)
