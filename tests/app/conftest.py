"""Fixtures of the shell tests: the synthetic worn flank of the reconstruction tests."""

from tests.reconstruct.conftest import worn  # noqa: F401
