"""The CLI surface of the sensor core: help, version, `events` end to end, bad input."""

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from gefu_sim.cli import build_parser, main


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "gefu_sim.cli", *args], capture_output=True, text=True, timeout=120)


def test_help_and_version():
    r = run_cli("--version")
    assert r.returncode == 0 and "gefu-sim" in r.stdout
    parser = build_parser()
    for name in parser._subparsers._group_actions[0].choices:  # every subcommand has --help
        with pytest.raises(SystemExit) as exc:
            parser.parse_args([name, "--help"])
        assert exc.value.code == 0


def test_events_on_a_folder_of_frames(tmp_path, capsys):
    frames = tmp_path / "frames"
    frames.mkdir()
    for k in range(6):
        img = np.full((24, 32), 40, np.uint8)
        img[:, 4 + 3 * k : 8 + 3 * k] = 220  # a bright bar moving right
        cv2.imwrite(str(frames / f"{k:03d}.png"), img)
    out = tmp_path / "out.gif"
    assert main(["events", str(frames), "--out", str(out), "--preset", "ideal", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert out.exists() and summary["frames"] == 6 and summary["events"] > 0
    assert 0 < summary["on"] < summary["events"]  # leading edge ON, trailing edge OFF


@pytest.mark.parametrize(
    "args, message",
    [
        (["events", "/no/such/video.mp4", "--out", "x.gif"], "does not exist"),
        (["events", ".", "--out", "x.avi"], "must end in"),
        (["events", ".", "--out", "x.gif", "--preset", "davis999"], "unknown DVS preset"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(args, message):
    from cli_inprocess import run_main

    r = run_main(*args)
    assert r.returncode == 2
    assert message in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
