"""The corpus of bad inputs of the robustness suite, generated from good files.

Each :class:`Case` makes its input in a test's directory and says how to run it: the command
line, the exit code and what the one line on stderr must name. The generators mutate the
example design, a plan, an exported JSONL and an exported CSV key by key and value by value,
and add the files, paths, URLs, options and stores a careless or hostile user could give.
"""

from __future__ import annotations

import json
import os
import sqlite3
import tomllib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tests.robustness.helpers import ROOT

DESIGN = ROOT / "examples" / "hypoid-6x37.toml"


@dataclass
class Env:
    """What a case may use: its directory, the good store, the example files."""

    tmp: Path
    db: Path
    design: Path
    plan: Path
    csv: Path
    jsonl: Path
    run_id: str


@dataclass(frozen=True)
class Run:
    """How to run a case: arguments, the exit code, what the message must name; ``isolated``
    runs it in a subprocess with a deadline (a command that would serve for ever if it
    wrongly accepted its input, such as ``simulate``)."""

    args: list[str]
    code: int = 2
    needles: tuple[str, ...] = ()
    isolated: bool = False


@dataclass(frozen=True)
class Case:
    name: str
    make: Callable[[Env], Run]


# ---- designs -----------------------------------------------------------------------------

DESIGN_KEYS = [
    "pair.shaft_angle_deg", "pair.offset_mm", "gear.teeth", "gear.face_width_mm",
    "gear.pitch_angle_deg", "gear.face_angle_deg", "gear.root_angle_deg",
    "gear.outer_cone_distance_mm", "gear.mean_spiral_angle_deg", "gear.outer_pitch_diameter_mm",
    "gear.convex.cutter_point_radius_mm", "gear.convex.blade_angle_deg",
    "gear.convex.radial_setting_mm", "gear.convex.cradle_angle_deg",
    "gear.convex.machine_root_angle_deg", "gear.convex.machine_center_to_back_mm",
    "gear.convex.sliding_base_mm", "pinion.teeth", "pinion.face_width_mm",
    "pinion.concave.ratio_of_roll_cradle_per_work",
]
DESIGN_VALUES: list[tuple[str, Any]] = [
    ("text", "abc"), ("nan", float("nan")), ("inf", float("inf")), ("huge", 1e300),
    ("minus_huge", -1e300), ("bool", True), ("list", [1, 2]), ("table", {"x": 1}),
]


def _set(data: dict[str, Any], path: str, value: Any) -> None:
    keys = path.split(".")
    for key in keys[:-1]:
        data = data[key]
    data[keys[-1]] = value


def _design_with(path: str, value: Any) -> Callable[[Env], Run]:
    def make(env: Env) -> Run:
        from toothscan.geometry.design import to_toml

        raw = tomllib.loads(DESIGN.read_text())
        _set(raw, path, value)
        out = env.tmp / "design.toml"
        out.write_text(to_toml(raw))
        return Run(["design", "check", str(out)], 2, (str(out),))
    return make


def _design_file(content: bytes | None, *, command: str = "check") -> Callable[[Env], Run]:
    def make(env: Env) -> Run:
        out = env.tmp / "design.toml"
        if content is not None:
            out.write_bytes(content)
        args = (["design", "check", str(out)] if command == "check" else
                ["plan", str(out), "-o", str(env.tmp / "p.json")])
        return Run(args, 2, (str(out),))
    return make


def _design_sparse(env: Env) -> Run:
    out = env.tmp / "design.toml"
    with out.open("wb") as fh:
        fh.truncate(60 * 1024 * 1024)
    return Run(["design", "check", str(out)], 2, (str(out), "MB"))


