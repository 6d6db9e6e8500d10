"""toothscan.geometry.files: atomic writes and the output-path checks every command uses."""

from __future__ import annotations

import os
import sqlite3

import pytest

from toothscan.geometry.errors import BadInput
from toothscan.geometry.files import (
    atomic_write,
    check_input,
    check_output,
    output_dir,
    protect,
    unprotect,
    write_text,
)


def test_a_failing_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    target = tmp_path / "out.txt"
    target.write_text("old")
    with pytest.raises(RuntimeError), atomic_write(target, "test file") as fh:
        fh.write("new, half written")
        raise RuntimeError("disk gone")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["out.txt"]


def test_a_complete_write_replaces_the_file_and_keeps_its_mode_and_its_symlink(tmp_path):
    real = tmp_path / "real.txt"
    real.write_text("old")
    os.chmod(real, 0o640)
    link = tmp_path / "link.txt"
    link.symlink_to(real)
    write_text(link, "new", "test file")
    assert link.is_symlink() and real.read_text() == "new"
    assert real.stat().st_mode & 0o777 == 0o640


@pytest.mark.parametrize("case", ["directory", "device", "missing-dir", "sqlite", "wal",
                                  "protected", "empty"])
def test_outputs_that_are_refused(tmp_path, case):
    db = tmp_path / "store.db"
    with sqlite3.connect(db) as con:
        con.execute("CREATE TABLE t (x)")
    path = {"directory": tmp_path, "device": "/dev/null", "missing-dir": tmp_path / "a" / "b",
            "sqlite": db, "wal": f"{db}-wal", "protected": tmp_path / "open.db",
            "empty": ""}[case]
    if case == "protected":
        protect(path)
    try:
        with pytest.raises(BadInput) as err:
            check_output(path, "thing")
    finally:
        unprotect(tmp_path / "open.db")
    assert "\n" not in str(err.value) and str(path) in str(err.value)


def test_output_dir_checks_without_creating_and_refuses_a_file(tmp_path):
    target = tmp_path / "a" / "b"
    assert output_dir(target, create=False) == target and not target.exists()
    assert output_dir(target).is_dir()
    (tmp_path / "f").write_text("x")
    with pytest.raises(BadInput, match="is a file"):
        output_dir(tmp_path / "f")


def test_inputs_over_the_cap_are_refused_before_they_are_read(tmp_path):
    big = tmp_path / "big.toml"
    with big.open("wb") as fh:
        fh.truncate(3 << 20)
    with pytest.raises(BadInput, match="3 MB is more than the 1 MB"):
        check_input(big, "design", 1 << 20)
    with pytest.raises(BadInput, match="no such file"):
        check_input(tmp_path / "none", "design")
    with pytest.raises(BadInput, match="is a directory"):
        check_input(tmp_path, "design")
