"""What several command groups share: the repository root, spec/scenario lookup with
one-line errors, duration parsing."""

from __future__ import annotations

from pathlib import Path

from gefu_sim.errors import UserError

REPO_ROOT = Path(__file__).resolve().parents[2]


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


def scenario_list(text: str) -> list[str]:
    from gefu_sim.env.scenario import load_scenario

    names = [s for s in text.split(",") if s]
    try:
        for name in names:
            load_scenario(name)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    return names
