"""Scenarios derived from a base by setting keys: what a sweep drives at each of its values.

A key is a dotted path into the scenario file's tables (`lighting.ambient`, `speed.speed_kmh`,
`dvs.shot_noise_rate_hz`, `aps.exposure_us`, or a top-level key such as `episode_s`). The
derived scenario is parsed from the base's own TOML table with the keys replaced, so it is
validated exactly like a file (a value out of range is one ConfigError naming the key and the
range), and it differs from the base in those keys only.
"""

from __future__ import annotations

import copy
import dataclasses
import numbers
from collections.abc import Mapping
from pathlib import Path

from gefu_sim.config import ConfigError, load_toml
from gefu_sim.env.scenario import Scenario, parse_scenario
from gefu_sim.paths import spec_path

TABLES = ("speed", "traffic", "road", "lighting", "camera", "dvs", "aps")


def _split(key: str) -> tuple[str | None, str]:
    parts = key.split(".")
    if len(parts) == 1:
        return None, parts[0]
    if len(parts) == 2 and parts[0] in TABLES:
        return parts[0], parts[1]
    raise ConfigError(f"key {key!r} is not TABLE.KEY with TABLE one of {', '.join(TABLES)} (or a top-level key)")


def current_value(sc: Scenario, key: str):
    """The value `key` has in the parsed scenario (after presets); ConfigError naming the known
    keys of its table when there is no such key."""
    table, name = _split(key)
    obj = sc if table is None else getattr(sc, table)
    names = [f.name for f in dataclasses.fields(obj) if f.init and f.name not in (*TABLES, "source")]
    if name not in names:
        where = "top level" if table is None else f"[{table}]"
        raise ConfigError(f"unknown scenario key {key!r}; the {where} has: {', '.join(names)}")
    return getattr(obj, name)


def numeric_keys(sc: Scenario) -> list[str]:
    """Every key of the scenario whose value is a number (what a sweep can vary)."""
    out = []
    for table in (None, *TABLES):
        obj = sc if table is None else getattr(sc, table)
        for f in dataclasses.fields(obj):
            v = getattr(obj, f.name)
            if f.init and isinstance(v, numbers.Real) and not isinstance(v, bool):
                out.append(f.name if table is None else f"{table}.{f.name}")
    return out


def require_numeric(sc: Scenario, key: str) -> None:
    value = current_value(sc, key)
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ConfigError(f"scenario key {key!r} is not numeric (it is {value!r}); a sweep varies a number")


def base_table(base: str | Path) -> tuple[dict, str]:
    """The raw TOML table of a scenario name or .toml path, and where it came from."""
    path = spec_path("envs", base)
    return load_toml(path), str(path)


def derive_scenario(base: str | Path, values: Mapping[str, object], name: str | None = None) -> Scenario:
    """The base scenario with `values` ({dotted key: value}) set, parsed and validated like a
    file. `name` (default: "<base>@key=value,...") names it in stores, tables and videos."""
    table, source = base_table(base)
    table = copy.deepcopy(table)
    parsed = parse_scenario(table, source)
    for key, value in values.items():
        value = _typed(key, current_value(parsed, key), value)  # unknown keys fail with the known ones
        section, leaf = _split(key)
        target = table if section is None else table.setdefault(section, {})
        if not isinstance(target, dict):
            raise ConfigError(f"{source}: [{section}] is not a table")
        target[leaf] = value
    label = name or f"{table['name']}@" + ",".join(f"{k}={_fmt(v)}" for k, v in values.items())
    table["name"] = label
    return parse_scenario(table, f"{source} with {', '.join(f'{k} = {_fmt(v)}' for k, v in values.items())}")


def _typed(key: str, current, value):
    """`value` as the type the key holds: a number for a numeric key (an integral float for an
    integer key: sweeps parse values as floats), anything for the others."""
    if isinstance(current, bool) or not isinstance(current, numbers.Real):
        return value
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ConfigError(f"{key} = {value!r} is not a number")
    if isinstance(current, int):
        if float(value) != int(value):
            raise ConfigError(f"{key} = {value!r} is invalid: must be an integer")
        return int(value)
    return float(value)


def _fmt(v) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)
