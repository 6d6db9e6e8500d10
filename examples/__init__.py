"""Example designs shipped with toothscan as package data (``toothscan.examples``).

The source paper's 6 x 37 hypoid set (``hypoid-6x37.toml``) and a 38 x 51 spiral bevel set
(``spiral-bevel-38x51.toml``), each with the blank data it was derived from
(``*.blank.toml``), and a tolerance file for new gears of the hypoid set
(``hypoid-6x37-new.tolerance.toml``, docs/tolerances.md). Read them with :func:`example` or
:func:`designs`, never by a path into the source tree: installed from a wheel they live in
site-packages.
"""

from __future__ import annotations

from importlib.resources import files
from importlib.resources.abc import Traversable

DEFAULT_DESIGN = "hypoid-6x37.toml"
NEW_GEAR_TOLERANCE = "hypoid-6x37-new.tolerance.toml"
NOT_DESIGNS = (".blank.toml", ".tolerance.toml")


def example(name: str) -> Traversable:
    """The shipped example file ``name`` (e.g. ``'hypoid-6x37.toml'``)."""
    return files(__name__) / name


def designs() -> list[Traversable]:
    """The shipped complete design files (not the ``*.blank.toml`` inputs nor the tolerance
    files), sorted by name."""
    return sorted((f for f in files(__name__).iterdir()
                   if f.name.endswith(".toml") and not f.name.endswith(NOT_DESIGNS)),
                  key=lambda f: f.name)
