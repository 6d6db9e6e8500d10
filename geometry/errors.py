"""The one error type for input toothscan cannot use.

Every package raises :class:`BadInput` (or a subclass) for a malformed design file, plan,
frame, log or CSV; the command line prints its one-line message and exits with code 2.
"""

from collections.abc import Iterator
from contextlib import contextmanager


class BadInput(ValueError):
    """Input that cannot be used; the message is one line naming what is wrong and where."""


@contextmanager
def naming(where: str) -> Iterator[None]:
    """Prefix the message of a BadInput raised inside with ``where`` (unless it names it)."""
    try:
        yield
    except BadInput as exc:
        if str(exc).startswith(where):
            raise
        raise BadInput(f"{where}: {exc}") from None
