"""`gefu-sim collect | dataset build|info|show`: recordings and caches."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from gefu_sim.cli.common import name_list, number, parse_window_ms
from gefu_sim.conventions import DART_NOISE_STD
from gefu_sim.data.ddd17_format import DVS_SHAPE
from gefu_sim.errors import UserError


def _cmd_collect(args: argparse.Namespace) -> int:
    from gefu_sim.data.collect import collect

    try:
        noise = args.noise if args.noise is not None else (0.0 if args.split == "test" else DART_NOISE_STD)
        results = collect(name_list(args.scenario, "--scenario"), args.minutes, Path(args.out), seed=args.seed,
                          noise_std=noise, split=args.split)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    print(f"{'recording':<40} {'s':>6} {'events':>12} {'frames':>7} {'steer min/max (deg)':>20} {'interventions':>13}")
    for r in results:
        print(f"{r['path']:<40} {r['seconds']:>6.1f} {r['events']:>12,} {r['frames']:>7} "
              f"{r['steering_deg_min']:>9.1f} {r['steering_deg_max']:>9.1f} {r['interventions']:>13}")
    return 0


def _cmd_dataset(args: argparse.Namespace) -> int:
    from gefu_sim.data import inspect

    if args.action == "build":
        from gefu_sim.data.cache import add_representation, build_cache, expand_sources, require_raw
        from gefu_sim.data.protocol import ProtocolConfig
        from gefu_sim.sensors.event_representations import REPRESENTATIONS

        try:
            cfg = ProtocolConfig(window_ms=parse_window_ms(args.window), lookahead_ms=args.lookahead_ms, seed=args.seed)
        except ValueError as exc:
            raise UserError(f"dataset build: {exc}") from None
        extra = [r for r in (args.representations or "").split(",") if r]
        unknown = [r for r in extra if r not in REPRESENTATIONS]
        if unknown:
            raise UserError(f"dataset build: unknown representation {unknown[0]!r}; choose from {', '.join(REPRESENTATIONS)}")
        if extra:  # checked before the cache is built: an export cannot give any
            require_raw(expand_sources(args.sources), extra[0])
        summary = build_cache(args.sources, args.out, cfg, crop_px=args.crop, rotate180=args.rotate180)
        for name in extra:
            add_representation(args.out, name)
        print(json.dumps(summary) if args.json else
              f"wrote {summary['out']}: {summary['samples']} samples from {summary['recordings']} recording(s) "
              f"(train {summary['train']}, test {summary['test']}, dropped {summary['dropped']}, "
              f"too slow to score {summary['test_slow']}), "
              f"{summary['events']:,} events")
    elif args.action == "info":
        d = inspect.info(args.path)
        print(json.dumps(d) if args.json else inspect.format_info(d))
    else:
        print(f"wrote {inspect.show(args.path, args.at, args.out)}")
    return 0


def add_parsers(sub) -> None:
    p = sub.add_parser("collect", help="record expert drives (with DART noise) as DDD17-format raw recordings")
    p.add_argument("--scenario", required=True, help="comma-separated scenario names, e.g. day,night,tunnel")
    p.add_argument("--minutes", type=number(float, 0, 24 * 60, lo_open=True, unit="min"), default=1.0,
                   help="per scenario (rounded up to 6.4 s signal chunks)")
    p.add_argument("--out", default="data/sim", help="output folder (default data/sim)")
    p.add_argument("--seed", type=number(int, 0), default=0)
    p.add_argument("--noise", type=number(float, 0, 1), default=None,
                   help=f"std of the steering perturbation (normalised action; default {DART_NOISE_STD}, 0 with --split test)")
    p.add_argument("--split", choices=["train", "test"], default=None,
                   help="make every window of the recordings this split (test: a noise-free drive); "
                        "default: the DDD17 protocol's split inside each recording")
    p.set_defaults(func=_cmd_collect)

    p = sub.add_parser("dataset", help="build, inspect and draw DDD17 recordings, exports and caches")
    dsub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    b = dsub.add_parser("build", help="recordings (raw or export, files or folders) -> training cache")
    b.add_argument("sources", nargs="+")
    b.add_argument("--window", default="50ms", help="event window, e.g. 10ms, 25ms, 50ms, 100ms, 200ms")
    b.add_argument("--lookahead-ms", type=number(float, 0, 5000, unit="ms"), default=0.0,
                   help="label look-ahead (Maqueda et al. use ~300 ms)")
    b.add_argument("--crop", type=number(int, 1, min(DVS_SHAPE)), default=200,
                   help=f"centre crop side in pixels (at most the sensor's height, {min(DVS_SHAPE)})")
    b.add_argument("--rotate180", action="store_true", help="DDD20 Ford Focus recordings (camera upside down)")
    b.add_argument("--seed", type=number(int, 0), default=0, help="balancing seed")
    b.add_argument("--representations", default="", metavar="NAMES",
                   help="also store temporal event inputs: voxel, time_surface (comma-separated; training a "
                        "policy that reads one adds it when missing)")
    b.add_argument("--out", required=True)
    b.add_argument("--json", action="store_true")
    i = dsub.add_parser("info", help="what a recording, export or cache holds")
    i.add_argument("path")
    i.add_argument("--json", action="store_true")
    s = dsub.add_parser("show", help="draw the APS frame, event frame and signals at a time")
    s.add_argument("path")
    s.add_argument("--at", type=number(float, 0), required=True, help="seconds from the start")
    s.add_argument("--out", required=True, help="PNG path")
    for q in (b, i, s):
        q.set_defaults(func=_cmd_dataset)
