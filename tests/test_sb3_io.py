"""SB3 agents saved as safetensors + JSON: the same actions after a round trip, and no pickle
on any load path unless the user says they trust a zip."""

from __future__ import annotations

import json
import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces

from gefu_sim.errors import CheckpointError
from gefu_sim.models.checkpoint import load_tensors, read_meta, save_tensors
from gefu_sim.policies.sb3_io import load_agent, save_agent, space_from_json, space_to_json
from gefu_sim.policies.sb3_obs import IMAGE_SIDE, STATE_DIM

STATE_SPACE = spaces.Box(-np.inf, np.inf, (STATE_DIM,), np.float32)
IMAGE_SPACE = spaces.Box(0, 255, (1, IMAGE_SIDE, IMAGE_SIDE), np.uint8)
TINY_PPO = dict(n_steps=64, batch_size=32, n_epochs=2, seed=0, device="cpu", verbose=0)


class TinyEnv(gym.Env):
    """Random observations in the baseline's space, the env's (1,) steering action, 16-step
    episodes: enough for PPO to take a few gradient steps away from its initial weights."""

    def __init__(self, observation_space: spaces.Box) -> None:
        self.observation_space = observation_space
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def _obs(self) -> np.ndarray:
        if self.observation_space.dtype == np.uint8:
            return self.np_random.integers(0, 256, self.observation_space.shape, dtype=np.uint8)
        return self.np_random.normal(size=self.observation_space.shape).astype(np.float32)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        self.t += 1
        obs = self._obs()
        return obs, float(-abs(action[0] - 0.1 * obs.reshape(-1)[0])), False, self.t >= 16, {}


def _observations(space: spaces.Box, n: int = 100) -> np.ndarray:
    rng = np.random.default_rng(1)
    if space.dtype == np.uint8:
        return rng.integers(0, 256, (n, *space.shape), dtype=np.uint8)
    return (3.0 * rng.normal(size=(n, *space.shape))).astype(np.float32)  # beyond ±1 so clipping shows


def _no_log_folder(model):
    """SB3's default logger makes a /tmp/SB3-<time> folder per learn(); these tests need no log."""
    from stable_baselines3.common.logger import Logger

    model.set_logger(Logger(folder=None, output_formats=[]))
    return model


def _train(policy: str, space: spaces.Box, timesteps: int = 128, **kwargs):
    from stable_baselines3 import PPO

    model = _no_log_folder(PPO(policy, TinyEnv(space), **{**TINY_PPO, **kwargs}))
    model.learn(total_timesteps=timesteps)
    return model


@pytest.fixture(scope="module")
def state_model():
    # The baseline's own state network (sb3_train: [256, 256] for actor and critic).
    return _train("MlpPolicy", STATE_SPACE, policy_kwargs={"net_arch": dict(pi=[256, 256], vf=[256, 256])})


@pytest.fixture(scope="module")
def state_file(state_model, tmp_path_factory):
    return save_agent(state_model, tmp_path_factory.mktemp("agent") / "ppo_state.safetensors", "state")


def _one_line_naming(exc: pytest.ExceptionInfo, path) -> str:
    message = str(exc.value)
    assert "\n" not in message and str(path) in message
    return message


def test_state_agent_round_trip_gives_the_same_deterministic_actions(state_model, state_file):
    agent = load_agent(state_file, "state")
    x = _observations(STATE_SPACE)
    expected, _ = state_model.predict(x, deterministic=True)
    actions, _ = agent.predict(x, deterministic=True)
    assert actions.shape == (100, 1) and np.abs(expected).max() > 0
    np.testing.assert_array_equal(actions, expected)
    single, _ = agent.predict(x[0], deterministic=True)  # one unbatched observation, as gymnasium gives it
    np.testing.assert_array_equal(single, state_model.predict(x[0], deterministic=True)[0])  # BLAS differs by batch size
    meta = json.loads(state_file.with_suffix(".json").read_text())
    assert meta == read_meta(state_file) and meta["policy_class"] == "MlpPolicy" and meta["obs_kind"] == "state"
    assert meta["policy_kwargs"]["net_arch"] == {"pi": [256, 256], "vf": [256, 256]}


def test_cnn_agent_round_trip_gives_the_same_deterministic_actions(tmp_path):
    model = _train("CnnPolicy", IMAGE_SPACE, timesteps=64, n_epochs=1)  # one update: NatureCNN is slow on 2 CPUs
    path = save_agent(model, tmp_path / "ppo_dvs.safetensors", "dvs")
    agent = load_agent(path, "dvs")
    x = _observations(IMAGE_SPACE)
    np.testing.assert_array_equal(agent.predict(x, deterministic=True)[0], model.predict(x, deterministic=True)[0])
    assert agent.meta["observation_space"] == {"kind": "Box", "shape": [1, 84, 84], "dtype": "uint8",
                                               "low": 0.0, "high": 255.0}
    # A shared features extractor is stored once; its other two names are aliases.
    assert all(k.startswith("policy.features_extractor.") for k in set(agent.meta["tensor_aliases"].values()))