def design_cases() -> Iterator[Case]:
    for key in DESIGN_KEYS:
        for label, value in DESIGN_VALUES:
            yield Case(f"design-{key}-{label}", _design_with(key, value))
    text = DESIGN.read_bytes()
    files = {
        "not-toml": b"[gear\nteeth = 3", "empty": b"", "binary": os.urandom(512) + b"\0",
        "utf16": DESIGN.read_text().encode("utf-16"), "latin1": "h = 'é'".encode("latin-1"),
        "nested": b"a = " + b"[" * 100_000 + b"]" * 100_000,
        "nested-tables": b"x = " + b"{a = " * 50_000 + b"1" + b"}" * 50_000,
        "missing-pair": text.replace(b"[pair]", b"[pairs]"),
        "unknown-key": text.replace(b"[pair]", b"[pair]\nshaft_angel_deg = 90"),
        "tiny-shaft": text.replace(b"shaft_angle_deg = 90.0", b"shaft_angle_deg = 1e-300"),
        "far-offset": text.replace(b"offset_mm = -31.75", b"offset_mm = 1e12"),
        "many-teeth": text.replace(b"teeth = 37", b"teeth = 100000000000000000"),
    }
    for label, content in files.items():
        yield Case(f"design-file-{label}", _design_file(content))
        yield Case(f"design-plan-{label}", _design_file(content, command="plan"))
    yield Case("design-file-missing", _design_file(None))
    yield Case("design-file-sparse-60MB", _design_sparse)

    def derive_blank(env: Env) -> Run:
        out = env.tmp / "blank.toml"
        out.write_text("[pair]\nshaft_angle_deg = 'x'\n")
        return Run(["design", "derive", str(out), "-o", str(env.tmp / "d.toml")], 2, (str(out),))
    yield Case("design-derive-bad-blank", derive_blank)


# ---- plans -------------------------------------------------------------------------------

PLAN_EDITS: list[tuple[str, str, Any]] = [
    ("version", "2", 2), ("version", "text", "1"), ("kind", "other", "spiral"),
    ("kind", "formula", "=HYPERLINK(1)"), ("member", "other", "wheel"), ("flank", "other", "up"),
    ("probe_radius", "zero", 0), ("probe_radius", "negative", -1.0),
    ("probe_radius", "text", "big"),
    ("probe_radius", "huge", 1e6), ("probe_radius", "bool", True),
    ("design_hash", "object", {"a": 1}), ("design_hash", "formula", "=cmd"),
    ("teeth", "int", 5), ("teeth", "huge", [10**17]), ("teeth", "text", ["abc"]),
    ("teeth", "negative", [-1]), ("gear_pair.gear_teeth", "zero", 0),
    ("gear_pair.gear_teeth", "huge", 10**17), ("gear_pair.gear_teeth", "float", 37.5),
    ("gear_pair.gear_axis", "not-unit", [0, 0, 2]), ("gear_pair.gear_axis", "short", [0, 1]),
    ("gear_pair.pinion_axis_point", "nan", [0, "nan", 0]),
    ("gear_pair.pinion_speed_ratio", "text", "x"), ("lines", "empty", []),
    ("lines", "object", {}), ("lines.0.id", "huge", 2**70), ("lines.0.id", "negative", -1),
    ("lines.0.id", "text", "a"), ("lines.0.id", "duplicate", 1), ("lines.0.tooth", "text", "abc"),
    ("lines.0.tooth", "huge", 10**9), ("lines.0.flank", "formula", "=HYPERLINK(\"x\")"),
    ("lines.0.flank", "both", "both"), ("lines.0.role", "other", "decoration"),
    ("lines.0.psi", "text", "x"), ("lines.0.targets", "empty", []),
    ("lines.0.targets", "object", {"a": 1}), ("lines.0.targets.0.point", "far", [1e6, 0, 0]),
    ("lines.0.targets.0.point", "huge-int", [10**400, 0, 0]),
    ("lines.0.targets.0.normal", "zero", [0, 0, 0]),
    ("lines.0.targets.0.normal", "long", [0, 0, 5]),
    ("lines.0.targets.0.probe_centre", "off", [0, 0, 0]),
    ("lines.0.targets.0.face", "outside", 7.0), ("lines.0.targets.0.profile", "text", "x"),
    ("lines.0.targets.0", "list", [1, 2, 3]),
]


