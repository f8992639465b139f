"""The per-episode store and the runner around it: identical rows whatever the env count,
resume after an interrupt, shards that merge into the unsharded run, torn lines dropped."""

import json

import pytest

from gefu_sim.evaluation.closed_loop import evaluate_closed_loop, work_list
from gefu_sim.evaluation.pool import EnvPool
from gefu_sim.evaluation.rollout import INTERVENTION_OFFSET_M
from gefu_sim.evaluation.store import EpisodeStore, merge_stores, read_rows, store_path
from gefu_sim.policies.base import StraightPolicy

SCENARIOS = ["racetrack", "lane_keeping"]  # curved from the start: the rows differ per seed
RUN = dict(episodes=3, seed=100, seconds=1.5, videos=False, progress=False)


def rows_of(result: dict) -> str:
    """The per-episode rows in a canonical text (NaN-safe: NaN != NaN in a dict comparison)."""
    return json.dumps(sorted(result["per_episode"], key=lambda r: (r["scenario"], r["seed"])), sort_keys=True)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The uninterrupted, unsharded run on one env (in this process)."""
    out = tmp_path_factory.mktemp("ref")
    return evaluate_closed_loop(StraightPolicy(), SCENARIOS, n_envs=1, out_dir=out, **RUN), out


def test_work_list_shards_partition_it():
    full = work_list(["a", "b"], 3, 100)
    assert full == [("a", 100), ("a", 101), ("a", 102), ("b", 100), ("b", 101), ("b", 102)]
    for n in (1, 2, 4, 7):
        parts = [work_list(["a", "b"], 3, 100, (i, n)) for i in range(1, n + 1)]
        assert sorted(sum(parts, [])) == sorted(full)  # every episode in exactly one shard


def test_one_and_two_envs_give_identical_rows(reference, tmp_path):
    ref, _ = reference
    two = evaluate_closed_loop(StraightPolicy(), SCENARIOS, n_envs=2, out_dir=tmp_path, **RUN)  # rounds of 2, then 1
    assert rows_of(two) == rows_of(ref)  # bit for bit: each env's episode depends on its seed alone
    assert len({r["mean_abs_offset_m"] for r in ref["per_episode"]}) > 3  # the seeds give different roads


def test_an_interrupted_run_resumes_with_exactly_the_missing_episodes(reference, tmp_path, monkeypatch):
    ref, _ = reference
    real_append, appended = EpisodeStore.append, []

    def crash_after_two(self, row):
        if len(appended) == 2:
            raise KeyboardInterrupt  # an interrupt after two stored episodes
        appended.append(row["seed"])
        real_append(self, row)

    monkeypatch.setattr(EpisodeStore, "append", crash_after_two)
    with pytest.raises(KeyboardInterrupt):
        evaluate_closed_loop(StraightPolicy(), SCENARIOS, n_envs=2, out_dir=tmp_path, **RUN)
    monkeypatch.setattr(EpisodeStore, "append", real_append)
    assert len(read_rows(store_path(tmp_path, "straight"))) == 2
    resumed = evaluate_closed_loop(StraightPolicy(), SCENARIOS, n_envs=2, out_dir=tmp_path, **RUN)
    assert resumed["episodes_run"] == 4 and resumed["episodes_stored"] == 6
    assert rows_of(resumed) == rows_of(ref)
    assert json.dumps(resumed["intervals"], sort_keys=True) == json.dumps(ref["intervals"], sort_keys=True)
    again = evaluate_closed_loop(StraightPolicy(), SCENARIOS, n_envs=2, out_dir=tmp_path, **RUN)
    assert again["episodes_run"] == 0 and len(read_rows(store_path(tmp_path, "straight"))) == 6


def test_changed_settings_never_reuse_old_rows(reference, tmp_path):
    _, out = reference
    longer = evaluate_closed_loop(StraightPolicy(), SCENARIOS, n_envs=1, out_dir=out, **{**RUN, "seconds": 1.0})
    assert longer["episodes_run"] == 6  # another length: another key
    other = evaluate_closed_loop(StraightPolicy(), SCENARIOS, n_envs=1, out_dir=out, policy_fp="retrained", **RUN)
    assert other["episodes_run"] == 6  # other weights: another policy fingerprint


def test_shards_merged_equal_the_unsharded_run(reference, tmp_path):
    ref, _ = reference
    with EnvPool(1, intervention_offset_m=INTERVENTION_OFFSET_M) as pool:  # one pool serves both shards
        for i in (1, 2):
            part = evaluate_closed_loop(StraightPolicy(), SCENARIOS, n_envs=1, out_dir=tmp_path / f"m{i}",
                                        shard=(i, 2), pool=pool, **RUN)
            assert part["episodes_stored"] == 3
    stores = [store_path(tmp_path / f"m{i}", "straight") for i in (1, 2)]
    summary = merge_stores(stores + stores[:1], store_path(tmp_path / "merged", "straight"))  # a duplicate too
    assert summary["rows"] == 6 and summary["duplicates"] == 3
    merged = evaluate_closed_loop(StraightPolicy(), SCENARIOS, n_envs=1, out_dir=tmp_path / "merged", **RUN)
    assert merged["episodes_run"] == 0 and rows_of(merged) == rows_of(ref)


def test_a_torn_last_line_is_dropped_with_a_warning(reference, tmp_path, capsys):
    _, out = reference
    path = store_path(out, "straight")
    good = path.read_bytes()
    torn = tmp_path / "torn.jsonl"
    torn.write_bytes(good + good.splitlines()[0][:40])  # a crash mid-append
    assert len(read_rows(torn)) == len(read_rows(path))
    assert "truncated row dropped" in capsys.readouterr().err
    store = EpisodeStore(torn)  # a resumed run appends after the torn line: its rows stay readable
    row = json.loads(good.splitlines()[0])
    store.append({**row, "seed": 999})
    assert len(read_rows(torn)) == len(read_rows(path)) + 1
    capsys.readouterr()
    garbage = tmp_path / "garbage.jsonl"
    garbage.write_bytes(b'{"not": "a row"}\n' + good)
    assert len(read_rows(garbage)) == len(read_rows(path))
    assert "unreadable row dropped" in capsys.readouterr().err
    first = json.loads(good.splitlines()[0])
    changed = tmp_path / "conflict.jsonl"
    changed.write_bytes(good + (json.dumps({**first, "mean_abs_offset_m": -1.0}) + "\n").encode())
    assert read_rows(changed)[next(iter(read_rows(path)))] == first  # the first is kept
    assert "stored twice with different values" in capsys.readouterr().err


def test_merge_cli_refuses_what_is_not_a_store(tmp_path, monkeypatch):
    from cli_inprocess import run_main

    monkeypatch.chdir(tmp_path)
    r = run_main("merge", str(tmp_path / "none.jsonl"))
    assert r.returncode == 2 and "not a store file" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_merge_keeps_the_target_and_refuses_other_files_before_writing(reference, tmp_path):
    """Merging into an existing store adds to it; a results JSON, an HDF5 file or another policy's
    store is refused with the target untouched (a results JSON used to empty it)."""
    from gefu_sim.errors import UserError

    _, out = reference
    good = store_path(out, "straight").read_bytes()
    lines = good.splitlines(keepends=True)
    target = tmp_path / "store" / "straight.jsonl"
    target.parent.mkdir()
    target.write_bytes(b"".join(lines[:2]))
    part = tmp_path / "part.jsonl"
    part.write_bytes(b"".join(lines[2:]))
    part.write_bytes(lines[2][:30] + b"\n" + b"".join(lines[2:]))  # a torn first line, as a resumed run leaves it
    assert merge_stores([part], target)["rows"] == len(lines)  # the target's two rows kept
    before = target.read_bytes()
    results = tmp_path / "straight.json"
    results.write_text(json.dumps({"policy": "straight", "intervals": {}}))
    other = tmp_path / "other.jsonl"
    other.write_text(json.dumps({**json.loads(lines[0]), "policy": "expert", "policy_fp": "expert"}) + "\n")
    for bad, message in ((results, "is not an episode store"), (other, "the stores hold different policies")):
        with pytest.raises(UserError, match=message):
            merge_stores([bad], target)
        assert target.read_bytes() == before


def test_a_scenario_given_as_a_file_is_stored_under_its_own_name(tmp_path):
    from pathlib import Path

    text = (Path(__file__).parents[1] / "envs" / "racetrack.toml").read_text()
    (tmp_path / "track.toml").write_text(text.replace('name = "racetrack"', 'name = "my_track"', 1))
    r = evaluate_closed_loop(StraightPolicy(), [str(tmp_path / "track.toml")], n_envs=1, out_dir=tmp_path,
                             **{**RUN, "episodes": 1})
    assert list(r["scenarios"]) == ["my_track"] and r["episodes_stored"] == 1
    assert [k.scenario for k in read_rows(store_path(tmp_path, "straight"))] == ["my_track"]
    with pytest.raises(ValueError, match="two scenarios are named 'racetrack'"):
        evaluate_closed_loop(StraightPolicy(), ["racetrack", str(Path(__file__).parents[1] / "envs" / "racetrack.toml")],
                             n_envs=1, out_dir=None, **RUN)