def test_observation_normalisation_travels_with_the_agent(tmp_path):
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    venv = VecNormalize(DummyVecEnv([lambda: TinyEnv(STATE_SPACE)]), norm_reward=False, clip_obs=2.0)
    model = _no_log_folder(PPO("MlpPolicy", venv, **TINY_PPO))
    model.learn(total_timesteps=128)
    agent = load_agent(save_agent(model, tmp_path / "norm.safetensors", "state"))
    x = _observations(STATE_SPACE)
    # The loaded agent takes raw observations; SB3's model.predict wants them normalised by the env.
    np.testing.assert_allclose(agent.predict(x, deterministic=True)[0],
                               model.predict(venv.normalize_obs(x), deterministic=True)[0], atol=1e-6)
    assert agent.meta["obs_normalization"] == {"kind": "VecNormalize", "clip_obs": 2.0, "epsilon": venv.epsilon}


def test_loading_never_unpickles(state_model, state_file, monkeypatch):
    import stable_baselines3
    from stable_baselines3.common import save_util

    from gefu_sim.policies.base import SB3Policy

    def refuse(*args, **kwargs):
        raise AssertionError("unpickling on a load path")

    for owner, name in ((pickle, "load"), (pickle, "loads"), (pickle, "Unpickler"), (torch, "load"),
                        (stable_baselines3.PPO, "load"), (save_util, "load_from_zip_file")):
        monkeypatch.setattr(owner, name, refuse)
    x = _observations(STATE_SPACE)
    expected = state_model.predict(x, deterministic=True)[0]
    np.testing.assert_array_equal(load_agent(state_file).predict(x, deterministic=True)[0], expected)
    policy = SB3Policy("ppo", state_file, "state")  # the closed loop's path: trust_pickle is off by default
    np.testing.assert_array_equal(policy.model.predict(x, deterministic=True)[0], expected)


@pytest.fixture(scope="module")
def sb3_zip(state_model, tmp_path_factory):
    path = tmp_path_factory.mktemp("zip") / "downloaded.zip"
    state_model.save(str(path))
    return path


def test_an_sb3_zip_needs_trust(sb3_zip, state_model, tmp_path):
    from gefu_sim.policies.base import SB3Policy

    with pytest.raises(CheckpointError) as exc:
        SB3Policy("ppo", sb3_zip, "state")
    message = _one_line_naming(exc, sb3_zip)
    assert "is an SB3 zip, which loads through pickle and can run code" in message and "--trust-pickle" in message
    renamed = tmp_path / "renamed.safetensors"  # the zip format is recognised by content, not only by name
    renamed.write_bytes(sb3_zip.read_bytes())
    with pytest.raises(CheckpointError, match="is an SB3 zip"):
        SB3Policy("ppo", renamed, "state")
    with pytest.warns(UserWarning, match="through pickle"):
        trusted = SB3Policy("ppo", sb3_zip, "state", trust_pickle=True)
    x = _observations(STATE_SPACE)
    np.testing.assert_array_equal(trusted.model.predict(x, deterministic=True)[0],
                                  state_model.predict(x, deterministic=True)[0])


def test_make_policy_and_the_cli_pass_the_trust_flag_through(sb3_zip):
    from gefu_sim.cli import build_parser
    from gefu_sim.policies.base import make_policy
    from gefu_sim.policies.specs import PolicySpec

    spec = PolicySpec(name="downloaded", type="sb3", description="", obs="state", checkpoint=str(sb3_zip))
    with pytest.raises(CheckpointError, match="--trust-pickle"):
        make_policy(spec)
    with pytest.warns(UserWarning, match="through pickle"):
        assert make_policy(spec, trust_pickle=True).model is not None
    assert build_parser().parse_args(["evaluate", "--policy", "x", "--trust-pickle"]).trust_pickle is True
    assert build_parser().parse_args(["evaluate", "--policy", "x"]).trust_pickle is False


def _rewrite(src, dst, meta_change: dict | None = None, drop: str | None = None):
    tensors = {k: v for k, v in load_tensors(src).items() if k != drop}
    save_tensors(dst, tensors, {**read_meta(src), **(meta_change or {})})
    return dst


