"""What the closed loop checks before a checkpoint drives: the event window, the sensor, and
whether the checkpoint still matches what its policy spec asks for (model, profile, data)."""

import dataclasses
import re
import sys
from pathlib import Path

import numpy as np
import pytest

from gefu_sim.data.cache import build_cache
from gefu_sim.data.protocol import ProtocolConfig
from gefu_sim.env.scenario import load_scenario
from gefu_sim.errors import CheckpointError, UserError
from gefu_sim.evaluation.closed_loop import env_control
from gefu_sim.models.checkpoint import read_meta
from gefu_sim.models.profiles import get_profile
from gefu_sim.models.train import train_policy
from gefu_sim.pipeline import checkpoint_staleness, ensure_checkpoint
from gefu_sim.policies.base import EnvControl, GefuPolicy
from gefu_sim.policies.specs import PolicySpec

sys.path.insert(0, str(Path(__file__).parent))
from test_models import TINY  # noqa: E402

TINY_PROFILE = get_profile("quick", **TINY)


@pytest.fixture(scope="module")
def tiny_ckpt(tiny_cache, tmp_path_factory):
    path = tmp_path_factory.mktemp("ckpt") / "tiny.safetensors"
    spec = PolicySpec(name="tiny", type="gefu", description="t", strategy="cmb", data=str(tiny_cache),
                      checkpoint=str(path))
    train_policy(spec, tiny_cache, TINY_PROFILE, path, progress=False)
    return spec, path


def test_window_must_be_a_whole_number_of_policy_steps(tiny_ckpt):
    spec, path = tiny_ckpt
    policy = GefuPolicy("tiny", path, "cmb")
    assert policy.model.window_ms == 50.0
    control = EnvControl(16.0, 0.2, step_ms=50.0)
    assert policy.steps_per_window(control) == 1
    assert policy.steps_per_window(dataclasses.replace(control, step_ms=25.0)) == 2  # adapted: two steps summed
    for step_ms in (100.0, 1000 / 30):  # longer than the window, or not a divisor of it
        with pytest.raises(CheckpointError, match="50 ms event windows"):
            policy.check(dataclasses.replace(control, step_ms=step_ms))
    with pytest.raises(CheckpointError, match="346×260 sensor but the scenario's camera is 320×240"):
        policy.check(dataclasses.replace(control, sensor_hw=(240, 320)))
    # a K-frame model keeps one frame per policy step: at 25 ms its frames would be half as far apart
    policy.model.frames = 3
    assert policy.steps_per_window(control) == 1
    with pytest.raises(CheckpointError, match="3 input frames are 50 ms apart"):
        policy.check(dataclasses.replace(control, step_ms=25.0))


def test_summed_steps_equal_the_window_histogram(tiny_ckpt):
    """At 40 Hz a policy step is 25 ms, so a 50 ms model sees the counts of the last two steps."""
    _, path = tiny_ckpt
    policy = GefuPolicy("tiny", path, "cmb")
    policy.reset(EnvControl(16.0, 0.2, step_ms=25.0), n_envs=2)
    rng = np.random.default_rng(0)
    steps = [rng.integers(0, 200, (2, 2, 8, 8)).astype(np.uint8) for _ in range(4)]
    first = policy.window_counts(steps[0])
    np.testing.assert_array_equal(first, steps[0])  # nothing before the episode: zero events
    for k in range(1, 4):
        got = policy.window_counts(steps[k])
        np.testing.assert_array_equal(got, steps[k - 1].astype(np.uint16) + steps[k])
    policy.reset(EnvControl(16.0, 0.2, step_ms=25.0), n_envs=2)  # a new episode forgets the last one's events
    np.testing.assert_array_equal(policy.window_counts(steps[0]), steps[0])


def test_closed_loop_refuses_a_scenario_with_another_step_before_any_work(tiny_ckpt, tmp_path, monkeypatch):
    spec, path = tiny_ckpt
    day = (Path(__file__).parents[1] / "envs" / "day.toml").read_text()
    text = re.sub(r'(?m)^name = .*$', 'name = "day25"\npolicy_hz = 25', day, count=1)
    (tmp_path / "day25.toml").write_text(text)
    sc = load_scenario(tmp_path / "day25.toml")
    assert sc.policy_hz == 25 and env_control(sc).step_ms == 40.0
    (tmp_path / "tiny.toml").write_text(f'type = "gefu"\ndescription = "t"\nstrategy = "cmb"\ncheckpoint = "{path}"\n'
                                        f'data = "{spec.data}"\n')
    from cli_inprocess import run_main

    monkeypatch.chdir(tmp_path)
    r = run_main("evaluate", "--policy", str(tmp_path / "tiny.toml"), "--scenarios", f"day,{tmp_path / 'day25.toml'}",
                 "--out-dir", str(tmp_path / "out"))
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert len(r.stderr.strip().splitlines()) == 1 and "40 ms policy steps" in r.stderr
    assert not (tmp_path / "out").exists()  # checked before the first scenario ran


def test_a_checkpoint_trained_on_other_data_is_stale(tiny_ckpt, tiny_cache, tmp_path, monkeypatch):
    spec, path = tiny_ckpt
    monkeypatch.setattr("gefu_sim.models.profiles.get_profile", lambda name, **kw: TINY_PROFILE)  # for the rebuild
    assert checkpoint_staleness(spec, "quick") is None
    assert ensure_checkpoint(spec, build=False, progress=False) == path

    other = tmp_path / "other.h5"  # the same recordings under another protocol: another fingerprint
    build_cache([tiny_cache.parent / "r0.hdf5", tiny_cache.parent / "r1.hdf5"], other,
                ProtocolConfig(sequence_s=1.0, train_s=0.7, keep_fraction=1.0, seed=7), progress=False)
    stale_spec = dataclasses.replace(spec, data=str(other), checkpoint=str(tmp_path / "stale.safetensors"))
    Path(stale_spec.checkpoint).write_bytes(path.read_bytes())
    assert "other data or an older protocol" in checkpoint_staleness(stale_spec, "quick")
    with pytest.raises(UserError, match="is stale: it was trained on other data.*rebuild it with"):
        ensure_checkpoint(stale_spec, build=False, progress=False)
    ensure_checkpoint(stale_spec, build=True, progress=False)  # default: rebuilt on the spec's data
    assert read_meta(stale_spec.checkpoint)["data_fingerprint"] != read_meta(path)["data_fingerprint"]
    assert checkpoint_staleness(stale_spec, "quick") is None

    # With the data not on this machine, the protocol recorded in the checkpoint is compared.
    absent = dataclasses.replace(spec, data=str(tmp_path / "gone.h5"))
    assert read_meta(path)["protocol"] != ProtocolConfig().to_json()  # the tiny cache's is not today's default
    assert checkpoint_staleness(absent, "quick") == "it was trained with an older data protocol"
