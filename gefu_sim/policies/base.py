"""One policy interface for the closed loop: GEFU models, the expert, straight, SB3 agents.

A policy sees a batch of N environments: `act(obs, infos)` with obs = {"aps": (N, H, W),
"dvs": (N, 2, H, W)} and infos = the vector env's info dict of arrays (N, ...), and returns
(N, 1) actions in the env's normalised steering. `predicted_wheel_deg` holds the last
steering-wheel angles it commanded (ISO, + = left), for videos and agreement metrics.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gefu_sim.conventions import STEERING_RANGE_RAD, highway_rad_from_wheel_deg, wheel_deg_from_highway_rad
from gefu_sim.data.ddd17_format import DVS_SHAPE
from gefu_sim.errors import CheckpointError
from gefu_sim.policies.specs import PolicySpec
from gefu_sim.sensors.event_representations import RepresentationStream


@dataclass(frozen=True)
class EnvControl:
    """What a policy needs to know of the env: how a steering-wheel angle becomes an action, and
    what its sensors deliver per step (the event window is the policy step, `step_ms`)."""

    steering_ratio: float
    max_steer_rad: float
    step_ms: float = 50.0  # one policy step; the DVS counts of an observation cover exactly this window
    sensor_hw: tuple[int, int] = (260, 346)  # the camera's (H, W) in pixels

    def action_from_wheel_deg(self, wheel_deg: np.ndarray) -> np.ndarray:
        rad = highway_rad_from_wheel_deg(np.asarray(wheel_deg, float), self.steering_ratio)
        return np.clip(rad / self.max_steer_rad, -1.0, 1.0).astype(np.float32).reshape(-1, 1)

    def wheel_deg_from_action(self, action: np.ndarray) -> np.ndarray:
        return wheel_deg_from_highway_rad(np.asarray(action, float).reshape(-1) * self.max_steer_rad, self.steering_ratio)


class Policy:
    name = "policy"
    training_seed: int | None = None  # a trained model's seed (study rows pair by it); None: not trained
    needs_events = False  # True: reads infos["events"] (the step's event list), which the env sends only then

    def check(self, control: EnvControl) -> None:
        """Raise a UserError if the policy cannot be fed exactly what it expects in this env."""

    def reset(self, control: EnvControl, n_envs: int) -> None:
        self.check(control)
        self.control = control
        self.predicted_wheel_deg = np.zeros(n_envs)

    def act(self, obs: dict, infos: dict) -> np.ndarray:
        raise NotImplementedError

    def clear(self, i: int) -> None:
        """Forget what env i's earlier steps left in the policy (its car was re-centred, its
        sensors restarted: the rollout calls this). Stateless policies keep nothing."""

    def _commit(self, actions: np.ndarray) -> np.ndarray:
        self.predicted_wheel_deg = self.control.wheel_deg_from_action(actions)
        return actions


class ExpertPolicy(Policy):
    """The privileged expert, through the env's info["expert_action"] for the current state."""

    name = "expert"

    def act(self, obs, infos):
        return self._commit(np.asarray(infos["expert_action"], np.float32).reshape(-1, 1))


class StraightPolicy(Policy):
    name = "straight"

    def act(self, obs, infos):
        return self._commit(np.zeros((len(obs["aps"]), 1), np.float32))


