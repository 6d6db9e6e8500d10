"""Validation of QIF documents against the official QIF 3.0 schema with xmllint (Debian
libxml2-utils; .ci/run installs it). The schema is the read-only copy beside the
repository (``../shared/qif/``, see its README) or the one ``TOOTHSCAN_QIF_SCHEMA`` names."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCHEMA = Path(os.environ.get("TOOTHSCAN_QIF_SCHEMA", ROOT.parent / "shared" / "qif" / "schema"
                             / "QIFApplications" / "QIFDocument.xsd"))


def validate(*documents: Path) -> str:
    """Validate the documents; fails the test with xmllint's messages if any is invalid."""
    xmllint = shutil.which("xmllint")
    if xmllint is None or not SCHEMA.exists():
        pytest.skip(f"needs xmllint (libxml2-utils) and the QIF schema at {SCHEMA}")
    done = subprocess.run([xmllint, "--noout", "--schema", str(SCHEMA), *map(str, documents)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stderr
