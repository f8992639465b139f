"""Packaging and the repository's shape: the wheel carries the specs, an installed package runs
from any folder and writes under it, the tracked results stay small, videos play in browsers."""

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import tomllib

import gefu_sim
from gefu_sim.media import video_codec, write_video

ROOT = Path(__file__).resolve().parents[1]


def test_every_subpackage_is_listed_in_pyproject():
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "gefu_sim").rglob("__init__.py")}
    assert found <= listed, f"add {sorted(found - listed)} to [tool.setuptools] packages"


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run([sys.executable, "-m", "pip", "wheel", str(ROOT), "--no-deps", "--no-build-isolation", "-q",
                    "-w", str(out)], check=True, capture_output=True, timeout=300, cwd=out)
    (path,) = out.glob("gefu_sim-*.whl")
    return path


def test_the_wheel_carries_code_and_specs(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    for kind, folder in (("specs_envs", "envs"), ("specs_policies", "policies")):
        shipped = {Path(n).name for n in names if n.startswith(f"gefu_sim/{kind}/") and n.endswith(".toml")}
        assert shipped == {p.name for p in (ROOT / folder).glob("*.toml")}
    modules = {str(p.relative_to(ROOT)) for p in (ROOT / "gefu_sim").rglob("*.py")}
    assert modules <= names


def test_an_installed_package_runs_from_another_folder(wheel, tmp_path):
    site = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(site), str(wheel)],
                   check=True, capture_output=True, timeout=300)
    work = tmp_path / "elsewhere"
    (work / "envs").mkdir(parents=True)
    day = (ROOT / "envs" / "day.toml").read_text().replace('description = "', 'description = "MINE ', 1)
    (work / "envs" / "day.toml").write_text(day)  # a user folder takes precedence, file by file
    env = {**os.environ, "PYTHONPATH": str(site), "SDL_VIDEODRIVER": "dummy"}

    def cli(*args):
        return subprocess.run([sys.executable, "-m", "gefu_sim.cli", *args], capture_output=True, text=True,
                              timeout=120, cwd=work, env=env)

    where = subprocess.run([sys.executable, "-c", "import gefu_sim; print(gefu_sim.__file__)"], capture_output=True,
                           text=True, cwd=work, env=env).stdout
    assert where.startswith(str(site)), where  # the wheel's copy, not the checkout
    r = cli("scenarios")
    assert r.returncode == 0, r.stderr
    rows = dict(line.split(None, 1) for line in r.stdout.splitlines())
    assert set(rows) == {p.stem for p in (ROOT / "envs").glob("*.toml")}
    assert "MINE" in rows["day"] and "MINE" not in rows["night"]
    r = cli("policies")
    assert r.returncode == 0 and "dbl" in r.stdout and "trained: no" in r.stdout, r.stderr
    assert sorted(p.name for p in work.iterdir()) == ["envs"]  # listing writes nothing


def test_outputs_resolve_under_the_current_folder(tmp_path, monkeypatch):
    from gefu_sim.cli import build_parser
    from gefu_sim.pipeline import sim_dirs
    from gefu_sim.policies.specs import load_policy_spec

    monkeypatch.chdir(tmp_path)
    assert load_policy_spec("sb3_ppo_state").checkpoint_path().is_relative_to(tmp_path)
    assert load_policy_spec("dbl").checkpoint_path().is_relative_to(tmp_path)
    assert all(p.is_relative_to(tmp_path) for p in sim_dirs("quick"))
    package = Path(gefu_sim.__file__).parent
    for argv in (["evaluate", "--policy", "dbl"], ["compare"], ["bench"], ["demo"],
                 ["evaluate-offline", "--policy", "dbl", "--data", "x"]):
        out = Path(build_parser().parse_args(argv).out_dir).resolve()
        assert out.is_relative_to(tmp_path) and not out.is_relative_to(package), (argv, out)


def _git(*args) -> str:
    return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, check=True).stdout


def test_tracked_results_stay_under_15_mb():
    files = [ROOT / f for f in _git("ls-files", "results").splitlines()]
    total = sum(f.stat().st_size for f in files if f.exists())
    assert total < 15 * 2**20, f"tracked results/ hold {total / 2**20:.1f} MB; move large outputs to an ignored folder"


def test_only_the_reported_rollout_videos_are_tracked():
    from gefu_sim.report import REPORT_VIDEOS

    folder = "results/closed_loop/videos"
    names = [f"{folder}/{stem}.mp4" for stem in REPORT_VIDEOS] + [f"{folder}/other_policy_day.mp4"]
    ignored = subprocess.run(["git", "check-ignore", "--no-index", *names], cwd=ROOT, capture_output=True,
                             text=True).stdout.split()
    assert ignored == [f"{folder}/other_policy_day.mp4"]  # the report's picks are exactly the tracked ones


def test_mp4_videos_are_h264(tmp_path):
    frames = [np.random.default_rng(k).integers(0, 255, (61, 83, 3), dtype=np.uint8) for k in range(5)]
    assert write_video(tmp_path / "v.mp4", frames, fps=20) == 5
    assert video_codec(tmp_path / "v.mp4") == "h264"
    import av

    with av.open(str(tmp_path / "v.mp4")) as c:  # odd sides lose a row and a column (yuv420p)
        decoded = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    assert len(decoded) == 5 and decoded[0].shape == (60, 82, 3)


def test_the_committed_report_states_every_committed_claim():
    """results/README.md and results/claims.json are written together by the study: every claim's
    sentence (its numbers and verdict) is in the report, so neither was edited without the other."""
    from gefu_sim.evaluation.claims import claim_sentence, validate_claims

    claims = json.loads((ROOT / "results" / "claims.json").read_text())
    validate_claims(claims)
    report = (ROOT / "results" / "README.md").read_text()
    missing = [e["claim"] + " / " + e["condition"] for e in claims["claims"] if claim_sentence(e) not in report]
    assert not missing, f"{len(missing)} claims of claims.json not stated in results/README.md, e.g. {missing[:3]}"
