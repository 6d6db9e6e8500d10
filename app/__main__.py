"""``python -m toothscan``: the command line."""

from toothscan.cli import main

main()
