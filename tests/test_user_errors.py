"""The error rule, through the real CLI: every error a user can cause is one line on stderr,
exit code 2, no traceback, and nothing written where the command would write."""

import os
import re
from pathlib import Path

import numpy as np
import pytest

from gefu_sim.cli import main
from gefu_sim.media import write_video


@pytest.fixture
def workspace(tmp_path, monkeypatch):
    """An empty current folder holding the inputs the cases name (all outputs would land here)."""
    monkeypatch.chdir(tmp_path)
    frames = [np.full((24, 32, 3), 40 + 20 * k, np.uint8) for k in range(4)]
    write_video(tmp_path / "clip.mp4", frames, fps=10)
    (tmp_path / "corrupt.h5").write_bytes(b"\x00not an hdf5 file at all" * 10)
    (tmp_path / "broken.toml").write_text("name = 'x'\ndescription = [unclosed\n")
    day = (Path(__file__).parents[1] / "envs" / "day.toml").read_text()
    (tmp_path / "bad_value.toml").write_text(re.sub(r"speed_kmh = [0-9.]+", "speed_kmh = -5", day))
    (tmp_path / "typo_policy.toml").write_text('type = "gefu"\ndescription = "x"\nstrategy = "cmb"\nstratgy = "dvs"\n')
    (tmp_path / "results" / "closed_loop").mkdir(parents=True)
    (tmp_path / "results" / "closed_loop" / "expert.json").write_text("")
    (tmp_path / "results" / "closed_loop" / "straight.json").write_text("{not json")
    (tmp_path / "results" / "closed_loop" / "cmb.json").write_text('{"x": 1}')  # JSON, but not a result
    (tmp_path / "binary.toml").write_bytes(b"\xff\xfe\x00binary")
    (tmp_path / "folder.toml").mkdir()
    (tmp_path / "a_file").write_text("")
    (tmp_path / "bad_template.toml").write_text('type = "gefu"\ndescription = "x"\nstrategy = "cmb"\n'
                                                'checkpoint = "checkpoints/{nme}.safetensors"\n')
    return tmp_path


def snapshot(root: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in root.rglob("*") if p.is_file() or p.is_dir()}


