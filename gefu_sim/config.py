"""Building frozen dataclasses from TOML tables with errors that name file, key and range."""

from __future__ import annotations

import dataclasses
import math
import numbers
from pathlib import Path
from typing import Any, TypeVar

import tomllib

from gefu_sim.errors import UserError

T = TypeVar("T")


class ConfigError(UserError, ValueError):
    """A config file, table or value is invalid; the message names where and how to fix it.

    A UserError (the CLI reports it in one line, exit 2) and a ValueError (callers that
    validate a value and re-raise keep working).
    """


def load_toml(path: Path) -> dict[str, Any]:
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not UTF-8 text, so not a TOML file; pass the .toml file itself") from None
    except OSError as exc:  # a folder named .toml, no permission
        raise ConfigError(f"{path}: unreadable ({exc.strerror or exc}); pass a readable .toml file") from None


def load_json(path: Path, fix: str) -> Any:
    """The JSON value in `path`; a missing, empty or corrupt file is one ConfigError naming it and `fix`."""
    import json

    try:
        text = Path(path).read_text()
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found; {fix}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: unreadable ({exc}); {fix}") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{path}: not valid JSON ({'empty file' if not text.strip() else exc}); {fix}") from None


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
        value = _scalar(value, expected, key, where)
        if isinstance(value, list):
            value = tuple(tuple(v) if isinstance(v, list) else v for v in value)
        values[key] = value
    try:
        return cls(**values)
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{where}: {exc}") from None


_SCALARS = {"bool": bool, "int": int, "float": float, "str": str}


def _scalar(value: Any, expected: Any, key: str, where: str) -> Any:
    """`value` as the scalar type a field declares ("bool", "int", "float" or "str"; others pass):
    an int is a float, an integral float (a sweep's 2.0) an int; anything else of the wrong type
    is a ConfigError — TOML's "false" is a string, and a non-empty string is true."""
    kind = _SCALARS.get(expected if isinstance(expected, str) else getattr(expected, "__name__", ""))
    if kind is None:
        return value
    number = isinstance(value, numbers.Real) and not isinstance(value, bool)  # numpy scalars too (not np.bool_)
    if kind is float and number:
        return float(value)
    if kind is int and number and math.isfinite(value) and float(value).is_integer():
        return int(value)
    if isinstance(value, kind) and (kind is not int or not isinstance(value, bool)):
        return value
    raise ConfigError(f"{where}: {key} = {value!r} is {type(value).__name__}, expected {kind.__name__}")


def require(condition: bool, key: str, value: Any, rule: str) -> None:
    """Raise ConfigError naming the key, its value and the allowed range unless condition holds."""
    if not condition:
        raise ConfigError(f"{key} = {value!r} is invalid: must be {rule}")
