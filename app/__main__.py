"""``python -m toothscan``: the command line."""

from toothscan.cli import entry

entry()