def _edit(data: Any, path: str, value: Any) -> None:
    keys = [int(k) if k.isdigit() else k for k in path.split(".")]
    for key in keys[:-1]:
        data = data[key]
    data[keys[-1]] = value


def _plan_with(path: str, value: Any) -> Callable[[Env], Run]:
    def make(env: Env) -> Run:
        data = json.loads(env.plan.read_text())
        _edit(data, path, value)
        out = env.tmp / "plan.json"
        out.write_text(json.dumps(data))
        return Run(["scan", "--plan", str(out), "--instrument", "sim://?accel=0", "--db",
                    str(env.db)], 2, (str(out),))
    return make


def _plan_file(content: bytes | None) -> Callable[[Env], Run]:
    def make(env: Env) -> Run:
        out = env.tmp / "plan.json"
        if content is not None:
            out.write_bytes(content)
        return Run(["scan", "--plan", str(out), "--instrument", "sim://?accel=0", "--db",
                    str(env.db)], 2, (str(out),))
    return make


def plan_cases() -> Iterator[Case]:
    for path, label, value in PLAN_EDITS:
        yield Case(f"plan-{path}-{label}", _plan_with(path, value))
    files = {"not-json": b"{", "empty": b"", "binary": b"\0\1\2\xff" * 100,
             "utf16": '{"version": 1}'.encode("utf-16"), "array": b"[]", "null": b"null",
             "nested": b"[" * 200_000 + b"]" * 200_000}
    for label, content in files.items():
        yield Case(f"plan-file-{label}", _plan_file(content))
    yield Case("plan-file-missing", _plan_file(None))


# ---- JSONL imports -----------------------------------------------------------------------

JSONL_EDITS: list[tuple[str, str, str, Any]] = [  # document, key, label, value
    ("start", "part", "list", ["P-1"]), ("start", "part", "nested", {"a": {"b": 1}}),
    ("start", "part", "formula-long", {"serial": "=" * 300}),
    ("start", "time", "text", "yesterday"), ("start", "time", "huge", 1e300),
    ("start", "time", "negative", -5.0), ("start", "time", "bool", True),
    ("start", "operator", "object", {"name": "x"}), ("start", "operator", "control", "a\x00b"),
    ("start", "probe_radius", "text", "big"), ("start", "probe_radius", "nan", "NaN"),
    ("start", "probe_radius", "other", 2.0), ("start", "probe_radius", "zero", 0),
    ("start", "instrument", "list", [1]), ("start", "instrument", "nested", {"a": [1]}),
    ("start", "design_hash", "number", 5), ("start", "run_id", "empty", ""),
    ("start", "run_id", "slash", "../../x"), ("start", "run_id", "number", 5),
    ("start", "plan", "text", "plan"), ("start", "plan", "broken", {"version": 1}),
    ("line_start", "line_id", "unknown", 99), ("line_start", "line_id", "huge", 2**70),
    ("line_start", "line_id", "negative", -1), ("line_start", "tooth", "other", 3),
    ("line_start", "flank", "formula", "=HYPERLINK(\"x\")"),
    ("line_start", "n_targets", "other", 7), ("line_start", "n_targets", "zero", 0),
    ("line_start", "attempt", "zero", 0), ("line_start", "attempt", "text", "1"),
    ("samples", "index", "big", [99999]), ("samples", "index", "negative", [-1]),
    ("samples", "index", "out-of-line", [6]), ("samples", "index", "huge", [2**70]),
    ("samples", "index", "float", [0.5]), ("samples", "seq", "huge", [2**70]),
    ("samples", "seq", "negative", [-3]), ("samples", "seq", "text", ["a"]),
    ("samples", "xyz", "far", [[1000.0, 0.0, 0.0]]), ("samples", "xyz", "short", [[1.0, 2.0]]),
    ("samples", "xyz", "nan", [["nan", 0, 0]]), ("samples", "xyz", "huge", [[1e300, 0, 0]]),
    ("samples", "line_id", "unknown", 99), ("samples", "attempt", "other", 5),
    ("line_end", "n_samples", "other", 5), ("line_end", "n_samples", "negative", -1),
    ("line_end", "line_id", "other", 3), ("fault", "kind", "object", {"a": 1}),
    ("fault", "detail", "long", "x" * 5000), ("fault", "line_id", "unknown", 77),
    ("stop", "n_lines", "huge", 999999), ("stop", "n_lines", "negative", -5),
    ("stop", "n_samples", "huge", 999999), ("stop", "n_samples", "negative", -5),
    ("stop", "exit_status", "other", "great"), ("stop", "reason", "list", ["a"]),
]