class GefuPolicy(Policy):
    """A GEFU/PilotNet checkpoint: APS + event frame → steering-wheel angle → action.

    The model sees what its checkpoint was trained on, or the policy refuses to drive: the
    camera must have the recorded sensor's size (the crop is taken from it), and the event
    window must be a whole number k of policy steps. For k > 1 the counts of the last k steps
    are summed, which is exactly the window's histogram (counts add over disjoint intervals;
    before the episode's first step the emulated sensor did not exist, so missing history is
    zero events, as it is for the sensor).
    """

    def __init__(self, name: str, checkpoint: Path, strategy: str) -> None:
        from gefu_sim.policies.gefu_model import GefuModel

        self.name = name
        self.checkpoint = checkpoint
        self.model = GefuModel(checkpoint, strategy=strategy)
        # the temporal representations are computed here from the step's events, exactly as the
        # cache computes them from a recording's (gefu_sim.sensors.event_representations)
        self.needs_events = self.model.spec.event_source != "counts"

    def steps_per_window(self, control: EnvControl) -> int:
        ratio = self.model.window_ms / control.step_ms
        k = round(ratio)
        if k < 1 or abs(ratio - k) > 1e-6:
            raise CheckpointError(
                f"policy {self.name}: {self.checkpoint} was trained on {self.model.window_ms:g} ms event windows, "
                f"which is not a whole number of this scenario's {control.step_ms:g} ms policy steps; retrain on a "
                f"cache built with `--window {control.step_ms:g}ms` or set the scenario's policy_hz to match")
        if k != 1 and self.needs_events:
            raise CheckpointError(
                f"policy {self.name}: its {self.model.spec.event_source} input covers {self.model.window_ms:g} ms, but "
                f"this scenario's policy step is {control.step_ms:g} ms; a temporal representation is built per "
                f"step: set the scenario's policy_hz to {1000 / self.model.window_ms:g}")
        if k != 1 and self.model.frames > 1:
            # its K frames are one policy step apart here, one window apart in training
            raise CheckpointError(
                f"policy {self.name}: its {self.model.frames} input frames are {self.model.window_ms:g} ms apart, but "
                f"this scenario's policy step is {control.step_ms:g} ms; set the scenario's policy_hz to "
                f"{1000 / self.model.window_ms:g}")
        return k

    def check(self, control: EnvControl) -> None:
        sensor_hw = tuple(self.model.meta.get("sensor_hw", DVS_SHAPE))
        if tuple(control.sensor_hw) != sensor_hw:
            raise CheckpointError(
                f"policy {self.name}: {self.checkpoint} was trained on a {sensor_hw[1]}×{sensor_hw[0]} sensor but the "
                f"scenario's camera is {control.sensor_hw[1]}×{control.sensor_hw[0]}; its crop would show another "
                f"field of view: use a {sensor_hw[1]}×{sensor_hw[0]} camera or retrain on recordings of this one")
        self.steps_per_window(control)

    def reset(self, control: EnvControl, n_envs: int) -> None:
        super().reset(control, n_envs)
        self._history: deque = deque(maxlen=self.steps_per_window(control))
        # Xu et al.'s FCN-LSTM reads the last K inputs: its recurrent state, one per env
        self._frames = [deque(maxlen=self.model.frames) for _ in range(n_envs)]
        h, w = control.sensor_hw
        self._streams = [RepresentationStream(self.model.spec.event_source, w, h, round(control.step_ms * 1000))
                         for _ in range(n_envs)] if self.needs_events else []

    def clear(self, i: int) -> None:
        """Forget env i's history (its car was re-centred): its K frames, the older steps of a
        k-step window and its time surface, as at an episode's start; the other envs keep theirs."""
        self._frames[i].clear()
        for step in self._history:  # uint16 copies of the observations: safe to change
            step[i] = 0
        if self._streams:
            self._streams[i].reset()

    def _sequence(self, i: int, x: np.ndarray) -> np.ndarray:
        """Env i's K latest inputs stacked along channels, oldest first; at an episode's start the
        first frame stands in for the older ones, as in training (gefu_sim/data/sequences.py)."""
        history = self._frames[i]
        history.append(x)
        older = [history[0]] * (history.maxlen - len(history))
        return np.concatenate(older + list(history))

    def window_counts(self, dvs: np.ndarray) -> np.ndarray:
        """(N, 2, H, W) counts of this step → the counts of the model's window (uint16, summed)."""
        self._history.append(np.asarray(dvs, np.uint16))
        return self._history[0] if len(self._history) == 1 else np.sum(self._history, axis=0, dtype=np.uint16)

    def event_planes(self, obs: dict, infos: dict):
        """Per env, what the model reads of the events: the window's counts, or the codes of its
        representation computed from the step's event list (window = this step)."""
        if not self.needs_events:
            return self.window_counts(obs["dvs"])
        return [stream.window(infos["events"][i], int(infos["t_us"][i])) for i, stream in enumerate(self._streams)]

    def act(self, obs, infos):
        events = self.event_planes(obs, infos)
        x = np.stack([self.model.inputs(a, d) for a, d in zip(obs["aps"], events)])
        if self.model.frames > 1:
            x = np.stack([self._sequence(i, xi) for i, xi in enumerate(x)])
        return self._commit(self.control.action_from_wheel_deg(self.model.predict_deg(x)))


class SB3Policy(Policy):
    """A stable-baselines3 agent on state or on a sensor image, from gefu-sim's agent file
    (safetensors + JSON, see sb3_io). An SB3 zip loads only with `trust_pickle=True`:
    `PPO.load` unpickles, so a downloaded zip can run code."""

    def __init__(self, name: str, path: Path, obs_kind: str, trust_pickle: bool = False) -> None:
        from gefu_sim.policies.sb3_io import is_sb3_zip, load_agent

        self.name, self.obs_kind = name, obs_kind
        if trust_pickle and is_sb3_zip(path):
            import warnings

            from stable_baselines3 import PPO

            warnings.warn(f"{path}: loading an SB3 zip through pickle (--trust-pickle); it can run code, "
                          f"so use it only when you trust its source", stacklevel=2)
            self.model = PPO.load(str(path), device="cpu")
        else:
            self.model = load_agent(path, obs_kind)  # refuses a zip with the --trust-pickle hint
        # What the agent's action ±1 meant in training (a road-wheel angle): on a task with another
        # steering range (the racetrack's 0.45 rad against the country road's 0.2) the same action
        # would steer 2.25x harder. Agent files from before it was recorded (and SB3 zips) trained
        # on the country road, as train_baseline's default scenario does.
        meta = getattr(self.model, "meta", {})
        self.trained_max_steer_rad = float(meta.get("max_steer_rad") or STEERING_RANGE_RAD["country_road"])

    def act(self, obs, infos):
        from gefu_sim.policies.sb3_obs import sb3_observation

        x = sb3_observation(self.obs_kind, obs, infos)
        actions, _ = self.model.predict(x, deterministic=True)
        scale = self.trained_max_steer_rad / self.control.max_steer_rad
        return self._commit(np.clip(np.asarray(actions, np.float32).reshape(-1, 1) * scale, -1.0, 1.0))


def seed_name(name: str, training_seed: int) -> str:
    """The name of a model's checkpoint trained with another seed, as its results are filed:
    `dbl` for seed 0, `dbl_seed1` for seed 1."""
    return name if not training_seed else f"{name}_seed{training_seed}"


def make_policy(spec: PolicySpec, profile: str | None = None, trust_pickle: bool = False, training_seed: int = 0) -> Policy:
    """The policy a spec names; `trust_pickle` lets an SB3 agent load from SB3's pickled zip;
    `training_seed` picks a GEFU model's checkpoint of that seed."""
    if spec.type == "expert":
        return ExpertPolicy()
    if spec.type == "straight":
        return StraightPolicy()
    if spec.type == "gefu":
        policy = GefuPolicy(seed_name(spec.name, training_seed), spec.checkpoint_path(profile, training_seed=training_seed),
                            spec.strategy)
        policy.training_seed = training_seed
        return policy
    path = spec.checkpoint_path(profile)
    return SB3Policy(spec.name, path, spec.obs, trust_pickle=trust_pickle)
