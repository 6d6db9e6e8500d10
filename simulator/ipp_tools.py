"""The simulated CMM's tools and their properties, as the I++ DME server exposes them.

Each tool has the parameter blocks ``GoToPar`` (Speed, Accel), ``PtMeasPar`` (Speed, Accel,
Approach, Search, Retract) and ``ScanPar`` (Speed, Accel, Retract), each value with ``Min``,
``Max``, ``Act`` and ``Def`` (spec §6.3.6, §6.3.7, §6.3.15); ``Act`` is the only one a client
may set, clamped to Min..Max (then warning 0504). Changing the tool resets Act to Def.
Properties: ``Name``, ``Id``, ``AvrRadius`` (the ball radius; 1.4.3), ``Alignment``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from toothscan.drivers.ipp_codec import Call, number

SUBS = ("Act", "Def", "Max", "Min")
BLOCKS: dict[str, dict[str, tuple[float, float, float]]] = {  # name -> value -> (min, max, def)
    "GoToPar": {"Speed": (0.1, 500.0, 50.0), "Accel": (1.0, 5000.0, 500.0)},
    "PtMeasPar": {"Speed": (0.1, 100.0, 10.0), "Accel": (1.0, 1000.0, 100.0),
                  "Approach": (0.0, 50.0, 2.0), "Search": (0.0, 50.0, 2.0),
                  "Retract": (-1.0, 50.0, 2.0)},
    "ScanPar": {"Speed": (0.1, 100.0, 10.0), "Accel": (1.0, 1000.0, 100.0),
                "Retract": (-1.0, 50.0, 2.0)},
}
NEW_IN_143 = ("ScanPar", "AvrRadius")
"""Properties an I++ DME 1.4 server does not have."""


class PropertyError(Exception):
    """A property request the server refuses: ``code`` 0509 (bad argument), 0510 (bad
    property) or 0504 (a value clamped: a warning, the value was set)."""

    def __init__(self, code: int, detail: str) -> None:
        self.code = code
        self.detail = detail
        super().__init__(detail)


@dataclass
class Param:
    low: float
    high: float
    default: float
    act: float = 0.0

    def __post_init__(self) -> None:
        self.act = self.default


@dataclass
class SimTool:
    """One tool: ``radius`` None for a tool that cannot measure (NoTool)."""

    name: str
    radius: float | None
    blocks: dict[str, dict[str, Param]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.blocks = {b: {k: Param(*v) for k, v in vals.items()} for b, vals in BLOCKS.items()}

    def reset(self) -> None:
        for block in self.blocks.values():
            for param in block.values():
                param.act = param.default

    def get(self, prefix: str, path: list[str], version: tuple[int, ...]) -> str:
        """The value of ``prefix.path()`` as the response text (``Tool.Name("Probe1")``)."""
        name = ".".join([prefix, *path])
        if path in (["Name"], ["Id"]):
            return f'{name}("{self.name if path == ["Name"] else self.name + "Id"}")'
        if path == ["AvrRadius"] and version >= (1, 4, 3):
            return f"{name}({number(self.radius or 0.0)})"
        if path == ["Alignment"]:
            return f"{name}(0, 0, 1)"
        param, sub = self._param(path, version)
        value = {"Act": param.act, "Def": param.default, "Max": param.high,
                 "Min": param.low}[sub]
        return f"{name}({number(value)})"

    def set(self, path: list[str], value: float, version: tuple[int, ...]) -> None:
        """Set an Act value; PropertyError 0504 after clamping it."""
        param, sub = self._param(path, version)
        if sub != "Act":
            raise PropertyError(509, f"{'.'.join(path)}: only Act values can be set")
        param.act = min(max(value, param.low), param.high)
        if param.act != value:
            raise PropertyError(504, f"{'.'.join(path)}({number(value)}): set to "
                                     f"{number(param.act)}")

    def _param(self, path: list[str], version: tuple[int, ...]) -> tuple[Param, str]:
        if len(path) not in (2, 3) or path[0] not in self.blocks or (
                path[0] in NEW_IN_143 and version < (1, 4, 3)):
            raise PropertyError(510, f"{'.'.join(path) or 'Tool'}: no such property")
        param = self.blocks[path[0]].get(path[1])
        sub = path[2] if len(path) == 3 else "Act"
        if param is None or sub not in SUBS:
            raise PropertyError(510, f"{'.'.join(path)}: no such property")
        return param, sub

    def enumerate(self, path: list[str], everything: bool, version: tuple[int, ...]
                  ) -> list[str]:
        """EnumProp / EnumAllProp of ``Tool.path()``: lines ``"Name", "Type"``."""
        if not path:
            names = [("Name", "String"), ("Id", "String"), ("Alignment", "Number")]
            if version >= (1, 4, 3):
                names.append(("AvrRadius", "Number"))
            blocks = [b for b in self.blocks if b not in NEW_IN_143 or version >= (1, 4, 3)]
            names += [(b, "Property") for b in blocks]
            if everything:
                for b in blocks:
                    names += [(f"{b}.{k}", t) for k, t in self._block_names(b, True)]
            return [f'"{n}", "{t}"' for n, t in names]
        if len(path) != 1 or path[0] not in self.blocks or (
                path[0] in NEW_IN_143 and version < (1, 4, 3)):
            raise PropertyError(510, f"{'.'.join(path)}: no such property block")
        return [f'"{n}", "{t}"' for n, t in self._block_names(path[0], everything)]

    def _block_names(self, block: str, everything: bool) -> list[tuple[str, str]]:
        keys = list(self.blocks[block])
        names = [(k, "Number") for k in keys] + [(k, "Property") for k in keys]
        if everything:
            names += [(f"{k}.{s}", "Number") for k in keys for s in ("Max", "Min", "Act", "Def")]
        return names


def property_path(item: object) -> tuple[str, list[str], tuple]:
    """``Tool.PtMeasPar.Speed(5)`` -> ('Tool', ['PtMeasPar', 'Speed'], (5.0,)); PropertyError
    0509 for anything but a Tool / FoundTool property."""
    if not isinstance(item, Call) or "." not in item.name:
        raise PropertyError(509, f"{item!r}: expected Tool.Property(...)")
    head, *path = item.name.split(".")
    if head not in ("Tool", "FoundTool"):
        raise PropertyError(509, f"{item.name}: the first part must be Tool or FoundTool")
    return head, path, item.args