FRESH = "20200101T000000-f00d"
"""The run id forged files carry, so they are not refused as a run the store holds."""


def _jsonl_lines(env: Env) -> list[dict[str, Any]]:
    records = [json.loads(line) for line in env.jsonl.read_text().splitlines()]
    for record in records:
        record["doc"]["run_id"] = FRESH
    return records


def _first_of(records: list[dict[str, Any]], name: str) -> int:
    return next(k for k, r in enumerate(records) if r["name"] == name)


def _jsonl_with(name: str, key: str, value: Any) -> Callable[[Env], Run]:
    def make(env: Env) -> Run:
        records = _jsonl_lines(env)
        if name == "fault":  # the good run has no fault: add one after the first line_end
            k = _first_of(records, "line_end") + 1
            records.insert(k, {"name": "fault", "doc": {
                "run_id": records[0]["doc"]["run_id"], "line_id": 0, "kind": "timeout",
                "command": "scan_line", "detail": "", "action": "retry", "time": 1.8e9}})
        k = _first_of(records, name)
        doc = records[k]["doc"]
        if name == "samples" and key in ("index", "seq", "xyz"):
            for other in ("index", "seq", "xyz"):  # one sample, so the lengths agree
                doc[other] = doc[other][:1]
        doc[key] = value
        out = env.tmp / "run.jsonl"
        out.write_text("\n".join(json.dumps(r) for r in records) + "\n")
        return Run(["import", str(out), "--db", str(env.db)], 2, (f"{out}:{k + 1}:",))
    return make


def _jsonl_text(transform: Callable[[str], str | bytes], label: str) -> Callable[[Env], Run]:
    def make(env: Env) -> Run:
        out = env.tmp / "run.jsonl"
        text = env.jsonl.read_text()
        content = transform(text if label == "already-stored" else
                            text.replace(env.run_id, FRESH))
        if isinstance(content, bytes):
            out.write_bytes(content)
        else:
            out.write_text(content)
        return Run(["import", str(out), "--db", str(env.db)], 2, (str(out),))
    return make


def _jsonl_sparse(env: Env) -> Run:
    out = env.tmp / "run.jsonl"
    with out.open("wb") as fh:
        fh.truncate(600 * 1024 * 1024)
    return Run(["import", str(out), "--db", str(env.db)], 2, (str(out), "MB"))


