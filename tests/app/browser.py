"""Headless Chromium for the report tests, from the command line only (no DevTools client:
that would be a new dependency). ``render`` loads a page with a check script appended and
returns what the script found, the console messages Chromium logged, and a screenshot.

Chromium runs as the machine notes require: headless, no sandbox (the tests run as root),
no GPU, no QUIC, no first-run, background networking, component updates or sync, and a new
empty profile directory each time; every call has a deadline.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

import pytest

FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync"]
WINDOW = (1280, 2400)
TIMEOUT_S = 120

# Appended to a copy of the page: after load, every image's state, the page's width and
# every table's extent, as JSON in a <pre id="toothscan-check">.
CHECK = """<script>
window.addEventListener("load", () => {
  const root = document.documentElement;
  const out = {
    width: root.clientWidth, scrollWidth: root.scrollWidth,
    images: Array.from(document.images).map(i => ({src: i.getAttribute("src"),
      ok: i.complete && i.naturalWidth > 0, width: i.naturalWidth})),
    tables: Array.from(document.querySelectorAll("table")).map(t => {
      const r = t.getBoundingClientRect();
      return {left: r.left, right: r.right, width: r.width, scrollWidth: t.scrollWidth};
    }),
  };
  const pre = document.createElement("pre");
  pre.id = "toothscan-check";
  pre.textContent = JSON.stringify(out);
  document.body.appendChild(pre);
});
</script>"""


@dataclass
class Rendered:
    check: dict
    console: list[str]
    dom: str
    screenshot: Path


def chromium() -> str:
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        pytest.skip("needs headless Chromium (Debian package chromium; .ci/run installs it)")
    return exe


def _run(args: list[str], profile: Path) -> subprocess.CompletedProcess:
    profile.mkdir(parents=True, exist_ok=False)
    return subprocess.run([chromium(), *FLAGS, f"--user-data-dir={profile}", *args],
                          capture_output=True, text=True, timeout=TIMEOUT_S)


def render(page: Path, work: Path) -> Rendered:
    """Load ``page`` (a report.html) with the check script; screenshot it into ``work``."""
    probe = page.with_name("browser-check.html")
    probe.write_text(page.read_text().replace("</body>", CHECK + "</body>"))
    size = f"--window-size={WINDOW[0]},{WINDOW[1]}"
    done = _run(["--enable-logging=stderr", "--v=0", "--virtual-time-budget=10000", size,
                 "--dump-dom", probe.as_uri()], work / "profile-dom")
    assert done.returncode == 0, done.stderr[-2000:]
    found = re.search(r'<pre id="toothscan-check">(.*?)</pre>', done.stdout, re.S)
    assert found, "the check script did not run:\n" + done.stderr[-2000:]
    console = [line for line in done.stderr.splitlines() if ":CONSOLE" in line]
    dom = done.stdout
    shot = work / "report.png"
    done = _run([size, "--hide-scrollbars", f"--screenshot={shot}", page.as_uri()],
                work / "profile-shot")
    assert done.returncode == 0 and shot.exists(), done.stderr[-2000:]
    probe.unlink()
    return Rendered(json.loads(found.group(1).replace("&quot;", '"').replace("&amp;", "&")),
                    console, dom, shot)
