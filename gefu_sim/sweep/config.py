"""A sweep definition (sweeps/*.toml, or built from `gefu-sim sweep` arguments): one scenario
key varied over values, every policy driven on the same seeds at each.

    base          the scenario the values are derived from (gefu_sim/env/derive.py)
    param         the numeric key varied, e.g. lighting.ambient
    values        the values, in the order of rising stress (the breaking point is the first
                  value where a policy falls below the expert); or log_range = [from, to, n]
    couple        keys scaled in proportion to param (value / the base's value), e.g. the sky
                  radiance with the ambient light, so "less light" dims the whole scene
    set           keys fixed at every value (e.g. headlights on for an illuminance sweep)
    x             what the plots' x axis shows: "value" (the param) or a measure of the derived
                  scenario (X_MEASURES: standstill_share_pct)
    policies      the models compared; the expert (ceiling) and zero steering (floor) are
                  always added
    [closed_loop] episodes per value and policy, seconds, first seed
    [open_loop]   seconds of noise-free expert driving recorded per value (0: no open loop)
    [breaking]    metric and margin of the breaking point
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gefu_sim.config import ConfigError, from_table, load_toml, require
from gefu_sim.env.derive import current_value, derive_scenario, require_numeric
from gefu_sim.env.scenario import Scenario, load_scenario
from gefu_sim.evaluation.verdicts import METRIC_RULES
from gefu_sim.paths import shown_path, spec_names, spec_path
from gefu_sim.plans import ClosedLoopPlan

CEILING, FLOOR = "expert", "straight"


def standstill_share_pct(sc: Scenario, seconds: float) -> float:
    """Share of the first `seconds` of an episode the speed profile holds the car stopped (%),
    on a 10 ms grid."""
    t = np.arange(0.0, seconds, 0.01)
    return 100.0 * float(np.mean([sc.speed.speed_mps(x) == 0.0 for x in t]))


X_MEASURES = {"standstill_share_pct": ("standstill share of the episode (%)", standstill_share_pct)}


@dataclass(frozen=True)
class SweepOpenLoop:
    seconds: float = 20.0  # rounded up to whole signal chunks (6.4 s) by the recorder

    def __post_init__(self) -> None:
        require(0 <= self.seconds <= 600, "seconds", self.seconds, "in [0, 600] s (0: no open loop)")


@dataclass(frozen=True)
class Breaking:
    metric: str = "autonomy_pct"
    margin: float = 10.0  # metric units below the expert's interval

    def __post_init__(self) -> None:
        require(self.metric in METRIC_RULES, "metric", self.metric, f"one of {', '.join(METRIC_RULES)}")
        require(self.margin >= 0, "margin", self.margin, ">= 0")


@dataclass(frozen=True)
class SweepConfig:
    name: str
    description: str
    base: str
    param: str
    values: tuple[float, ...]
    policies: tuple[str, ...] = ("aps", "dvs", "cmb", "dbl")
    couple: tuple[str, ...] = ()
    fixed: tuple[tuple[str, object], ...] = ()  # the file's [set] table, as (key, value) pairs
    x: str = "value"
    x_label: str = ""
    log_x: bool = False
    profile: str = "quick"
    closed_loop: ClosedLoopPlan = dataclasses.field(default_factory=ClosedLoopPlan)
    open_loop: SweepOpenLoop = dataclasses.field(default_factory=SweepOpenLoop)
    breaking: Breaking = dataclasses.field(default_factory=Breaking)
    source: str = "<arguments>"

    def __post_init__(self) -> None:
        require(bool(self.name) and "/" not in self.name, "name", self.name, "a non-empty name without /")
        require(len(self.values) >= 1, "values", list(self.values), "at least one value")
        for v in self.values:
            require(isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v), "values",
                    list(self.values), "finite numbers")
        require(len(set(self.values)) == len(self.values), "values", list(self.values), "a list without repeats")
        # each value names its scenario and store rows by {value:g}: two that print alike would share them
        require(len({f"{v:g}" for v in self.values}) == len(self.values), "values", list(self.values),
                "values that differ within 6 significant digits (they name the scenarios)")
        require(self.x == "value" or self.x in X_MEASURES, "x", self.x, f"value or one of {', '.join(X_MEASURES)}")
        require(not self.log_x or all(v > 0 for v in self.values), "log_x", self.log_x, "false unless every value is > 0")
        require(len(self.policies) > 0 and len(set(self.policies)) == len(self.policies), "policies",
                list(self.policies), "a non-empty list without repeats")
        require(self.param not in self.couple and self.param not in dict(self.fixed), "param", self.param,
                "not also in couple or set")
        require("episode_s" not in (self.param, *self.couple, *dict(self.fixed)), "param, couple and set",
                [self.param, *self.couple, *dict(self.fixed)],
                "keys other than episode_s: [closed_loop] seconds sets every episode's length")
        # a measure of the derived scenario (the standstill share) is read over the closed loop's
        # seconds: an open-loop drive shorter than that would miss what the values change
        require(self.x == "value" or self.open_loop.seconds == 0 or self.open_loop.seconds >= self.closed_loop.seconds,
                "open_loop.seconds", self.open_loop.seconds,
                f"0 or at least the closed loop's {self.closed_loop.seconds:g} s when x is {self.x}")

    @property
    def all_policies(self) -> tuple[str, ...]:
        """The compared models, then the ceiling and the floor."""
        return tuple(p for p in self.policies if p not in (CEILING, FLOOR)) + (CEILING, FLOOR)

    def assignments(self, value: float) -> dict[str, object]:
        """The keys set at `value`: the fixed ones, the coupled ones scaled, then the param."""
        base = load_scenario(self.base)
        ratio = value / float(current_value(base, self.param)) if self.couple else 1.0
        out = dict(self.fixed)
        for key in self.couple:
            out[key] = float(current_value(base, key)) * ratio
        out[self.param] = value
        return out

    def scenario(self, value: float) -> Scenario:
        """The derived scenario at `value`, named `<sweep>@<param>=<value>` (store, tables)."""
        return derive_scenario(self.base, self.assignments(value), name=f"{self.name}@{self.param}={value:g}")

    def scenarios(self) -> list[Scenario]:
        return [self.scenario(v) for v in self.values]

    def x_of(self, sc: Scenario, value: float) -> float:
        return value if self.x == "value" else X_MEASURES[self.x][1](sc, self.closed_loop.seconds)

    @property
    def axis_label(self) -> str:
        return self.x_label or (self.param if self.x == "value" else X_MEASURES[self.x][0])


def log_range(lo: float, hi: float, n: int) -> tuple[float, ...]:
    """n log-spaced values from lo to hi (either may be the larger), rounded to 4 significant
    digits so that names and tables read cleanly."""
    if not (lo > 0 and hi > 0 and n >= 2):
        raise ConfigError(f"log range {lo:g}:{hi:g}:{n} is invalid: both ends must be > 0 and n >= 2")
    return tuple(float(f"{v:.4g}") for v in np.geomspace(lo, hi, int(n)))


def validate(cfg: SweepConfig) -> SweepConfig:
    """Check what needs the specs: the base and the policies exist, the param and the coupled
    keys are numeric, and every value derives a valid scenario (one ConfigError otherwise)."""
    from gefu_sim.models.profiles import PROFILES
    from gefu_sim.policies.specs import load_policy_spec

    where = cfg.source
    try:
        require(cfg.profile in PROFILES, "profile", cfg.profile, f"one of {', '.join(PROFILES)}")
        base = load_scenario(cfg.base)
        require_numeric(base, cfg.param)
        for key in cfg.couple:
            require_numeric(base, key)
            require(float(current_value(base, cfg.param)) != 0, "couple", list(cfg.couple),
                    f"empty: {cfg.param} is 0 in {cfg.base}, so nothing scales in proportion to it")
        for p in cfg.all_policies:
            load_policy_spec(p)
        for v in cfg.values:
            cfg.scenario(v)
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}" if not str(exc).startswith(where) else str(exc)) from None
    return cfg


def sweep_names() -> list[str]:
    return spec_names("sweeps")


def load_sweep(name_or_path: str | Path, **overrides) -> SweepConfig:
    """A named sweep (sweeps/<name>.toml, the workspace's first) or a .toml path, validated;
    `overrides` replace top-level fields (the CLI's --episodes etc. go through closed_loop)."""
    path = spec_path("sweeps", name_or_path)
    shown = shown_path(path)
    table = dict(load_toml(path))
    if "log_range" in table:
        if "values" in table:
            raise ConfigError(f"{shown}: give values or log_range, not both")
        lr = table.pop("log_range")
        real = lambda v: isinstance(v, numbers.Real) and not isinstance(v, bool)  # noqa: E731
        if not (isinstance(lr, list) and len(lr) == 3 and real(lr[0]) and real(lr[1])
                and isinstance(lr[2], int) and not isinstance(lr[2], bool)):
            raise ConfigError(f"{shown}: log_range must be [from, to, n] with two numbers and an integer n, got {lr!r}")
        table["values"] = log_range(float(lr[0]), float(lr[1]), lr[2])
    for key in ("values", "policies", "couple"):
        if key in table:
            if not isinstance(table[key], list | tuple):
                raise ConfigError(f"{shown}: {key} must be a list, got {table[key]!r}")
            table[key] = tuple(table[key])
    fixed = table.pop("set", {})
    if not isinstance(fixed, dict):
        raise ConfigError(f"{shown}: [set] must be a table of key = value")
    table["fixed"] = tuple(_flatten(fixed))
    table["closed_loop"] = from_table(ClosedLoopPlan, table.get("closed_loop", {}), f"{shown}: [closed_loop]")
    table["open_loop"] = from_table(SweepOpenLoop, table.get("open_loop", {}), f"{shown}: [open_loop]")
    table["breaking"] = from_table(Breaking, table.get("breaking", {}), f"{shown}: [breaking]")
    cfg = from_table(SweepConfig, {"name": path.stem, "description": "", **table, **overrides, "source": shown}, shown)
    return validate(cfg)


def _flatten(table: dict, prefix: str = ""):
    """(dotted key, value) pairs of a [set] table: `lighting.headlights = true` reads in TOML
    as a nested table, `"lighting.headlights" = true` as one key; both mean the same."""
    for key, value in table.items():
        if isinstance(value, dict):
            yield from _flatten(value, f"{prefix}{key}.")
        else:
            yield f"{prefix}{key}", value


def adhoc_sweep(base: str, param: str, values: tuple[float, ...], policies: tuple[str, ...], name: str | None = None,
                **fields) -> SweepConfig:
    """A sweep from `gefu-sim sweep --base --param --values` arguments, validated like a file."""
    label = name or f"{base}-{param.replace('.', '_')}"
    cfg = from_table(SweepConfig, {"name": label, "description": f"{param} over {base}", "base": base, "param": param,
                                   "values": tuple(values), "policies": tuple(policies), **fields,
                                   "source": "gefu-sim sweep"}, "gefu-sim sweep")
    return validate(cfg)
