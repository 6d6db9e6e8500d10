"""A hostile instrument: the serial protocol over TCP, answering from docs/serial-protocol.md,
with hooks that misbehave (malformed but CRC-valid frames, samples far from their targets,
floods of repeated or foreign frames, done replies that lie about the sequence range).

It measures perfectly: each sample is its probe-centre target, so everything but the hook's
mischief is a clean scan.
"""

from __future__ import annotations

import socket
import threading
from collections import Counter
from collections.abc import Callable

import numpy as np

from toothscan.drivers import serial_codec as sc

Hook = Callable[["HostileInstrument", int, int, np.ndarray, int], list[bytes] | None]
"""hook(instrument, tag, line_id, targets (m, 3), attempt) -> the frames to send for this
ScanLine instead of a clean scan (None: scan cleanly). ``send_forever`` in the list repeats
the frame before it until the client goes away."""

FOREVER = b"<forever>"


def frame(tag: int, body: str) -> bytes:
    return sc.encode_frame(tag, body)


class HostileInstrument:
    """One client at a time on 127.0.0.1:PORT (``url``); ``scan_hook`` chooses the mischief."""

    def __init__(self, scan_hook: Hook | None = None, radius: float = 1.0) -> None:
        self.scan_hook = scan_hook
        self.radius = radius
        self.seq = 100
        self.attempts: Counter[int] = Counter()
        self.targets: dict[int, np.ndarray] = {}
        self.commands: list[str] = []
        self._listener = socket.create_server(("127.0.0.1", 0))
        self._listener.settimeout(0.1)
        self.port = self._listener.getsockname()[1]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        return f"socket://127.0.0.1:{self.port}"

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self._listener.close()

    def __enter__(self) -> HostileInstrument:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- serving -------------------------------------------------------------------------

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._listener.accept()
            except OSError:
                continue
            with conn:
                conn.settimeout(0.1)
                try:
                    self._talk(conn)
                except OSError:
                    pass

    def _talk(self, conn: socket.socket) -> None:
        buf = b""
        while not self._stop.is_set():
            try:
                chunk = conn.recv(65536)
            except TimeoutError:
                continue
            if not chunk:
                return
            buf += chunk
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                sent = b""
                for out in self._answer(sc.decode_frame(line)):
                    if out is FOREVER:  # repeat what was sent before it, until the end
                        self._repeat(conn, sent)
                        return
                    conn.sendall(out)
                    sent = out

    def _repeat(self, conn: socket.socket, data: bytes) -> None:
        block = data * 64
        while not self._stop.is_set():
            conn.sendall(block)

    def _answer(self, f: sc.Frame) -> list[bytes]:
        name, args = sc.parse_call(f.body)
        self.commands.append(name)
        t = f.tag
        done = [frame(t, "&"), frame(t, "%")]
        if name == "Identify":
            return [frame(t, "&"), frame(t, sc.call("# Identity", "hostile", "1", "toothscan-"
                                                    "serial/1", "H-1", self.radius)),
                    frame(t, "%")]
        if name == "Status":
            return [frame(t, "&"), frame(t, sc.call("# Status", "idle", 1, self.radius, 0, "",
                                                    0.0, 0.0, 0.0)), frame(t, "%")]
        if name == "LoadTargets":
            line_id, first, total = (int(a) for a in args[:3])
            centres, _ = sc.unpack_targets(sc.arg_b64(args[3], "targets", 24))
            have = self.targets.get(line_id)
            if have is None or len(have) != total:
                have = self.targets[line_id] = np.zeros((total, 3))
            have[first:first + len(centres)] = centres
            return done
        if name == "ScanLine":
            line_id = int(args[0])
            self.attempts[line_id] += 1
            targets = self.targets[line_id]
            hooked = self.scan_hook and self.scan_hook(self, t, line_id, targets,
                                                       self.attempts[line_id])
            return hooked if hooked is not None else self.clean_scan(t, line_id, targets)
        return done  # Sync, Home, SetProbe, Abort, Resend, LineStatus: nothing to tell

    def clean_scan(self, tag: int, line_id: int, targets: np.ndarray,
                   offset: float = 0.0) -> list[bytes]:
        """Acknowledge, sample frames (each sample its target, + offset mm in x), done."""
        m = len(targets)
        seq = self.seq + np.arange(m)
        self.seq += m
        xyz = targets + np.array([offset, 0.0, 0.0])
        out = [frame(tag, "&")]
        for k in range(0, m, sc.MAX_SAMPLES_PER_FRAME):
            s = slice(k, k + sc.MAX_SAMPLES_PER_FRAME)
            out.append(frame(tag, sc.samples_body(seq[s], np.arange(m)[s], xyz[s])))
        out.append(frame(tag, "% " + sc.call("Line", line_id, "done", m, int(seq[0]),
                                               int(seq[-1]))))
        return out