@pytest.mark.parametrize("case, expected", [
    ("missing", "agent file not found"),
    ("garbage", "not a readable safetensors checkpoint"),
    ("truncated", "checkpoint"),
    ("gefu_checkpoint", "not an SB3 agent"),
    ("other_obs", "the agent sees 'state' observations"),
    ("other_net", "weights do not fit the MlpPolicy"),
    ("missing_tensor", "weights do not fit the MlpPolicy"),
    ("bad_class", "does not describe a policy"),
])
def test_a_mismatching_or_corrupt_file_is_a_one_line_checkpoint_error(state_file, tmp_path, case, expected):
    path = tmp_path / f"{case}.safetensors"
    obs_kind = "state"
    kwargs = read_meta(state_file)["policy_kwargs"]
    if case == "garbage":
        path.write_bytes(b"\x00not a safetensors file" * 10)
    elif case == "truncated":
        data = state_file.read_bytes()
        path.write_bytes(data[: len(data) // 2])
    elif case == "gefu_checkpoint":
        save_tensors(path, {"w": torch.zeros(2)}, {"format": "gefu-sim checkpoint v1", "architecture": "gefu1"})
    elif case == "other_obs":
        obs_kind = "dvs"
        path = state_file
    elif case == "other_net":
        _rewrite(state_file, path, {"policy_kwargs": {**kwargs, "net_arch": {"pi": [64, 64], "vf": [64, 64]}}})
    elif case == "missing_tensor":
        _rewrite(state_file, path, drop="policy.action_net.weight")
    elif case == "bad_class":
        _rewrite(state_file, path, {"policy_kwargs": {**kwargs, "activation_fn": "os.system"}})
    with pytest.raises(CheckpointError) as exc:
        load_agent(path, obs_kind)
    message = _one_line_naming(exc, path)
    assert expected in message and "gefu-sim baseline train --obs" in message


def test_spaces_survive_json_with_infinite_and_uneven_bounds():
    box = spaces.Box(np.array([-np.inf, 0.0, -1.0], np.float32), np.array([np.inf, 1.0, 2.0], np.float32))
    data = json.loads(json.dumps(space_to_json(box), allow_nan=False))  # strict JSON: no Infinity literals
    assert space_from_json(data) == box
    assert space_from_json(space_to_json(STATE_SPACE)) == STATE_SPACE
    assert space_from_json(space_to_json(IMAGE_SPACE)) == IMAGE_SPACE
    assert space_from_json(space_to_json(spaces.Discrete(3, start=-1))) == spaces.Discrete(3, start=-1)


def test_save_agent_writes_safetensors_only(state_model, tmp_path):
    with pytest.raises(ValueError, match=".safetensors"):
        save_agent(state_model, tmp_path / "agent.zip", "state")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("kwargs", [{"max_timesteps": 0}, {"max_timesteps": -1}, {"chunk": 0},
                                    {"out_name": "ppo.zip"}])
def test_train_baseline_checks_its_arguments_before_building_anything(tmp_path, monkeypatch, kwargs):
    from stable_baselines3.common import vec_env

    from gefu_sim.policies.sb3_train import train_baseline

    def no_env(*args, **kw):
        raise AssertionError("an env was built before the arguments were checked")

    monkeypatch.setattr(vec_env, "SubprocVecEnv", no_env)
    out = tmp_path / kwargs.pop("out_name", "ppo.safetensors")
    with pytest.raises(ValueError):
        train_baseline("state", out, curve_dir=tmp_path, progress=False, **kwargs)
    assert list(tmp_path.iterdir()) == []


def test_write_curve_leaves_only_the_finished_files(tmp_path):
    from gefu_sim.policies.sb3_train import write_curve

    curve = [{"timesteps": 512, "ep_rew_mean": 1.0}, {"timesteps": 1024, "ep_rew_mean": 2.5}]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # matplotlib must pick PNG from the temporary name without complaint
        write_curve(curve, tmp_path / "curves", "ppo")
    assert sorted(p.name for p in (tmp_path / "curves").iterdir()) == ["ppo_curve.csv", "ppo_curve.png"]
    assert (tmp_path / "curves" / "ppo_curve.csv").read_text().splitlines() == [
        "timesteps,ep_rew_mean", "512,1.0", "1024,2.5"]
    assert (tmp_path / "curves" / "ppo_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_an_agent_steers_the_same_road_wheel_angle_on_a_task_with_another_range(state_model, tmp_path):
    """The agent's action ±1 meant the training task's steering range (the country road's
    0.2 rad): on the racetrack (0.45 rad) the policy rescales it, so the wheels turn as far."""
    from gefu_sim.conventions import STEERING_RANGE_RAD
    from gefu_sim.policies.base import EnvControl, SB3Policy

    x = _observations(STATE_SPACE, 8)
    raw, _ = state_model.predict(x, deterministic=True)
    raw = np.clip(raw[:, 0], -1, 1)
    for trained_on in ("country_road", "lane_keeping"):  # the file's range is read, not assumed
        rad = STEERING_RANGE_RAD[trained_on]
        policy = SB3Policy("sb3", save_agent(state_model, tmp_path / f"{trained_on}.safetensors", "state",
                                             max_steer_rad=rad), "state")
        for task in ("country_road", "racetrack"):
            policy.reset(EnvControl(16.0, STEERING_RANGE_RAD[task]), n_envs=8)
            wheels = policy.act({}, {"state": x})[:, 0] * STEERING_RANGE_RAD[task]  # road-wheel rad
            want = np.clip(raw * rad, -STEERING_RANGE_RAD[task], STEERING_RANGE_RAD[task])
            np.testing.assert_allclose(wheels, want, rtol=1e-5, atol=1e-7)