CASES = [
    # (argv, a phrase the message must hold)
    (["evaluate", "--policy", "expert", "--seconds", "4000"], "--seconds"),
    (["evaluate", "--policy", "expert", "--seconds", "nan"], "--seconds"),
    (["evaluate", "--policy", "expert", "--episodes", "0"], "--episodes"),
    (["evaluate", "--policy", "expert", "--envs", "0"], "--envs"),
    (["evaluate", "--policy", "expert", "--shard", "3/2"], "--shard"),
    (["evaluate", "--policy", "expert", "--shard", "half"], "--shard"),
    (["evaluate", "--policy", "expert", "--backend", "spark"], "--backend"),
    (["merge", "missing.jsonl"], "not a store file"),
    (["evaluate", "--policy", "nope"], "unknown policy 'nope'"),
    (["evaluate", "--policy", "expert", "--study", "nope"], "unknown study 'nope'"),
    (["reproduce", "--study", "nope"], "unknown study 'nope'"),
    (["evaluate", "--policy", "expert", "--scenarios", "day,nope"], "unknown scenario 'nope'"),
    (["evaluate", "--policy", "typo_policy.toml"], "stratgy"),
    (["evaluate", "--policy", "cmb", "--no-build"], "checkpoint"),
    (["evaluate", "--policy", "expert", "--scenarios", "broken.toml"], "not valid TOML"),
    (["evaluate", "--policy", "expert", "--scenarios", "bad_value.toml"], "speed_kmh"),
    (["events", "clip.mp4", "--out", "o.mp4", "--fps", "0"], "--fps"),
    (["events", "missing.mp4", "--out", "o.mp4"], "does not exist"),
    (["events", "clip.mp4", "--out", "o.avi"], "must end in"),
    (["events", "clip.mp4", "--out", "o.mp4", "--preset", "davis999"], "unknown DVS preset"),
    (["render", "--seconds", "0", "--out", "r.mp4"], "--seconds"),
    (["render", "--seconds", "0", "--out", "r.gif"], "--seconds"),
    (["render", "--seconds", "-1", "--out", "r.png"], "--seconds"),
    (["render", "--out", "r.webm"], "must end in"),
    (["render", "--scenario", "nope", "--out", "r.mp4"], "unknown scenario"),
    (["baseline", "train", "--timesteps", "-1"], "--timesteps"),
    (["baseline", "train", "--algo", "sac"], "only ppo"),
    (["collect", "--scenario", "day", "--minutes", "0"], "--minutes"),
    (["collect", "--scenario", "nope"], "unknown scenario"),
    (["dataset", "build", "corrupt.h5", "--crop", "300", "--out", "c.h5"], "--crop"),
    (["dataset", "build", "corrupt.h5", "--window", "0ms", "--out", "c.h5"], "window"),
    (["dataset", "build", "corrupt.h5", "--window", "fast", "--out", "c.h5"], "--window"),
    (["dataset", "build", "missing.h5", "--out", "c.h5"], "missing.h5"),
    (["dataset", "build", "corrupt.h5", "--out", "c.h5"], "corrupt.h5"),
    (["dataset", "info", "corrupt.h5"], "corrupt.h5"),
    (["dataset", "info", "missing.h5"], "missing.h5"),
    (["dataset", "show", "corrupt.h5", "--at", "1", "--out", "s.png"], "corrupt.h5"),
    (["train", "--policy", "expert", "--data", "corrupt.h5"], "baseline train"),
    (["train", "--policy", "cmb", "--data", "missing.h5"], "missing.h5"),
    (["train", "--policy", "cmb", "--data", "corrupt.h5"], "corrupt.h5"),
    (["train", "--policy", "cmb", "--data", "corrupt.h5", "--epochs", "0"], "--epochs"),
    (["train", "--policy", "cmb", "--data", "corrupt.h5", "--weights", "nope.pth"], "nope.pth"),
    (["evaluate-offline", "--policy", "cmb", "--data", "missing.h5"], "checkpoint"),
    (["compare", "--policies", "expert"], "expert.json"),
    (["compare", "--policies", "straight"], "straight.json"),
    (["compare", "--policies", "dbl"], "gefu-sim evaluate --policy dbl"),
    (["compare", "--policies", "cmb"], "cmb.json: not a closed-loop result"),
    (["compare", "--policies", ","], "names nothing"),
    (["evaluate", "--policy", "expert", "--scenarios", ","], "names nothing"),
    (["evaluate-offline", "--policy", ",", "--data", "corrupt.h5"], "names nothing"),
    (["collect", "--scenario", ","], "names nothing"),
    (["evaluate", "--policy", "expert", "--scenarios", "binary.toml"], "binary.toml: not UTF-8 text"),
    (["evaluate", "--policy", "expert", "--scenarios", "folder.toml"], "folder.toml: unreadable"),
    (["evaluate", "--policy", "bad_template.toml"], "uses only {name} and {profile}"),
    (["evaluate-offline", "--policy", "cmb", "--data", "corrupt.h5", "--bootstrap", "0"], "--bootstrap"),
    (["render", "--seed", "-1", "--out", "r.png"], "--seed"),
    (["dataset", "build", "corrupt.h5", "--seed", "-1", "--out", "c.h5"], "--seed"),
    (["baseline", "train", "--scenario", "nope", "--out", "a.safetensors"], "unknown scenario"),
    (["merge", "results/closed_loop/straight.json"], "is not an episode store"),
    (["events", "clip.mp4", "--out", "a_file/x.gif"], "a_file"),
    (["bench", "sensors", "--repeats", "0"], "--repeats"),
    (["reproduce", "--profile", "huge"], "--profile"),
    (["nonsense"], "invalid choice"),
]


@pytest.mark.parametrize("argv, phrase", CASES, ids=[" ".join(a) for a, _ in CASES])
def test_user_error_is_one_line_exit_2_and_writes_nothing(workspace, capfd, argv, phrase):
    before = snapshot(workspace)
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse exits on its own errors
        code = exc.code
    out, err = capfd.readouterr()
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2, (out, err)
    assert "Traceback" not in err
    assert len(lines) == 1, err
    assert lines[0].startswith("gefu-sim") and "error:" in lines[0]
    assert phrase in lines[0], lines[0]
    assert snapshot(workspace) == before, "a failed command left files behind"


def test_the_rule_holds_in_a_real_process(workspace):
    """The same rule seen from outside: the console script's exit code and stderr."""
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "gefu_sim.cli", "evaluate", "--policy", "expert", "--seconds", "4000"],
                       capture_output=True, text=True, timeout=120, env={**os.environ, "SDL_VIDEODRIVER": "dummy"})
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "--seconds" in r.stderr


@pytest.mark.parametrize("argv", [["evaluate", "--policy", "nope"], ["evaluate", "--policy", "expert", "--scenarios", "moon"],
                                  ["compare", "--policies", "nope"]])
def test_a_bad_policy_or_scenario_is_refused_before_torch_is_imported(argv):
    """Naming the policies and scenarios needs no torch: a typo answers in under a second, not
    after the ~6 s that torch, torchvision and the simulator take to import."""
    import subprocess
    import sys

    code = f"import sys; from gefu_sim.cli import main; rc = main({argv!r}); print(rc, 'torch' in sys.modules)"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.stdout.split() == ["2", "False"], (r.stdout, r.stderr[-2000:])
