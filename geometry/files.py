"""Files toothscan reads and writes: input size caps, checked output paths, atomic writes.

Every package that writes a file (plans, designs, exports, reconstruction outputs, reports)
writes it through :func:`atomic_write` (or :func:`write_text` / :func:`write_bytes` /
:func:`atomic_path`): the data goes to a temporary file in the target's directory, is flushed
to disk, and is renamed over the target only when complete, so a failure (disk full, a
signal, an exception) leaves the old file or nothing, never a truncated one.

Output paths are checked before anything is written (:func:`check_output`): a directory, a
device (``/dev/full``), a missing or unwritable directory, an open run store (registered with
:func:`protect`) or any SQLite database is refused with one line naming the path. Failures
are :class:`~toothscan.geometry.errors.BadInput`.

This module lives in ``geometry/`` because every package may import it (``reconstruct/``
imports nothing else of toothscan).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

from toothscan.geometry.errors import BadInput

MB = 1 << 20
MAX_DESIGN_BYTES = 50 * MB
"""A design or plan file larger than this is refused before it is read."""
MAX_IMPORT_BYTES = 500 * MB
"""A points CSV or JSONL file larger than this is refused before it is read (a run of
several million samples; real scans are far smaller)."""
SQLITE_HEADER = b"SQLite format 3\x00"

_PROTECTED: set[str] = set()
_UMASK = os.umask(0o022)
os.umask(_UMASK)


def _real(path: str | Path) -> str:
    return os.path.realpath(os.fspath(path))


def protect(path: str | Path) -> None:
    """Refuse ``path`` (and its SQLite ``-wal``, ``-shm``, ``-journal`` files) as an output
    while it is open (the run store calls this)."""
    real = _real(path)
    _PROTECTED.update(real + suffix for suffix in ("", "-wal", "-shm", "-journal"))


def unprotect(path: str | Path) -> None:
    real = _real(path)
    _PROTECTED.difference_update(real + suffix for suffix in ("", "-wal", "-shm", "-journal"))


def is_sqlite(path: str | Path) -> bool:
    """Whether ``path`` is a regular file that starts with the SQLite header."""
    try:
        with open(path, "rb") as fh:
            return fh.read(len(SQLITE_HEADER)) == SQLITE_HEADER
    except OSError:
        return False


def check_output(path: str | Path, what: str = "output") -> Path:
    """The path to write ``what`` to, after checking it can and may be written."""
    text = os.fspath(path)
    if not text:
        raise BadInput(f"{what}: empty path")
    p = Path(text)
    if p.is_symlink() and p.exists():
        p = Path(_real(p))
    if _real(p) in _PROTECTED:
        raise BadInput(f"{p}: is an open run store: refusing to write the {what} over it")
    for suffix in ("-wal", "-shm", "-journal"):
        if p.name.endswith(suffix) and is_sqlite(p.with_name(p.name[: -len(suffix)])):
            raise BadInput(f"{p}: belongs to the SQLite database next to it: refusing to "
                           f"write the {what} there")
    if p.exists():
        if p.is_dir():
            raise BadInput(f"{p}: is a directory, expected a file for the {what}")
        if not p.is_file():
            raise BadInput(f"{p}: is not a regular file (a device or pipe): cannot write the "
                           f"{what} there")
        if is_sqlite(p):
            raise BadInput(f"{p}: is an SQLite database (a run store?): refusing to write the "
                           f"{what} over it")
    parent = p.parent
    if not parent.exists():
        raise BadInput(f"{p}: directory {parent} does not exist")
    if not parent.is_dir():
        raise BadInput(f"{p}: {parent} is not a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise BadInput(f"{p}: directory {parent} is not writable")
    return p


def output_dir(path: str | Path, what: str = "output directory", create: bool = True) -> Path:
    """The directory ``path``, created (with its parents) if missing; BadInput if it is a file
    or cannot be created or written. ``create=False`` only checks that it could be."""
    p = Path(path)
    if _real(p) in _PROTECTED or (p.is_file() and is_sqlite(p)):
        raise BadInput(f"{p}: is a run store, not a directory for the {what}")
    if p.exists() and not p.is_dir():
        raise BadInput(f"{p}: is a file, expected a directory for the {what}")
    if not create:
        ancestor = next(a for a in (p, *p.parents) if a.exists())
        if not ancestor.is_dir() or not os.access(ancestor, os.W_OK | os.X_OK):
            raise BadInput(f"{p}: {ancestor} is not a writable directory for the {what}")
        return p
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise BadInput(f"{p}: cannot create the {what} ({exc.strerror})") from None
    if not os.access(p, os.W_OK | os.X_OK):
        raise BadInput(f"{p}: the {what} is not writable")
    return p


@contextmanager
def atomic_path(path: str | Path, what: str = "output") -> Iterator[Path]:
    """A temporary path next to ``path`` for a writer that takes a file name; renamed over
    ``path`` when the block ends without an exception (removed otherwise)."""
    target = check_output(path, what)
    try:
        fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp",
                                        dir=target.parent)
    except OSError as exc:
        raise BadInput(f"{target}: cannot write the {what} ({exc.strerror})") from None
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        _finish(tmp, target)
    except OSError as exc:
        _remove(tmp)
        raise BadInput(f"{target}: cannot write the {what} ({exc.strerror or exc})") from None
    except BaseException:
        _remove(tmp)
        raise


@contextmanager
def atomic_write(path: str | Path, what: str = "output", *, binary: bool = False,
                 newline: str | None = None) -> Iterator[IO[Any]]:
    """A file object to write ``what`` into; the file appears at ``path`` complete or not at
    all (UTF-8 text unless ``binary``)."""
    with atomic_path(path, what) as tmp:
        mode = "wb" if binary else "w"
        kwargs: dict[str, Any] = {} if binary else {"encoding": "utf-8", "newline": newline}
        with open(tmp, mode, **kwargs) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())


def write_text(path: str | Path, text: str, what: str = "output") -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically; returns the path written."""
    with atomic_write(path, what) as fh:
        fh.write(text)
    return Path(path)


