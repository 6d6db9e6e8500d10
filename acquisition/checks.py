"""Checks of the document stream (docs/run-store.md, "Validation"): every document the store
records, live or imported, is checked before anything of it is committed.

:func:`check_document` checks one document on its own: its keys, the type and range of every
field. :class:`RunChecks` checks a document against the run it belongs to: line ids and target
counts of the plan (or of the declared lines of a run without plan), target indices, the
distance of each sample from its target, attempt numbers, and the counts of a ``stop``.
Failures are ValueError with a one-line message (the import names file and line).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from toothscan.acquisition.documents import EXIT_STATUSES, REQUIRED
from toothscan.geometry.limits import (
    MAX_LINE_ID,
    MAX_LINE_TARGETS,
    MAX_PLAN_TARGETS,
    MAX_PROBE_RADIUS,
    MAX_TEETH,
)

if TYPE_CHECKING:
    import numpy as np

MAX_SAMPLE_DISTANCE = 5.0
"""mm: a sample farther than this from its probe-centre target is refused (the probe searches
2 mm before and beyond a target; anything farther is not a measurement of that target)."""
MAX_TIME = 4102444800.0
"""Times are seconds since the Unix epoch up to 2100-01-01."""
MAX_COORD = 10000.0
"""mm: largest |coordinate| of a sample."""
MAX_TEXT = 4000
"""Characters of a free text field (reasons, fault details)."""
MAX_NAME = 200
"""Characters of a name (operator, part fields, instrument fields)."""
MAX_ATTEMPT = 1_000_000
MAX_FIELDS = 64
_RUN_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9._:-]{0,63}")
_HASH = re.compile(r"[0-9a-f]{0,64}")
_CONTROL = re.compile(r"[\x00-\x08\x0b-\x1f\x7f]")
FLANKS = ("concave", "convex", "")
MEMBERS = ("gear", "pinion", "")
ROLES = ("measure", "validation")

_INTS = {  # key -> (lo, hi) of the integer fields
    "line_id": (0, MAX_LINE_ID),
    "attempt": (1, MAX_ATTEMPT),
    "n_targets": (1, MAX_LINE_TARGETS),
    "tooth": (0, MAX_TEETH - 1),
    "n_lines": (0, MAX_PLAN_TARGETS),
}


def _fail(name: str, key: str, value: Any, expected: str) -> ValueError:
    text = repr(value)
    text = text if len(text) <= 60 else text[:57] + "..."
    return ValueError(f"{name} document: {key} = {text}: expected {expected}")


def is_int(value: Any) -> bool:
    """A Python or numpy integer, not a bool."""
    import numpy as np

    return isinstance(value, int | np.integer) and not isinstance(value, bool)


def _number(value: Any) -> float | None:
    """The value as a finite float, or None."""
    import numpy as np

    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        return None
    try:
        out = float(value)
    except OverflowError:
        return None
    return out if math.isfinite(out) else None


def _text(name: str, key: str, value: Any, limit: int, pattern: re.Pattern | None = None
          ) -> None:
    if not isinstance(value, str) or len(value) > limit or _CONTROL.search(value):
        raise _fail(name, key, value, f"text of at most {limit} characters")
    if pattern is not None and not pattern.fullmatch(value):
        raise _fail(name, key, value, f"text matching {pattern.pattern}")


def _flat_object(name: str, key: str, value: Any) -> None:
    """A JSON object of at most MAX_FIELDS names, each with a text, number, bool or null."""
    if not isinstance(value, dict) or len(value) > MAX_FIELDS:
        raise _fail(name, key, value, f"an object of at most {MAX_FIELDS} fields")
    for k, v in value.items():
        _text(name, f"{key} field name", k, MAX_NAME)
        if isinstance(v, str):
            _text(name, f"{key}.{k}", v, MAX_NAME)
        elif v is not None and not isinstance(v, bool) and _number(v) is None:
            raise _fail(name, f"{key}.{k}", v, "text, a finite number, true/false or null")


def check_document(name: Any, doc: Any) -> None:
    """Raise ValueError (one line) unless ``(name, doc)`` is a well-formed document."""
    if name not in REQUIRED:
        raise ValueError(f"unknown document name {str(name)[:40]!r}")
    if not isinstance(doc, dict):
        raise ValueError(f"{name} document is not an object")
    missing = [key for key in REQUIRED[name] if key not in doc]
    if missing:
        raise ValueError(f"{name} document lacks {', '.join(missing)}")
    _text(name, "run_id", doc["run_id"], 64, _RUN_ID)
    if "time" in doc:
        t = _number(doc["time"])
        if t is None or not 0.0 <= t <= MAX_TIME:
            raise _fail(name, "time", doc["time"], "seconds since 1970 (before 2100)")
    for key, (lo, hi) in _INTS.items():
        if key not in REQUIRED[name] or (key == "line_id" and name == "fault"
                                         and doc[key] is None):
            continue
        if not is_int(doc[key]) or not lo <= doc[key] <= hi:
            raise _fail(name, key, doc[key], f"an integer {lo}..{hi}")
    _CHECKS[name](name, doc)


def _check_start(name: str, doc: dict[str, Any]) -> None:
    if doc["plan"] is not None and not isinstance(doc["plan"], dict):
        raise _fail(name, "plan", doc["plan"], "a plan object or null")
    _text(name, "design_hash", doc["design_hash"], 64, _HASH)
    _flat_object(name, "instrument", doc["instrument"])
    _text(name, "operator", doc["operator"], MAX_NAME)
    _flat_object(name, "part", doc["part"])
    if doc.get("member", "") not in MEMBERS:
        raise _fail(name, "member", doc["member"], "'gear', 'pinion' or ''")
    radius = _number(doc["probe_radius"])
    if radius is None or not 0.0 < radius <= MAX_PROBE_RADIUS:
        raise _fail(name, "probe_radius", doc["probe_radius"],
                    f"a number of mm in (0, {MAX_PROBE_RADIUS:g}]")


def _check_line_start(name: str, doc: dict[str, Any]) -> None:
    if doc["flank"] not in FLANKS:
        raise _fail(name, "flank", doc["flank"], "'concave', 'convex' or ''")


def _check_samples(name: str, doc: dict[str, Any]) -> None:
    import numpy as np

    arrays = {}
    for key, kinds in (("seq", "iu"), ("index", "iu"), ("xyz", "iuf")):
        try:
            a = np.asarray(doc[key])
        except (TypeError, ValueError, OverflowError):
            a = np.zeros(0, dtype=object)
        if a.dtype.kind not in kinds or a.ndim != (2 if key == "xyz" else 1) or (
                key == "xyz" and a.shape[1:] != (3,)):
            raise _fail(name, key, doc[key], "an array of integers" if key != "xyz"
                        else "an array of [x, y, z] numbers")
        arrays[key] = a
    seq, index, xyz = arrays["seq"], arrays["index"], arrays["xyz"]
    if not len(seq) == len(index) == len(xyz) or not 1 <= len(seq) <= MAX_LINE_TARGETS:
        raise ValueError(f"{name} document: seq, index and xyz must hold the same number "
                         f"(1..{MAX_LINE_TARGETS}) of samples")
    if seq.dtype.kind == "u" and seq.max() > np.iinfo(np.int64).max or seq.min() < 0:
        raise _fail(name, "seq", int(seq.max() if seq.min() >= 0 else seq.min()),
                    "sequence numbers 0..2**63-1")
    if index.min() < 0 or index.max() >= MAX_LINE_TARGETS:
        bad = index.min() if index.min() < 0 else index.max()
        raise _fail(name, "index", int(bad), f"target indices 0..{MAX_LINE_TARGETS - 1}")
    if not np.isfinite(xyz).all() or np.abs(xyz).max() > MAX_COORD:
        raise ValueError(f"{name} document: xyz holds a value that is not a finite number of "
                         f"mm within ±{MAX_COORD:g}")


def _check_line_end(name: str, doc: dict[str, Any]) -> None:
    if not is_int(doc["n_samples"]) or not 0 <= doc["n_samples"] <= MAX_LINE_TARGETS:
        raise _fail(name, "n_samples", doc["n_samples"], f"an integer 0..{MAX_LINE_TARGETS}")


def _check_fault(name: str, doc: dict[str, Any]) -> None:
    for key in ("kind", "command", "detail", "action"):
        _text(name, key, doc[key], MAX_TEXT)


def _check_stop(name: str, doc: dict[str, Any]) -> None:
    if doc["exit_status"] not in EXIT_STATUSES:
        raise _fail(name, "exit_status", doc["exit_status"], ", ".join(EXIT_STATUSES))
    _text(name, "reason", doc["reason"], MAX_TEXT)
    if not is_int(doc["n_samples"]) or not 0 <= doc["n_samples"] <= MAX_PLAN_TARGETS:
        raise _fail(name, "n_samples", doc["n_samples"], f"an integer 0..{MAX_PLAN_TARGETS}")


_CHECKS = {"start": _check_start, "line_start": _check_line_start, "samples": _check_samples,
           "line_end": _check_line_end, "fault": _check_fault, "stop": _check_stop}


@dataclass
class PlannedLine:
    """What a run knows of one of its lines: target count, tooth, flank and (with a plan) the
    probe-centre targets (n, 3)."""

    n_targets: int
    tooth: int
    flank: str
    centres: np.ndarray | None = None


@dataclass
class RunChecks:
    """The references of one run's documents: see the module docstring.

    ``lines`` (line id -> :class:`PlannedLine`), ``attempts`` (line id -> attempt numbers
    used) and ``committed`` (line id -> committed samples) start from the store's record of the
    run when it is resumed.
    """

    run_id: str
    lines: dict[int, PlannedLine] = field(default_factory=dict)
    attempts: dict[int, set[int]] = field(default_factory=dict)
    committed: dict[int, int] = field(default_factory=dict)
    open: tuple[int, int] | None = None
    last_index: int = -1
    count: int = 0

    @classmethod
    def from_start(cls, doc: dict[str, Any]) -> RunChecks:
        """The checks of a run from its ``start`` (its plan validated in full)."""
        from toothscan.geometry.plan import plan_of

        checks = cls(doc["run_id"])
        if doc["plan"] is not None:
            plan = plan_of(doc["plan"], where="start document: plan")
            if abs(plan.probe_radius - float(doc["probe_radius"])) > 1e-9:
                raise ValueError(f"start document: probe_radius {doc['probe_radius']} is not "
                                 f"the plan's {plan.probe_radius}")
            if doc.get("member") and doc["member"] != plan.member:
                raise ValueError(f"start document: member {doc['member']!r} is not the plan's "
                                 f"{plan.member!r}")
            checks.lines = {line.id: PlannedLine(len(line), line.tooth, line.flank,
                                                 line.probe_centres) for line in plan.lines}
        return checks

    def declare(self, lines: dict[int, PlannedLine]) -> None:
        """The lines of a run without plan (a CSV import)."""
        self.lines.update(lines)

    def check(self, name: str, doc: dict[str, Any]) -> None:
        getattr(self, f"_{name}", lambda doc: None)(doc)

    def _line(self, doc: dict[str, Any], what: str) -> PlannedLine:
        line = self.lines.get(doc["line_id"])
        if line is None:
            raise ValueError(f"{what} document: line {doc['line_id']} is not a line of run "
                             f"{self.run_id}")
        return line

    def _line_start(self, doc: dict[str, Any]) -> None:
        line = self._line(doc, "line_start")
        if (doc["n_targets"], doc["tooth"]) != (line.n_targets, line.tooth) or (
                line.flank and doc["flank"] != line.flank):
            raise ValueError(f"line_start document: line {doc['line_id']} has {line.n_targets} "
                             f"targets on tooth {line.tooth} {line.flank or ''}, not "
                             f"{doc['n_targets']} on tooth {doc['tooth']} {doc['flank']}")
        used = self.attempts.setdefault(doc["line_id"], set())
        if doc["attempt"] in used:
            raise ValueError(f"line_start document: attempt {doc['attempt']} of line "
                             f"{doc['line_id']} was started before")
        used.add(doc["attempt"])
        self.open, self.last_index, self.count = (doc["line_id"], doc["attempt"]), -1, 0

    def _current(self, doc: dict[str, Any], what: str) -> PlannedLine:
        if self.open != (doc["line_id"], doc["attempt"]):
            raise ValueError(f"{what} document: line {doc['line_id']} attempt "
                             f"{doc['attempt']} was not started")
        return self.lines[doc["line_id"]]

    def _samples(self, doc: dict[str, Any]) -> None:
        import numpy as np

        line = self._current(doc, "samples")
        index = np.asarray(doc["index"], dtype=np.int64)
        if index[0] <= self.last_index or (len(index) > 1 and (np.diff(index) <= 0).any()) \
                or index[-1] >= line.n_targets:
            raise ValueError(f"samples document: target indices {int(index[0])}.."
                             f"{int(index[-1])} do not continue line {doc['line_id']} of "
                             f"{line.n_targets} targets after index {self.last_index}")
        if line.centres is not None:
            far = np.linalg.norm(np.asarray(doc["xyz"], dtype=float) - line.centres[index],
                                 axis=1)
            k = int(np.argmax(far))
            if far[k] > MAX_SAMPLE_DISTANCE:
                raise ValueError(f"samples document: sample of target {int(index[k])} of line "
                                 f"{doc['line_id']} lies {far[k]:.3f} mm from its target "
                                 f"(at most {MAX_SAMPLE_DISTANCE:g} mm)")
        self.last_index = int(index[-1])
        self.count += len(index)

    def _line_end(self, doc: dict[str, Any]) -> None:
        self._current(doc, "line_end")
        if doc["n_samples"] != self.count:
            raise ValueError(f"line_end document: line {doc['line_id']} attempt "
                             f"{doc['attempt']} ends with n_samples={doc['n_samples']} but "
                             f"{self.count} were received")
        self.committed[doc["line_id"]] = self.count
        self.open = None

    def _fault(self, doc: dict[str, Any]) -> None:
        if doc["line_id"] is not None:
            self._line(doc, "fault")

    def _stop(self, doc: dict[str, Any]) -> None:
        lines, samples = len(self.committed), sum(self.committed.values())
        if (doc["n_lines"], doc["n_samples"]) != (lines, samples):
            raise ValueError(f"stop document: n_lines={doc['n_lines']}, "
                             f"n_samples={doc['n_samples']}, but the run has {lines} lines "
                             f"and {samples} samples committed")
        self.open = None
