"""``toothscan reconstruct``: outputs, and bad input -> one line on stderr, exit code 2."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from toothscan.cli import main
from toothscan.reconstruct.scan import read_points_csv

HEADER = "line,index,x,y,z,nx,ny,nz"


def _write(path: Path, scan) -> Path:
    lines = [HEADER]
    ln = scan.line_ids[scan.line_of_point()]
    for k, j, c, n in zip(ln, scan.index, scan.centres, scan.normals, strict=True):
        lines.append(f"{k},{j},{c[0]:.7f},{c[1]:.7f},{c[2]:.7f},{n[0]:.9f},{n[1]:.9f},"
                     f"{n[2]:.9f}")
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture(scope="module")
def csvs(tmp_path_factory, worn):
    d = tmp_path_factory.mktemp("csv")
    f, p = worn.lines(9, 13)
    build = worn.scan(f, p, 1.0, sigma=3e-4, seed=1)
    fv, pv = worn.lines(2, 13, face=(-0.5, 0.5))
    val = worn.scan(fv + 0.05, pv, 1.0, sigma=3e-4, seed=2)
    return _write(d / "points.csv", build), _write(d / "val.csv", val), build


def _run(capsys, *args: str) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as exc:
        main(list(args))
    out = capsys.readouterr()
    return exc.value.code, out.out, out.err


def test_reconstruct_writes_outputs(csvs, tmp_path, capsys):
    points, val, _ = csvs
    try:
        main(["reconstruct", str(points), "--probe-radius", "1.0", "--validation", str(val),
              "-o", str(tmp_path / "out")])
    except SystemExit as exc:
        assert exc.code in (0, None)
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["toothscan"]["mean_normal_um"] < summary["baseline"]["mean_normal_um"]
    assert "normal error at validation" in capsys.readouterr().out


def test_csv_roundtrip(csvs):
    points, _, build = csvs
    back = read_points_csv(points)
    assert np.abs(back.centres - build.centres).max() < 1e-7
    assert np.array_equal(back.offsets, build.offsets)


def _bad(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "bad.csv"
    p.write_text(text)
    return p


def _edit(points: Path, fn) -> str:
    rows = points.read_text().splitlines()
    return "\n".join(fn(rows)) + "\n"


CASES = {
    "three lines": (lambda r: [x for x in r if not x.startswith(("3,", "4,", "5,", "6,",
                                                                  "7,", "8,"))],
                    "3 lines, at least 4 needed"),
    "short line": (lambda r: [x for x in r if not (x.startswith("2,") and
                                                  int(x.split(",")[1]) > 2)],
                   "has 3 points, at least 4 needed"),
    "nan": (lambda r: r[:5] + [r[5].replace(r[5].split(",")[4], "nan", 1)] + r[6:],
            ":6:5: z is not a finite number"),
    "text": (lambda r: r[:5] + [r[5].replace(r[5].split(",")[2], "abc", 1)] + r[6:],
             ":6:3: x is not a number ('abc')"),
    "duplicate": (lambda r: r[:6] + [r[5].replace(",4,", ",5,", 1)] + r[7:],
                  "duplicated point"),
    "lines out of order": (lambda r: [r[0]] + r[14:27] + r[1:14] + r[27:],
                           "out of order"),
    "points out of order": (lambda r: r[:3] + [r[4], r[3]] + r[5:], "out of order in line"),
    "missing column": (lambda r: [",".join(x.split(",")[:3] + x.split(",")[4:]) for x in r],
                       "missing column 'y'"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_input_exits_2_with_one_line(csvs, tmp_path, capsys, case):
    points, _, _ = csvs
    fn, message = CASES[case]
    bad = _bad(tmp_path, _edit(points, fn))
    code, _, err = _run(capsys, "reconstruct", str(bad), "--probe-radius", "1.0",
                        "-o", str(tmp_path / "out"))
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and message in err
    assert "Traceback" not in err


def test_probe_radius_that_does_not_fit(csvs, tmp_path, capsys):
    points, _, _ = csvs
    code, _, err = _run(capsys, "reconstruct", str(points), "--probe-radius", "-1",
                        "-o", str(tmp_path / "o"))
    assert code == 2 and "--probe-radius" in err and len(err.strip().splitlines()) == 1


def test_console_script_exit_code(csvs, tmp_path):
    bad = _bad(tmp_path, "line,index,x,y\n0,0,1,2\n")
    proc = subprocess.run([sys.executable, "-m", "toothscan.cli", "reconstruct", str(bad),
                           "--probe-radius", "1", "-o", str(tmp_path / "o")],
                          capture_output=True, text=True, cwd=Path(__file__).parents[2])
    assert proc.returncode == 2
    assert proc.stderr.strip() == f"toothscan: error: {bad}:1:1: missing column 'z' " \
                                  "(need line,index,x,y,z)"
