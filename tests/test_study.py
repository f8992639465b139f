"""Study definitions (studies/*.toml): one file names what a study trains, records and drives."""

from __future__ import annotations

import pytest

from gefu_sim.config import ConfigError
from gefu_sim.evaluation.closed_loop import DEFAULT_SCENARIOS, TRACK_SCENARIOS
from gefu_sim.study import PROFILE_STUDY, load_study, profile_study, study_names


def test_shipped_studies_load_and_the_defaults_agree_with_the_quick_study():
    assert {"quick", "full"} <= set(study_names())
    quick = load_study("quick")
    assert quick.profile == "quick" and quick.conditions == DEFAULT_SCENARIOS and quick.tracks == ()
    assert quick.scenarios == DEFAULT_SCENARIOS and len(quick.training_seeds) >= 3
    assert quick.seeds_of("dbl") == quick.training_seeds and quick.seeds_of("expert") == (0,)
    assert all(quick.seeds_of(m) == quick.training_seeds[:1] for m in quick.single_seed_models)
    assert {"aps", "dvs", "cmb", "dbl"} <= set(quick.models) and {"expert", "straight"} <= set(quick.baselines)
    full = load_study("full")
    assert full.tracks == TRACK_SCENARIOS and full.single_seed_models == ()
    assert full.profile == "paper" and full.closed_loop.episodes >= 10  # tens of episodes per condition, for a cluster
    for profile, name in PROFILE_STUDY.items():
        assert profile_study(profile).name == name


def test_the_pipeline_records_the_studys_conditions():
    from gefu_sim.pipeline import recording_plan

    quick = load_study("quick")
    plan = recording_plan("quick")
    assert [r.scenario for r in plan if r.split == "train"] == list(quick.conditions)
    assert {r.minutes for r in plan if r.split == "test"} == {quick.data.test_minutes}


@pytest.mark.parametrize("text, message", [
    ('profile = "huge"\nconditions = ["day"]\nmodels = ["aps"]', "profile"),
    ('profile = "quick"\nconditions = ["moon"]\nmodels = ["aps"]', "moon"),
    ('profile = "quick"\nconditions = ["day"]\nmodels = ["nope"]', "nope"),
    ('profile = "quick"\nconditions = ["day", "day"]\nmodels = ["aps"]', "repeats"),
    ('profile = "quick"\nconditions = "day"\nmodels = ["aps"]', "must be a list"),
    ('profile = "quick"\nconditions = ["day"]\nmodels = ["aps"]\n[closed_loop]\nepisodes = 0', "episodes"),
    ('profile = "quick"\nconditions = ["day"]\nmodels = ["aps"]\n[data]\ntrain_minutes = -1', "train_minutes"),
    ('profile = "quick"\nconditions = ["day"]\nmodels = ["aps"]\ncolour = "red"', "colour"),
    ('profile = "quick"\nconditions = ["day"]\nmodels = ["aps"]\ntraining_seeds = [0, 0]', "training_seeds"),
    ('profile = "quick"\nconditions = ["day"]\nmodels = ["aps"]\nsingle_seed_models = ["dbl"]', "single_seed_models"),
])
def test_a_bad_study_file_is_one_clear_error(tmp_path, text, message):
    path = tmp_path / "s.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message):
        load_study(path)


def test_an_unknown_study_names_the_choices():
    with pytest.raises(ConfigError, match="quick"):
        load_study("nope")


def test_each_training_seed_has_its_own_checkpoint_and_name():
    from gefu_sim.policies.base import make_policy, seed_name
    from gefu_sim.policies.specs import load_policy_spec

    spec = load_policy_spec("dbl")
    base = spec.checkpoint_path("quick")
    assert spec.checkpoint_path("quick", training_seed=0) == base
    assert spec.checkpoint_path("quick", training_seed=2) == base.with_name(f"{base.stem}_seed2{base.suffix}")
    assert seed_name("dbl", 0) == "dbl" and seed_name("dbl", 2) == "dbl_seed2"
    assert make_policy(load_policy_spec("expert")).training_seed is None  # not a trained model


def test_closed_loop_rows_carry_the_training_seed_and_the_study_pools_them():
    import gefu_sim  # noqa: F401
    from gefu_sim.evaluation.closed_loop import evaluate_closed_loop
    from gefu_sim.policies.base import ExpertPolicy
    from gefu_sim.reproduce import study_rows

    policy = ExpertPolicy()
    policy.training_seed = 2
    result = evaluate_closed_loop(policy, ["day"], episodes=1, seconds=1.0, n_envs=1, out_dir=None, progress=False)
    row = result["per_episode"][0]
    assert row["training_seed"] == 2 and "training_seed" not in result["intervals"]["day"]

    study = load_study("quick")
    study = type(study)(**{**study.__dict__, "training_seeds": (0, 1), "models": ("dbl",), "baselines": ("expert",),
                           "single_seed_models": ()})
    closed = {"dbl": {"per_episode": [{"scenario": "day", "seed": 100, "training_seed": 0}]},
              "dbl_seed1": {"per_episode": [{"scenario": "day", "seed": 100, "training_seed": 1}]},
              "expert": {"per_episode": [{"scenario": "day", "seed": 100}]}}
    rows = study_rows(study, closed)
    assert sorted(r["training_seed"] for r in rows["dbl"]) == [0, 1] and len(rows["expert"]) == 1


def test_a_study_runs_its_sweeps_with_its_profile_and_episodes():
    from gefu_sim.study import study_sweep
    from gefu_sim.sweep.config import load_sweep

    quick, full = load_study("quick"), load_study("full")
    assert {"illuminance", "sun_elevation", "speed", "standstill", "dvs_noise"} <= set(full.sweeps)
    q, f = study_sweep(quick, "speed"), study_sweep(full, "speed")
    assert q.profile == "quick" and q.closed_loop == load_sweep("speed").closed_loop  # the file's own size
    assert f.profile == "paper" and f.closed_loop.episodes == full.sweep_episodes == 20
    assert set(q.policies) <= set(quick.models)
