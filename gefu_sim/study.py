"""A study definition (studies/*.toml): what `reproduce` trains, records and drives, and what the
report and the CLI defaults read — one file instead of constants spread over modules.

    profile         training profile of the models (gefu_sim.models.profiles)
    conditions      country-road scenarios: training and test recordings, and the closed loop
    tracks          highway-env tracks, closed loop only
    models          trained policies, scored open and closed loop
    baselines       closed-loop-only policies (expert ceiling, zero-steering floor, RL)
    training_seeds  each model is trained once per seed (study v2: ≥ 3)
    single_seed_models  models trained with the first seed only (comparison rows outside the
                    claims, where a CPU budget cannot afford every seed)
    sweeps          named sweeps (sweeps/*.toml) run with the study's checkpoints (seed 0)
    sweep_episodes  episodes per sweep value and policy; 0 keeps each sweep file's own
    [data]          train_minutes / test_minutes per condition
    [closed_loop]   episodes (per condition and training seed), seconds, seed (first episode)
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

from gefu_sim.config import ConfigError, from_table, load_toml, require
from gefu_sim.paths import shown_path, spec_names, spec_path
from gefu_sim.plans import ClosedLoopPlan

# The study whose data and settings a profile's commands use when no study is named
# (`gefu-sim evaluate --policy dbl` builds the quick study's data and checkpoint).
PROFILE_STUDY = {"quick": "quick", "paper": "full"}


@dataclass(frozen=True)
class DataPlan:
    train_minutes: float = 1.0
    test_minutes: float = 0.5

    def __post_init__(self) -> None:
        require(0 < self.train_minutes <= 600, "train_minutes", self.train_minutes, "in (0, 600] min")
        require(0 < self.test_minutes <= 600, "test_minutes", self.test_minutes, "in (0, 600] min")


@dataclass(frozen=True)
class StudyConfig:
    name: str
    description: str
    profile: str
    conditions: tuple[str, ...]
    tracks: tuple[str, ...]
    models: tuple[str, ...]
    baselines: tuple[str, ...]
    training_seeds: tuple[int, ...] = (0,)
    single_seed_models: tuple[str, ...] = ()
    sweeps: tuple[str, ...] = ()
    sweep_episodes: int = 0
    data: DataPlan = dataclasses.field(default_factory=DataPlan)
    closed_loop: ClosedLoopPlan = dataclasses.field(default_factory=ClosedLoopPlan)
    source: str = ""

    def __post_init__(self) -> None:
        from gefu_sim.models.profiles import PROFILES

        require(self.profile in PROFILES, "profile", self.profile, f"one of {', '.join(PROFILES)}")
        require(len(self.conditions) > 0, "conditions", list(self.conditions), "a non-empty list of scenarios")
        require(len(self.models) > 0, "models", list(self.models), "a non-empty list of policies")
        seeds = self.training_seeds
        require(len(seeds) > 0 and all(isinstance(s, int) and s >= 0 for s in seeds) and len(set(seeds)) == len(seeds),
                "training_seeds", list(seeds), "distinct integers >= 0")
        require(isinstance(self.sweep_episodes, int) and 0 <= self.sweep_episodes <= 10_000, "sweep_episodes",
                self.sweep_episodes, "an integer in [0, 10000] (0: each sweep file's own)")
        for key in ("conditions", "tracks", "models", "baselines", "single_seed_models", "sweeps"):
            names = getattr(self, key)
            require(len(set(names)) == len(names), key, list(names), "a list without repeats")
        require(set(self.single_seed_models) <= set(self.models), "single_seed_models", list(self.single_seed_models),
                "a subset of models")

    @property
    def scenarios(self) -> tuple[str, ...]:
        """Everything driven closed loop: the conditions, then the tracks."""
        return self.conditions + self.tracks

    def seeds_of(self, policy: str) -> tuple[int, ...]:
        """The training seeds a policy of the study has checkpoints for; (0,) for baselines."""
        if policy not in self.models:
            return (0,)
        return self.training_seeds[:1] if policy in self.single_seed_models else self.training_seeds

    @property
    def policies(self) -> tuple[str, ...]:
        return self.models + self.baselines


def study_names() -> list[str]:
    return spec_names("studies")


def load_study(name_or_path: str | Path) -> StudyConfig:
    """A study by name (studies/<name>.toml, the workspace's first) or by .toml path; every
    scenario and policy it names is checked to exist, so a typo fails before any work."""
    from gefu_sim.env.scenario import load_scenario
    from gefu_sim.policies.specs import load_policy_spec

    path = spec_path("studies", name_or_path)
    shown = shown_path(path)
    table = dict(load_toml(path))
    for key in ("conditions", "tracks", "models", "baselines", "training_seeds", "single_seed_models", "sweeps"):
        if key in table:
            if not isinstance(table[key], list):
                raise ConfigError(f"{shown}: {key} must be a list, got {table[key]!r}")
            table[key] = tuple(table[key])
    table["data"] = from_table(DataPlan, table.get("data", {}), f"{shown}: [data]")
    table["closed_loop"] = from_table(ClosedLoopPlan, table.get("closed_loop", {}), f"{shown}: [closed_loop]")
    study = from_table(StudyConfig, {"name": path.stem, "description": "", "tracks": (), "baselines": (), **table,
                                     "source": shown}, shown)
    for scenario in study.scenarios:
        try:
            load_scenario(scenario)
        except ConfigError as exc:
            raise ConfigError(f"{shown}: {exc}") from None
    for policy in study.policies:
        try:
            load_policy_spec(policy)
        except ConfigError as exc:
            raise ConfigError(f"{shown}: {exc}") from None
    for sweep in study.sweeps:
        try:
            study_sweep(study, sweep)
        except ConfigError as exc:
            raise ConfigError(f"{shown}: {exc}") from None
    return study


def study_sweep(study: StudyConfig, name: str):
    """A named sweep as the study runs it: the study's profile, its models among the sweep's
    policies, and the study's sweep_episodes where set."""
    from gefu_sim.sweep.config import load_sweep

    sweep = load_sweep(name)
    plan = sweep.closed_loop
    episodes = study.sweep_episodes or plan.episodes
    policies = tuple(p for p in sweep.policies if p in study.models) or sweep.policies
    return dataclasses.replace(sweep, profile=study.profile, policies=policies,
                               closed_loop=dataclasses.replace(plan, episodes=episodes))


def profile_study(profile: str) -> StudyConfig:
    """The study whose data a profile's commands build (PROFILE_STUDY)."""
    if profile not in PROFILE_STUDY:
        raise ConfigError(f"profile {profile!r} has no default study; choose one of {', '.join(PROFILE_STUDY)}")
    return load_study(PROFILE_STUDY[profile])
