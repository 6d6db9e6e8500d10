"""Where a resumed run starts: its committed lines and the next attempt number of each line."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class ResumeState:
    """Lines already committed, the next attempt number per line, and the committed samples."""

    done: frozenset[int] = frozenset()
    next_attempt: dict[int, int] = field(default_factory=dict)
    n_samples: int = 0

    @classmethod
    def from_attempts(cls, attempts: Iterable[dict[str, Any]]) -> ResumeState:
        """From a stored run's attempts (``StoreReader.run(...)["attempts"]``)."""
        done: set[int] = set()
        next_attempt: dict[int, int] = {}
        n_samples = 0
        for a in attempts:
            line_id = a["line_id"]
            next_attempt[line_id] = max(next_attempt.get(line_id, 1), a["attempt"] + 1)
            if a["status"] == "committed":
                done.add(line_id)
                n_samples += a["samples"]
        return cls(frozenset(done), next_attempt, n_samples)
