"""PPO baseline training resumes after an interrupt: the resumed run ends with the weights and
the curve of a run that was never interrupted, a corrupt resume file is refused in one line, and
training leaves no log folders behind."""

from __future__ import annotations

import json
import tempfile

import pytest
import torch

from gefu_sim.errors import CheckpointError
from gefu_sim.models.checkpoint import load_tensors, read_meta, resume_state_path
from gefu_sim.policies import sb3_resume, sb3_train

# 2 chunks of one 128-step rollout each, 1 env, a 1 s check: the smallest run with a chunk boundary
SMALL = dict(max_timesteps=256, chunk=128, n_envs=1, check_s=1.0, progress=False)


def _train(out, **kwargs):
    return sb3_train.train_baseline("state", out, **{**SMALL, **kwargs})


@pytest.mark.slow
def test_an_interrupted_baseline_training_resumes_to_the_uninterrupted_weights(tmp_path, monkeypatch):
    monkeypatch.setattr(sb3_train, "KEEPS_LANE_M", -1.0)  # a check no agent passes: each run spends its budget
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))  # where SB3's default logger would write
    (tmp_path / "tmp").mkdir()
    whole = _train(tmp_path / "whole.safetensors")
    assert [c["timesteps"] for c in whole["curve"]] == [128, 256]

    out = tmp_path / "cut.safetensors"
    real_check, calls = sb3_train.lane_keeping_check, []

    def check_then_interrupt(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:  # chunk 2 trained, its check never finishes: the resume file holds chunk 1
            raise KeyboardInterrupt
        return real_check(*args, **kwargs)

    monkeypatch.setattr(sb3_train, "lane_keeping_check", check_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        _train(out)
    assert not out.exists() and resume_state_path(out).exists()
    resumed_checks = []

    def counted_check(*args, **kwargs):
        resumed_checks.append(1)
        return real_check(*args, **kwargs)

    monkeypatch.setattr(sb3_train, "lane_keeping_check", counted_check)
    resumed = _train(out)

    assert len(resumed_checks) == 1  # only chunk 2 was trained again: the run resumed, it did not start over
    # the curves as JSON: a chunk in which no episode ended has NaN means, and NaN != NaN
    assert json.dumps(resumed["curve"]) == json.dumps(whole["curve"]) and resumed["timesteps"] == 256
    a, b = load_tensors(tmp_path / "whole.safetensors"), load_tensors(out)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert not resume_state_path(out).exists()  # a finished training leaves only the agent
    assert read_meta(out)["max_steer_rad"] == 0.2  # the country road's range, for SB3Policy to convert
    assert list((tmp_path / "tmp").iterdir()) == []  # and no SB3-<time> log folders


def test_a_cnn_policys_shared_extractor_goes_through_the_resume_file(tmp_path):
    """CnnPolicy holds one features extractor under three state_dict keys, which safetensors
    refuses to write as such; the resume file keeps it once and restores all three."""
    from stable_baselines3 import PPO

    from gefu_sim.models.checkpoint import read_meta
    from test_sb3_io import IMAGE_SPACE, TINY_PPO, TinyEnv, _no_log_folder

    trained = _no_log_folder(PPO("CnnPolicy", TinyEnv(IMAGE_SPACE), **TINY_PPO))
    trained.learn(total_timesteps=64)
    path = tmp_path / "cnn.resume.safetensors"
    sb3_resume.save_resume(path, trained, {"what": "test"}, [{"timesteps": 64}])
    fresh = _no_log_folder(PPO("CnnPolicy", TinyEnv(IMAGE_SPACE), **{**TINY_PPO, "seed": 1}))
    assert sb3_resume.restore(fresh, path, read_meta(path)) == [{"timesteps": 64}]
    a, b = trained.policy.state_dict(), fresh.policy.state_dict()
    assert any(k.startswith("pi_features_extractor.") for k in a)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    sa, sb = trained.policy.optimizer.state_dict()["state"], fresh.policy.optimizer.state_dict()["state"]
    assert sa.keys() == sb.keys() and all(torch.equal(sa[i]["exp_avg_sq"], sb[i]["exp_avg_sq"]) for i in sa)
    assert fresh.num_timesteps == trained.num_timesteps == 64


def test_a_corrupt_resume_file_is_refused_before_any_env_starts(tmp_path, monkeypatch):
    from stable_baselines3.common import vec_env

    def no_env(*args, **kw):
        raise AssertionError("an env was built before the resume file was read")

    monkeypatch.setattr(vec_env, "SubprocVecEnv", no_env)
    monkeypatch.setattr(vec_env, "DummyVecEnv", no_env)
    out = tmp_path / "ppo.safetensors"
    resume_state_path(out).write_bytes(b"not a safetensors file")
    with pytest.raises(CheckpointError, match="delete it or pass --no-resume"):
        _train(out)
    assert not out.exists()


def test_no_resume_starts_over_past_a_corrupt_resume_file(tmp_path, monkeypatch):
    from stable_baselines3.common import vec_env

    class Reached(Exception):
        pass

    def reached(*args, **kw):
        raise Reached

    monkeypatch.setattr(vec_env, "DummyVecEnv", reached)
    out = tmp_path / "ppo.safetensors"
    resume_state_path(out).write_bytes(b"not a safetensors file")
    with pytest.raises(Reached):  # past the resume file, building the envs of a fresh run
        _train(out, resume=False)


def test_the_cli_names_the_corrupt_resume_file_and_the_fix(tmp_path):
    from cli_inprocess import run_main

    out = tmp_path / "ppo.safetensors"
    resume_state_path(out).write_bytes(b"not a safetensors file")
    r = run_main("baseline", "train", "--obs", "state", "--out", str(out))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "ppo.resume.safetensors" in r.stderr and "--no-resume" in r.stderr and len(r.stderr.strip().splitlines()) == 1
