"""The settings file ``toothscan.toml``: defaults for the options typed on every command.

Read from the user config directory (``$XDG_CONFIG_HOME/toothscan/toothscan.toml``, else
``~/.config/toothscan/toothscan.toml``), then ``./toothscan.toml``, key by key the later
winning; ``--config FILE`` reads that file only. Options on the command line win over all
of them. Relative paths in a file are relative to that file's directory. Keys:

- ``db``: the run store (``--db``, every command that has it),
- ``instrument``: the instrument URL (``--instrument`` of ``scan`` and ``resume``),
- ``operator``: ``--operator`` of ``scan`` and ``import``,
- ``tolerance``: the tolerance file (``--tolerance`` of ``report`` and ``reprocess``).
"""

from __future__ import annotations

import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from toothscan.geometry.errors import BadInput

FILE_NAME = "toothscan.toml"
KEYS = ("db", "instrument", "operator", "tolerance")
PATHS = ("tolerance",)  # made absolute against the file's directory
# (key -> (parameter name, the commands whose option it sets))
TARGETS: dict[str, tuple[str, tuple[str, ...]]] = {
    "instrument": ("url", ("scan", "resume")),
    "operator": ("operator", ("scan", "import")),
    "tolerance": ("tolerance_path", ("report", "reprocess")),
}
DB_SUBCOMMANDS = {"db": ("init", "upgrade", "status")}  # groups whose commands take --db


@dataclass
class Settings:
    """The effective settings (key -> value) and where each came from (key -> file)."""

    values: dict[str, str] = field(default_factory=dict)
    sources: dict[str, str] = field(default_factory=dict)
    files: list[Path] = field(default_factory=list)

    def default_map(self, commands: list[str]) -> dict[str, Any]:
        """click's ``default_map`` of the group: per command, its options' defaults."""
        out: dict[str, dict[str, Any]] = {name: {} for name in commands}
        if "db" in self.values:
            for name in commands:
                out[name]["db"] = self.values["db"]
            for group, subs in DB_SUBCOMMANDS.items():
                out.setdefault(group, {}).update({s: {"db": self.values["db"]} for s in subs})
        for key, (param, names) in TARGETS.items():
            if key in self.values:
                for name in names:
                    out.setdefault(name, {})[param] = self.values[key]
        return {name: d for name, d in out.items() if d}


def user_config_file() -> Path:
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "toothscan" / FILE_NAME


def candidate_files(explicit: str | None) -> list[Path]:
    """The files read, lowest priority first (those that exist; --config must)."""
    if explicit is not None:
        path = Path(explicit)
        if not path.is_file():
            raise BadInput(f"--config {explicit}: no such file")
        return [path]
    return [p for p in (user_config_file(), Path(FILE_NAME)) if p.is_file()]


def load_settings(explicit: str | None = None) -> Settings:
    """The settings of the config files; BadInput naming the file and key for a bad one."""
    settings = Settings()
    for path in candidate_files(explicit):
        for key, value in read_config(path).items():
            settings.values[key] = value
            settings.sources[key] = str(path.resolve())
        settings.files.append(path.resolve())
    return settings


def read_config(path: Path) -> dict[str, str]:
    """The checked keys of one file (strings; paths made absolute)."""
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise BadInput(f"{path}: cannot be read ({exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise BadInput(f"{path}: not valid TOML ({exc})") from None
    out = {}
    for key, value in data.items():
        if key not in KEYS:
            raise BadInput(f"{path}: unknown setting {key!r} (known: {', '.join(KEYS)})")
        if not isinstance(value, str) or not value.strip():
            raise BadInput(f"{path}: {key} = {value!r}: expected a non-empty string")
        if key in PATHS or (key == "db" and "://" not in value):
            value = str((path.parent / value).resolve()) if not Path(value).is_absolute() \
                else value
        out[key] = value
    return out
