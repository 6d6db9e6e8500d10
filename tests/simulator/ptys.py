"""Counting this process's pseudo-terminal file descriptors (for release checks)."""

from __future__ import annotations

import os


def ptys_held() -> int:
    """Pseudo-terminal fds (masters via /dev/ptmx, slaves /dev/pts/N) this process holds."""
    held = 0
    for fd in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue
        held += target == "/dev/ptmx" or target.startswith("/dev/pts/")
    return held
