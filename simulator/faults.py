"""Seeded fault injection for the simulated instrument.

A :class:`FaultConfig` holds one rate per fault kind (probability per draw, in [0, 1]) and one
numpy Generator per kind, seeded from ``(seed, kind index)``, so the decisions of one kind do not
depend on how often another kind is drawn. Who draws what:

- transport faults, drawn by the protocol servers per reply: ``corrupt`` (a corrupted byte),
  ``drop`` (no reply), ``delay`` (reply held back ``delay_s`` seconds), ``disconnect`` (the
  connection is closed);
- instrument faults, drawn by :class:`simulator.instrument.SimInstrument` per sample:
  ``alarm`` (an overtravel or probe-collision alarm), ``stuck`` (stuck probe) and ``miss``
  (no contact: the surface was not found, as where a part has a burr or a chip).

Every fault that fires is counted in :attr:`FaultConfig.fired`. Each kind can be switched off
and on again (:meth:`FaultConfig.enable`) without changing its rate; a switched-off kind draws
nothing, so its stream resumes where it stopped.
"""

from __future__ import annotations

import math
import threading
from collections import Counter

import numpy as np

from toothscan.geometry.errors import BadInput

KINDS: tuple[str, ...] = ("corrupt", "drop", "delay", "disconnect", "alarm", "stuck", "miss")
TRANSPORT_KINDS: tuple[str, ...] = ("corrupt", "drop", "delay", "disconnect")
INSTRUMENT_KINDS: tuple[str, ...] = ("alarm", "stuck", "miss")
DEFAULT_DELAY_S = 0.5


class FaultConfig:
    """Seeded fault rates (probability per draw) with one Generator per kind; thread-safe."""

    def __init__(
        self,
        rates: dict[str, float] | None = None,
        seed: int = 0,
        delay_s: float = DEFAULT_DELAY_S,
    ) -> None:
        rates = dict(rates or {})
        for kind, rate in rates.items():
            _check_rate(kind, rate, f"{kind}={rate!r}")
        _check_delay(delay_s, f"delay_s={delay_s!r}")
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise BadInput(f"fault seed {seed!r}: expected an integer >= 0")
        self.rates: dict[str, float] = {kind: float(rates.get(kind, 0.0)) for kind in KINDS}
        self.seed = seed
        self.delay_s = float(delay_s)
        self.fired: Counter[str] = Counter()
        self.drawn: Counter[str] = Counter()
        self._enabled = dict.fromkeys(KINDS, True)
        self._rngs = {kind: np.random.default_rng([seed, i]) for i, kind in enumerate(KINDS)}
        self._lock = threading.Lock()

    @classmethod
    def parse(cls, text: str, seed: int = 0) -> FaultConfig:
        """Parse ``"corrupt=1e-3,drop=1e-3,delay=0.01,delay_s=0.2"`` (empty or ``none``: no faults).

        Keys are the fault kinds (rate per draw in [0, 1]) and ``delay_s`` (seconds, >= 0).
        Raises BadInput naming the offending item.
        """
        rates: dict[str, float] = {}
        delay_s = DEFAULT_DELAY_S
        text = text.strip()
        if text.lower() in ("", "none"):
            return cls(rates, seed=seed, delay_s=delay_s)
        for item in (x.strip() for x in text.split(",")):
            key, sep, raw = item.partition("=")
            key, where = key.strip(), f"faults: {item!r}"
            if not sep:
                raise BadInput(f"{where}: expected KIND=RATE")
            if key != "delay_s" and key not in KINDS:
                allowed = ", ".join((*KINDS, "delay_s"))
                raise BadInput(f"{where}: unknown fault {key!r} (one of {allowed})")
            try:
                value = float(raw)
            except ValueError:
                raise BadInput(f"{where}: {raw.strip()!r} is not a number") from None
            if key == "delay_s":
                _check_delay(value, where)
                delay_s = value
            else:
                _check_rate(key, value, where)
                rates[key] = value
        return cls(rates, seed=seed, delay_s=delay_s)

    def enable(self, kind: str, on: bool = True) -> None:
        """Switch one fault kind on or off (its rate is kept)."""
        self._kind(kind)
        with self._lock:
            self._enabled[kind] = bool(on)

    def active(self, kind: str) -> bool:
        """True if ``kind`` is switched on and has a non-zero rate."""
        self._kind(kind)
        return self._enabled[kind] and self.rates[kind] > 0.0

    def draw(self, kind: str) -> bool:
        """One seeded decision for ``kind``: True with probability ``rates[kind]``."""
        return bool(self.draw_many(kind, 1)[0])

    def draw_many(self, kind: str, n: int) -> np.ndarray:
        """``n`` seeded decisions for ``kind`` (bool array); same stream as ``n`` calls of draw."""
        self._kind(kind)
        with self._lock:
            if not self.active(kind):
                return np.zeros(n, dtype=bool)
            hits = self._rngs[kind].random(n) < self.rates[kind]
            self.drawn[kind] += n
            self.fired[kind] += int(hits.sum())
        return hits

    def choice(self, kind: str, n: int) -> int:
        """A seeded integer in [0, n) from the stream of ``kind`` (e.g. which byte to corrupt)."""
        self._kind(kind)
        with self._lock:
            return int(self._rngs[kind].integers(n))

    def to_string(self) -> str:
        """The non-zero rates in :meth:`parse` syntax."""
        items = [f"{kind}={rate:g}" for kind, rate in self.rates.items() if rate > 0.0]
        if self.rates["delay"] > 0.0:
            items.append(f"delay_s={self.delay_s:g}")
        return ",".join(items) or "none"

    def __repr__(self) -> str:
        return f"FaultConfig({self.to_string()!r}, seed={self.seed})"

    @staticmethod
    def _kind(kind: str) -> None:
        if kind not in KINDS:
            raise KeyError(f"unknown fault kind {kind!r} (one of {', '.join(KINDS)})")


def _check_rate(kind: str, rate: object, where: str) -> None:
    if kind not in KINDS:
        raise BadInput(f"{where}: unknown fault {kind!r} (one of {', '.join(KINDS)})")
    if (
        isinstance(rate, bool)
        or not isinstance(rate, int | float)
        or not math.isfinite(rate)
        or not 0.0 <= rate <= 1.0
    ):
        raise BadInput(f"{where}: rate must be a number in [0, 1]")


def _check_delay(delay_s: object, where: str) -> None:
    if (
        isinstance(delay_s, bool)
        or not isinstance(delay_s, int | float)
        or not math.isfinite(delay_s)
        or delay_s < 0.0
    ):
        raise BadInput(f"{where}: delay_s must be a finite number of seconds >= 0")
