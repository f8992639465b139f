"""Building frozen dataclasses from TOML tables with errors that name file, key and range."""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")


class ConfigError(ValueError):
    """A config file or table is invalid; the message names where and how to fix it."""


def load_toml(path: Path) -> dict[str, Any]:
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None


def display_path(path: Path, root: Path) -> str:
    """How a config file is named in messages: relative to the repository when inside it."""
    try:
        return str(path.relative_to(root))
    except ValueError:
        return str(path)


def from_table(cls: type[T], table: Any, where: str) -> T:
    """cls(**table), rejecting unknown keys and prefixing validation errors with `where`."""
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: expected a table, got {type(table).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(table) - set(fields))
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(unknown)}; allowed: {', '.join(fields)}")
    values = {}
    for key, value in table.items():
        expected = fields[key].type
        if expected in ("float", float) and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if isinstance(value, list):
            value = tuple(tuple(v) if isinstance(v, list) else v for v in value)
        values[key] = value
    try:
        return cls(**values)
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{where}: {exc}") from None


def require(condition: bool, key: str, value: Any, rule: str) -> None:
    """Raise ValueError naming the key, its value and the allowed range unless condition holds."""
    if not condition:
        raise ValueError(f"{key} = {value!r} is invalid: must be {rule}")
