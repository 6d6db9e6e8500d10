"""The report in a real browser (headless Chromium): no console message, every image loads,
no table wider than the page; and the numbers the browser shows are summary.json's."""

from __future__ import annotations

import json
from html.parser import HTMLParser

import pytest

from tests.app.browser import render
from toothscan.cli import run

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def reports(sim_runs, tmp_path_factory):
    """Two reports: the new gear's two flanks with a 15 x 15 grid (the widest tables), and
    the worn flank's."""
    out = tmp_path_factory.mktemp("reports")
    assert run(["report", sim_runs.new_both, "--db", str(sim_runs.db), "-o", str(out / "new"),
                "--tolerance", sim_runs.tolerance, "--grid", "15x15"]) == 0
    assert run(["report", sim_runs.severe, "--db", str(sim_runs.db), "-o",
                str(out / "severe"), "--tolerance", sim_runs.tolerance]) == 3
    return out


@pytest.mark.parametrize("name", ["new", "severe"])
def test_the_report_renders_cleanly(reports, tmp_path, name):
    shown = render(reports / name / "report.html", tmp_path)
    check = shown.check
    assert shown.console == [], shown.console
    assert check["images"] and all(i["ok"] for i in check["images"]), check["images"]
    assert check["scrollWidth"] <= check["width"], "the page scrolls sideways"
    for table in check["tables"]:
        assert table["left"] >= 0 and table["right"] <= check["width"], table
        assert table["scrollWidth"] <= table["width"] + 1, table
    assert shown.screenshot.stat().st_size > 10_000
    print(f"screenshot: {shown.screenshot}")


class _Cells(HTMLParser):
    """Text of every element with data-summary, keyed by (data-flank, data-summary)."""

    def __init__(self) -> None:
        super().__init__()
        self.cells: dict[tuple[str, str], str] = {}
        self._open: tuple[str, str] | None = None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if "data-summary" in a:
            self._open = (a.get("data-flank", ""), a["data-summary"])
            self.cells[self._open] = ""

    def handle_data(self, data):
        if self._open is not None:
            self.cells[self._open] += data

    def handle_endtag(self, tag):
        self._open = None


def _value(summary: dict, key: str):
    node = summary
    for part in key.split("."):
        node = node[int(part)] if isinstance(node, list) else node[part]
    return node


def test_the_numbers_shown_are_the_summary(reports, tmp_path):
    shown = render(reports / "new" / "report.html", tmp_path)
    parser = _Cells()
    parser.feed(shown.dom)  # the page as the browser built it
    cells = parser.cells
    assert len(cells) >= 2 * (6 + 225)
    for (folder, key), text in cells.items():
        summary = json.loads((reports / "new" / folder / "summary.json").read_text())
        value = _value(summary, key)
        if key == "area_ratio":
            assert text == f"{100 * value:.1f} %"
        elif value is None:
            assert text == "—", key
        else:
            digits = 1 if key.startswith("topography") else 2
            assert float(text) == pytest.approx(value, abs=0.51 * 10 ** -digits), (key, text)
