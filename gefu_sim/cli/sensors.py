"""`gefu-sim events | demo | scenarios | render`: sensors and scenes."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from gefu_sim.cli.common import number
from gefu_sim.conventions import MAX_EPISODE_S
from gefu_sim.errors import UserError


def _cmd_events(args: argparse.Namespace) -> int:
    from gefu_sim.media import check_video_path
    from gefu_sim.sensors import DVSConfig
    from gefu_sim.sensors.from_video import events_video

    try:
        out = check_video_path(args.out)
        config = DVSConfig.preset(args.preset)
        summary = events_video(Path(args.source), out, config, fps=args.fps, seed=args.seed)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    print(json.dumps(summary) if args.json else (
        f"wrote {summary['out']}: {summary['frames']} frames at {summary['fps']:.3g} fps, "
        f"{summary['events']:,} events ({summary['on']:,} ON)"))
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from gefu_sim.demo import sensor_demo
    from gefu_sim.env.preview import demo
    from gefu_sim.env.scenario import load_scenario, scenario_names

    try:  # every scenario the stills show, before the first file is written
        for name in scenario_names():
            load_scenario(name)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    for path in sensor_demo(Path(args.out_dir)) + demo(Path(args.out_dir), seed=args.seed):
        print(f"wrote {path}")
    return 0


def _cmd_scenarios(args: argparse.Namespace) -> int:
    from gefu_sim.env.scenario import load_scenario, scenario_names

    rows = []
    for name in scenario_names():
        try:
            sc = load_scenario(name)
        except ValueError as exc:
            raise UserError(str(exc)) from None
        rows.append({"name": name, "task": sc.task, "description": sc.description})
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        width = max(len(r["name"]) for r in rows)
        for r in rows:
            print(f"{r['name']:<{width}}  {r['task']:<12}  {r['description']}")
    return 0


def _cmd_render(args: argparse.Namespace) -> int:
    from gefu_sim.env.preview import render_video, still
    from gefu_sim.env.scenario import load_scenario
    from gefu_sim.media import check_video_path

    try:
        scenario = load_scenario(args.scenario)
        out = Path(args.out)
        if out.suffix.lower() == ".png":
            print(f"wrote {still(scenario, args.seconds, out, args.seed)}")
            return 0
        check_video_path(out)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    summary = render_video(scenario, args.seconds, out, args.seed)
    print(f"wrote {summary['out']}: {summary['frames']} frames ({summary['seconds']:.1f} s) of {summary['scenario']}")
    return 0


def add_parsers(sub) -> None:
    p = sub.add_parser("events", help="emulate DVS events for a video or a folder of frames")
    p.add_argument("source", help="video file (.mp4, .avi, ...) or folder of images, in display (sRGB) encoding")
    p.add_argument("--out", required=True, help="output .mp4 or .gif: grayscale | ON/OFF event frame")
    p.add_argument("--preset", default="davis346", help="DVS preset: ideal or davis346 (default)")
    p.add_argument("--fps", type=number(float, 0, 10_000, lo_open=True), default=None,
                   help="frame rate of a folder of images (default 30) or to override the video's")
    p.add_argument("--seed", type=number(int, 0), default=0)
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=_cmd_events)

    p = sub.add_parser("demo", help="sensor demo, a still of every scenario and a night video (results/media/)")
    p.add_argument("--out-dir", default="results/media")
    p.add_argument("--seed", type=number(int, 0), default=0)
    p.set_defaults(func=_cmd_demo)

    p = sub.add_parser("scenarios", help="list the closed-loop conditions in envs/")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_scenarios)

    p = sub.add_parser("render", help="drive a scenario with the expert and write APS | DVS | top-down")
    p.add_argument("--scenario", default="day", help="a name from `gefu-sim scenarios` or a .toml path")
    p.add_argument("--seconds", type=number(float, 0, MAX_EPISODE_S, lo_open=True, unit="s"), default=10.0)
    p.add_argument("--out", required=True, help=".gif or .mp4 video, or .png for one still at the end")
    p.add_argument("--seed", type=number(int, 0), default=0)
    p.set_defaults(func=_cmd_render)