def jsonl_cases() -> Iterator[Case]:
    for name, key, label, value in JSONL_EDITS:
        yield Case(f"jsonl-{name}-{key}-{label}", _jsonl_with(name, key, value))
    texts: dict[str, Callable[[str], str | bytes]] = {
        "truncated": lambda t: t[: len(t) // 2],
        "no-start": lambda t: "\n".join(t.splitlines()[1:]),
        "two-runs": lambda t: t + t.replace(FRESH, "20200101T000000-f00e"),
        "nested": lambda t: "[" * 100_000 + "]" * 100_000 + "\n",
        "not-object": lambda t: "[1, 2]\n" + t,
        "extra-key": lambda t: t.replace('{"name":', '{"x":1,"name":', 1),
        "unknown-name": lambda t: t.replace('"name":"stop"', '"name":"halt"'),
        "utf16": lambda t: t.encode("utf-16"), "binary": lambda t: b"\xff\xfe\0\0" * 64,
        "empty": lambda t: "", "already-stored": lambda t: t,
        "long-line": lambda t: '{"name":"start","doc":"' + "x" * (17 * 1024 * 1024) + '"}\n',
        "no-plan": lambda t: t.replace(t.split('"plan":')[1].split(',"design_hash"')[0],
                                       "null", 1),
    }
    for label, transform in texts.items():
        yield Case(f"jsonl-file-{label}", _jsonl_text(transform, label))
    yield Case("jsonl-file-sparse-600MB", _jsonl_sparse)


# ---- CSV ---------------------------------------------------------------------------------

CSV_CELLS: list[tuple[str, str, str]] = [  # column, label, value (in data row 3)
    ("x", "text", "abc"), ("x", "nan", "nan"), ("x", "inf", "inf"), ("x", "empty", ""),
    ("z", "huge-int", "1" * 400), ("line", "negative", "-1"), ("line", "huge", str(2**70)),
    ("line", "float", "0.5"), ("line", "big-float", "1e300"), ("index", "big", "70000"),
    ("index", "text", "x"), ("seq", "huge", str(2**70)), ("seq", "negative", "-4"),
    ("tooth", "huge", "100000"), ("flank", "formula", "=HYPERLINK(\"x\")"),
    ("flank", "other", "left"), ("nx", "long", "5"), ("nx", "text", "?"),
    ("role", "formula", "=1+1"), ("role", "other", "check"),
]
CSV_HEADER_LINES = [  # (key, label, value) of a '# key,value' line
    ("probe_radius", "text", "one"), ("probe_radius", "zero", "0"),
    ("probe_radius", "huge", "1e9"), ("probe_radius", "nan", "nan"),
    ("units", "inch", "in"), ("member", "other", "ring"), ("design_hash", "text", "xyz!"),
    ("tooth", "negative", "-1"), ("flank", "other", "left"),
]


def _split(text: str) -> tuple[list[str], list[str]]:
    """The '#' lines of a points CSV and the rest (column header first)."""
    rows = text.splitlines()
    k = next(i for i, r in enumerate(rows) if not r.startswith("#"))
    return rows[:k], rows[k:]


def _csv_with(column: str, value: str, command: str) -> Callable[[Env], Run]:
    def make(env: Env) -> Run:
        meta, rows = _split(env.csv.read_text())
        header = rows[0].split(",")
        cells = rows[3].split(",")
        cells[header.index(column)] = value
        rows[3] = ",".join(cells)
        out = env.tmp / "points.csv"
        out.write_text("\n".join(meta + rows) + "\n")
        return _csv_run(env, out, command, (f"{out}:",))
    return make


def _csv_header_line(key: str, value: str, command: str) -> Callable[[Env], Run]:
    def make(env: Env) -> Run:
        meta, rows = _split(env.csv.read_text())
        meta = [m for m in meta if not m.startswith(f"# {key},")] + [f"# {key},{value}"]
        out = env.tmp / "points.csv"
        out.write_text("\n".join(meta + rows) + "\n")
        return _csv_run(env, out, command, (f"{out}:", f"# {key}"))
    return make


def _on_rows(fn: Callable[[list[str]], list[str]]) -> Callable[[str], str]:
    """A transform of the column header and data rows that keeps the '#' lines."""
    def transform(text: str) -> str:
        meta, rows = _split(text)
        return "\n".join(meta + fn(rows)) + "\n"
    return transform


def _csv_run(env: Env, out: Path, command: str, needles: tuple[str, ...]) -> Run:
    if command == "import":
        return Run(["import", str(out), "--db", str(env.db), "--probe-radius", "1"], 2, needles)
    return Run(["reconstruct", str(out), "--probe-radius", "1", "-o", str(env.tmp / "out")],
               2, needles)


def _csv_text(transform: Callable[[str], str | bytes], command: str) -> Callable[[Env], Run]:
    def make(env: Env) -> Run:
        out = env.tmp / "points.csv"
        content = transform(env.csv.read_text())
        if isinstance(content, bytes):
            out.write_bytes(content)
        else:
            out.write_text(content)
        return _csv_run(env, out, command, (str(out),))
    return make


def _normals_scaled(text: str, factor: float) -> str:
    meta, lines = _split(text)
    rows = [r.split(",") for r in lines]
    k = rows[0].index("nx")
    for r in rows[1:]:
        r[k:k + 3] = [repr(float(v) * factor) for v in r[k:k + 3]]
    return "\n".join(meta + [",".join(r) for r in rows]) + "\n"


def csv_cases() -> Iterator[Case]:
    for command in ("import", "reconstruct"):
        for column, label, value in CSV_CELLS:
            yield Case(f"csv-{command}-{column}-{label}", _csv_with(column, value, command))
        for key, label, value in CSV_HEADER_LINES:
            yield Case(f"csv-{command}-header-{key}-{label}",
                       _csv_header_line(key, value, command))
        texts: dict[str, Callable[[str], str | bytes]] = {
            "semicolons": lambda t: t.replace(",", ";"),
            "bom-semicolons": lambda t: "\ufeff" + t.replace(",", ";"),
            "tabs": lambda t: t.replace(",", "\t"), "utf16": lambda t: t.encode("utf-16"),
            "binary": lambda t: os.urandom(256) + b"\0" * 16, "empty": lambda t: "",
            "header-only": _on_rows(lambda rows: rows[:1]),
            "missing-z": lambda t: t.replace(",z,", ",zz,", 1),
            "half-normals": lambda t: t.replace(",nz", ",n_z", 1),
            "short-row": lambda t: t + "1,2\n",
            "field-200k": lambda t: t + "0,0," + "1" * 200_000 + ",0,0\n",
            "nul": lambda t: t.replace("\n", "\0\n", 3),
            "duplicate-rows": _on_rows(lambda rows: rows + rows[1:3]),
            "lines-reversed": _on_rows(lambda rows: rows[:1] + rows[:0:-1]),
            "normals-5": lambda t: _normals_scaled(t, 5.0),
            "normals-0": lambda t: _normals_scaled(t, 0.0),
        }
        for label, transform in texts.items():
            yield Case(f"csv-{command}-file-{label}", _csv_text(transform, command))


# ---- URLs, options, output paths, stores -------------------------------------------------

URLS = [
    "no-scheme", "ftp://host/x", "serial://relative/tty", "serial:///dev/nonexistent-tty",
    "socket://127.0.0.1:0", "socket://127.0.0.1:99999", "socket://:7000",
    "socket://127.0.0.1:1?timeout=0.05&retries=0", "modbus+tcp://127.0.0.1:abc",
    "modbus+tcp://127.0.0.1:1?timeout=0.05&retries=0", "modbus+tcp://h:1?unit=300",
    "modbus+rtu://relative", "modbus+rtu:///dev/x?parity=Q", "serial:///dev/x?baud=abc",
    "serial:///dev/x?timeout=-1", "serial:///dev/x?line_timeout=0",
    "serial:///dev/x?motion_timeout=1e9", "serial:///dev/x?retries=1e9",
    "modbus+tcp://h:1?line_timeout=x", "sim://?scenario=nope", "sim://?seed=-1",
    "sim://?accel=-1", "sim://?design=/nonexistent.toml", "sim://?faults=alarm=2",
    "sim://?probe_radius=nan", "serial:///dev/x?a=1&&b", "sim://?unknown=1",
]


def _url_case(url: str, command: str) -> Callable[[Env], Run]:
    def make(env: Env) -> Run:
        if command == "instrument":
            return Run(["instrument", url, "status"], 2, ())
        return Run(["scan", "--plan", str(env.plan), "--instrument", url, "--db", str(env.db)],
                   2, ())
    return make


OPTIONS: list[tuple[str, list[str]]] = [
    ("import-radius-nan", ["import", "{csv}", "--db", "{db}", "--probe-radius", "nan"]),
    ("import-radius-inf", ["import", "{csv}", "--db", "{db}", "--probe-radius", "inf"]),
    ("import-radius-negative", ["import", "{csv}", "--db", "{db}", "--probe-radius", "-1"]),
    ("import-radius-huge", ["import", "{csv}", "--db", "{db}", "--probe-radius", "1e9"]),
    ("import-radius-not-the-files", ["import", "{csv}", "--db", "{db}", "--probe-radius", "2"]),
    ("reconstruct-radius-nan", ["reconstruct", "{csv}", "--probe-radius", "nan", "-o", "{tmp}/o"]),
    ("reconstruct-tolerance", ["reconstruct", "{csv}", "--probe-radius", "1", "--tolerance",
                               "-1", "-o", "{tmp}/o"]),
    ("plan-lines-huge", ["plan", "{design}", "--lines", "1000000000", "-o", "{tmp}/p.json"]),
    ("plan-points-one", ["plan", "{design}", "--points", "1", "-o", "{tmp}/p.json"]),
    ("plan-teeth-huge", ["plan", "{design}", "--teeth", "0-99999999999", "-o", "{tmp}/p.json"]),
    ("plan-teeth-text", ["plan", "{design}", "--teeth", "a-b", "-o", "{tmp}/p.json"]),
    ("plan-radius-nan", ["plan", "{design}", "--probe-radius", "nan", "-o", "{tmp}/p.json"]),
    ("plan-size", ["plan", "{design}", "--lines", "60000", "--points", "60000", "-o",
                   "{tmp}/p.json"]),
    ("plan-margin", ["plan", "{design}", "--face-margin", "2", "-o", "{tmp}/p.json"]),
    ("plan-pinion-contact", ["plan", "{design}", "--member", "pinion", "-o", "{tmp}/p.json"]),
    ("scan-tooth", ["scan", "--plan", "{plan}", "--instrument", "sim://?accel=0", "--db", "{db}",
                    "--tooth", "999"]),
    ("show-unknown", ["show", "nope", "--db", "{db}"]),
    ("show-ambiguous", ["show", "", "--db", "{db}"]),
    ("export-unknown", ["export", "nope", "--db", "{db}", "--format", "csv", "-o", "{tmp}/x"]),
    ("resume-complete", ["resume", "{run}", "--db", "{db}", "--instrument", "sim://?accel=0"]),
    ("reprocess-tooth", ["reprocess", "{run}", "--db", "{db}", "--tooth", "9", "-o", "{tmp}/o"]),
    ("report-flank", ["report", "{run}", "--db", "{db}", "--flank", "concave", "-o", "{tmp}/o"]),
    ("reprocess-design", ["reprocess", "{run}", "--db", "{db}", "--design", "{tmp}/none.toml",
                          "-o", "{tmp}/o"]),
    ("simulate-nothing", ["simulate", "--design", "{design}"]),
    ("simulate-remote", ["simulate", "--design", "{design}", "--modbus-tcp", "0.0.0.0:0"]),
    ("simulate-remote-v6", ["simulate", "--design", "{design}", "--modbus-tcp", "[::]:0"]),
    ("simulate-serial-remote", ["simulate", "--design", "{design}", "--serial",
                                "socket://0.0.0.0:0"]),
    ("simulate-bad-endpoint", ["simulate", "--design", "{design}", "--serial", "tcp:1"]),
    ("simulate-faults", ["simulate", "--design", "{design}", "--serial", "pty", "--faults",
                         "corrupt=7"]),
    ("demo-onto-a-file", ["demo", "-o", "{csv}"]),
    ("demo-onto-the-store", ["demo", "-o", "{db}"]),
    ("demo-scenario", ["demo", "--scenario", "rusty", "-o", "{tmp}/d"]),
    ("runs-no-db", ["runs"]),
    ("unknown-command", ["frobnicate"]),
    ("unknown-option", ["runs", "--db", "{db}", "--colour"]),
]


def _option_case(args: list[str]) -> Callable[[Env], Run]:
    def make(env: Env) -> Run:
        values = {"csv": env.csv, "db": env.db, "tmp": env.tmp, "design": env.design,
                  "plan": env.plan, "run": env.run_id}
        return Run([a.format(**values) for a in args], 2, (), isolated=args[0] == "simulate")
    return make


# output paths: (label, command builder, path builder, expected needle)
def _outputs() -> Iterator[tuple[str, Callable[[Env, str], list[str]]]]:
    yield "design-derive", lambda e, o: ["design", "derive",
                                         str(ROOT / "examples" / "hypoid-6x37.blank.toml"),
                                         "-o", o]
    yield "plan", lambda e, o: ["plan", str(e.design), "--lines", "3", "--points", "4", "-o", o]
    yield "plan-plot", lambda e, o: ["plan", str(e.design), "--lines", "3", "--points", "4",
                                     "-o", str(e.tmp / "ok.json"), "--plot", o]
    yield "export-csv", lambda e, o: ["export", e.run_id, "--db", str(e.db), "--format", "csv",
                                      "-o", o]
    yield "export-jsonl", lambda e, o: ["export", e.run_id, "--db", str(e.db), "--format",
                                        "jsonl", "-o", o]
    yield "scan-jsonl", lambda e, o: ["scan", "--plan", str(e.plan), "--instrument",
                                      "sim://?accel=0", "--db", str(e.db), "--jsonl", o]


def _file_targets(env: Env) -> dict[str, str]:
    other = env.tmp / "other.db"
    with sqlite3.connect(other) as con:
        con.execute("CREATE TABLE t (x)")
    return {"missing-dir": str(env.tmp / "no" / "such" / "f"), "directory": str(env.tmp),
            "dev-full": "/dev/full", "the-store": str(env.db), "store-wal": f"{env.db}-wal",
            "other-sqlite": str(other), "empty": ""}


def _output_case(build: Callable[[Env, str], list[str]], target: str) -> Callable[[Env], Run]:
    def make(env: Env) -> Run:
        path = _file_targets(env)[target]
        return Run(build(env, path), 2, (path,) if path else ())
    return make


def _dir_output_case(command: str, target: str) -> Callable[[Env], Run]:
    def make(env: Env) -> Run:
        paths = {"a-file": str(env.csv), "the-store": str(env.db), "dev-full": "/dev/full"}
        path = paths[target]
        if command == "reconstruct":
            return Run(["reconstruct", str(env.csv), "--probe-radius", "1", "-o", path], 2,
                       (path,))
        return Run([command, env.run_id, "--db", str(env.db), "-o", path], 2, (path,))
    return make


def _store_case(kind: str) -> Callable[[Env], Run]:
    def make(env: Env) -> Run:
        db = env.tmp / "bad.db"
        if kind == "garbage":
            db.write_bytes(b"not a database at all" * 100)
        elif kind == "other-sqlite":
            with sqlite3.connect(db) as con:
                con.execute("CREATE TABLE t (x)")
        elif kind == "version":
            db.write_bytes(env.db.read_bytes())
            with sqlite3.connect(db) as con:
                con.execute("PRAGMA user_version=9")
        elif kind == "truncated":
            db.write_bytes(env.db.read_bytes()[:5000])
        elif kind == "directory":
            db.mkdir()
        elif kind == "missing":
            pass
        return Run(["runs", "--db", str(db)], 2, (str(db),))
    return make


def misc_cases() -> Iterator[Case]:
    for url in URLS:
        for command in ("instrument", "scan"):
            yield Case(f"url-{command}-{url}", _url_case(url, command))
    for label, args in OPTIONS:
        yield Case(f"option-{label}", _option_case(args))
    for label, build in _outputs():
        for target in ("missing-dir", "directory", "dev-full", "the-store", "store-wal",
                       "other-sqlite", "empty"):
            yield Case(f"output-{label}-{target}", _output_case(build, target))
    for command in ("reprocess", "report", "reconstruct"):
        for target in ("a-file", "the-store", "dev-full"):
            yield Case(f"output-{command}-{target}", _dir_output_case(command, target))
    for kind in ("garbage", "other-sqlite", "version", "truncated", "directory", "missing"):
        yield Case(f"store-{kind}", _store_case(kind))


def all_cases() -> list[Case]:
    return [*design_cases(), *plan_cases(), *jsonl_cases(), *csv_cases(), *misc_cases()]
