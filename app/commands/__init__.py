"""Subcommands of the toothscan command line, one module per command family."""