def write_bytes(path: str | Path, data: bytes, what: str = "output") -> Path:
    """Write ``data`` to ``path`` atomically; returns the path written."""
    with atomic_write(path, what, binary=True) as fh:
        fh.write(data)
    return Path(path)


def _finish(tmp: Path, target: Path) -> None:
    """Give the temporary file the target's permissions (or the umask's) and rename it."""
    try:
        mode = target.stat().st_mode & 0o7777
    except OSError:
        mode = 0o666 & ~_UMASK
    os.chmod(tmp, mode)
    os.replace(tmp, target)


def _remove(tmp: Path) -> None:
    try:
        tmp.unlink()
    except OSError:
        pass


def check_input(path: str | Path, what: str, limit: int = MAX_DESIGN_BYTES) -> Path:
    """``path`` as an input file: it exists, is a regular file and is at most ``limit``
    bytes; BadInput naming the path otherwise."""
    p = Path(path)
    try:
        st = p.stat()
    except FileNotFoundError:
        raise BadInput(f"{p}: no such file (expected a {what})") from None
    except OSError as exc:
        raise BadInput(f"{p}: cannot read the {what} ({exc.strerror})") from None
    if p.is_dir():
        raise BadInput(f"{p}: is a directory, expected a {what}")
    if not p.is_file():
        raise BadInput(f"{p}: is not a regular file, expected a {what}")
    if st.st_size > limit:
        raise BadInput(f"{p}: {st.st_size / MB:.0f} MB is more than the {limit // MB} MB a "
                       f"{what} may have")
    return p


def read_input(path: str | Path, what: str, limit: int = MAX_DESIGN_BYTES) -> bytes:
    """The bytes of an input file (see :func:`check_input`)."""
    p = check_input(path, what, limit)
    try:
        return p.read_bytes()
    except OSError as exc:
        raise BadInput(f"{p}: cannot read the {what} ({exc.strerror})") from None
