"""What several command groups share: a parser whose errors are one line, argument types
that check ranges at parse time (before any work starts), spec/scenario lookup with one-line
errors, duration parsing."""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable

from gefu_sim.errors import UserError


class Parser(argparse.ArgumentParser):
    """argparse with the project's error rule: one line naming the problem and the fix, exit 2
    (argparse's default prints the usage block first)."""

    def error(self, message: str):
        print(f"{self.prog}: error: {message}; see `{self.prog} --help`", file=sys.stderr)
        sys.exit(2)


def number(kind: type = float, lo: float | None = None, hi: float | None = None, lo_open: bool = False,
           unit: str = "") -> Callable[[str], float]:
    """An argparse type: a finite `kind` in [lo, hi] (or (lo, hi] with lo_open)."""
    unit = f" {unit}" if unit else ""
    rule = " and ".join(r for r in (
        None if lo is None else f"{'>' if lo_open else '>='} {lo:g}{unit}",
        None if hi is None else f"<= {hi:g}{unit}") if r)

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {'an integer' if kind is int else 'a number'}") from None
        ok = math.isfinite(value) and (lo is None or (value > lo if lo_open else value >= lo)) and (hi is None or value <= hi)
        if not ok:
            raise argparse.ArgumentTypeError(f"{text} is out of range: must be {rule}")
        return value

    parse.__name__ = kind.__name__  # argparse names the type in its messages
    return parse


def shard_arg(text: str) -> tuple[int, int]:
    """argparse type for --shard I/N (1 ≤ I ≤ N): the I-th of N slices of the work list."""
    try:
        i, n = (int(v) for v in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not I/N, e.g. 1/4") from None
    if not 1 <= i <= n:
        raise argparse.ArgumentTypeError(f"{text!r}: I must be in 1..N")
    return i, n


def parse_window_ms(text: str) -> float:
    t = text.strip().lower()
    try:
        if t.endswith("ms"):
            return float(t[:-2])
        if t.endswith("s"):
            return float(t[:-1]) * 1000
        return float(t)
    except ValueError:
        raise UserError(f"--window {text!r} is not a duration; write e.g. 50ms or 0.05s") from None


def load_spec(name: str):
    from gefu_sim.policies.specs import load_policy_spec

    try:
        return load_policy_spec(name)
    except ValueError as exc:
        raise UserError(str(exc)) from None


def name_list(text: str, option: str) -> list[str]:
    """The comma-separated names of `option`; none at all (`--scenarios ,`) is a UserError."""
    names = [s.strip() for s in text.split(",") if s.strip()]
    if not names:
        raise UserError(f"{option} {text!r} names nothing; give one or more names separated by commas")
    return names


def scenario_list(text: str, option: str = "--scenarios") -> list[str]:
    from gefu_sim.env.scenario import load_scenario

    names = name_list(text, option)
    try:
        for name in names:
            load_scenario(name)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    return names
