"""The one error type for input toothscan cannot use.

Every package raises :class:`BadInput` (or a subclass) for a malformed design file, plan,
frame, log or CSV; the command line prints its one-line message and exits with code 2.
"""


class BadInput(ValueError):
    """Input that cannot be used; the message is one line naming what is wrong and where."""
