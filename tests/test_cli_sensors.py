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


def test_video_shadows_do_not_fire_on_8_bit_noise():
    """A static video's dark pixels carry ±1 DN of noise: with the simulator's dark level (under
    1 DN after the gamma decode) that fired 137 events/px/s at 2 DN; v2e's 20 DN knee silences it."""
    import numpy as np

    from gefu_sim.sensors.dvs import DVSEmulator
    from gefu_sim.sensors.dvs_config import DVSConfig
    from gefu_sim.sensors.from_video import srgb_to_linear, video_config

    rng = np.random.default_rng(0)
    fps, n, shape = 30, 60, (40, 50)

    def rate(config, noise_dn=1):
        emu = DVSEmulator(shape[1], shape[0], config, seed=0)
        frames = [np.clip(2 + rng.integers(-noise_dn, noise_dn + 1, shape), 0, 255).astype(np.uint8) for _ in range(n)]
        emu.reset(srgb_to_linear(frames[0]), 0)
        events = sum(len(emu.step(srgb_to_linear(f), round(k * 1e6 / fps))) for k, f in enumerate(frames[1:], 1))
        return events / (shape[0] * shape[1]) / ((n - 1) / fps)

    preset = DVSConfig.preset("davis346")
    assert rate(preset) > 20  # what the simulator's dark level gives video
    floor = rate(video_config(preset), noise_dn=0)  # the emulator's own shot noise in the dark, ~1 Hz a pixel
    assert rate(video_config(preset)) < floor + 0.3
