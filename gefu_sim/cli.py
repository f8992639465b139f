"""The `gefu-sim` command. Each subcommand parses its arguments here and calls one
function of the package; user-caused errors become one line on stderr and exit code 2."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from gefu_sim import __version__
from gefu_sim.conventions import EVALUATION_SEED
from gefu_sim.errors import UserError

REPO_ROOT = Path(__file__).resolve().parent.parent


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


def _parse_window_ms(text: str) -> float:
    t = text.strip().lower()
    try:
        if t.endswith("ms"):
            return float(t[:-2])
        if t.endswith("s"):
            return float(t[:-1]) * 1000
        return float(t)
    except ValueError:
        raise UserError(f"--window {text!r} is not a duration; write e.g. 50ms or 0.05s") from None


def _cmd_collect(args: argparse.Namespace) -> int:
    from gefu_sim.data.collect import collect

    if args.minutes <= 0:
        raise UserError(f"--minutes {args.minutes} must be > 0")
    try:
        results = collect([s for s in args.scenario.split(",") if s], args.minutes, Path(args.out), seed=args.seed,
                          noise_std=args.noise)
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
        from gefu_sim.data.cache import build_cache
        from gefu_sim.data.protocol import ProtocolConfig

        try:
            cfg = ProtocolConfig(window_ms=_parse_window_ms(args.window), lookahead_ms=args.lookahead_ms, seed=args.seed)
        except ValueError as exc:
            raise UserError(f"dataset build: {exc}") from None
        summary = build_cache(args.sources, args.out, cfg, crop_px=args.crop, rotate180=args.rotate180)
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


def _load_spec(name: str):
    from gefu_sim.policies.specs import load_policy_spec

    try:
        return load_policy_spec(name)
    except ValueError as exc:
        raise UserError(str(exc)) from None


def _cmd_train(args: argparse.Namespace) -> int:
    from gefu_sim.models.profiles import get_profile
    from gefu_sim.models.train import train_policy

    spec = _load_spec(args.policy)
    if spec.type != "gefu":
        raise UserError(f"policy {spec.name} is of type {spec.type}; `gefu-sim train` trains GEFU/PilotNet policies "
                        f"(SB3 baselines: `gefu-sim baseline train`)")
    try:
        overrides = {k: v for k, v in (("epochs", args.epochs), ("batch_size", args.batch_size)) if v is not None}
        profile = get_profile(args.profile or spec.profile, **overrides)
        if args.bf16:
            profile = get_profile(profile.name, **{**overrides, "bf16": args.bf16})
    except ValueError as exc:
        raise UserError(str(exc)) from None
    if args.weights and not Path(args.weights).exists():
        raise UserError(f"--weights {args.weights}: ImageNet weights file not found")
    checkpoint = Path(args.out) if args.out else spec.checkpoint_path(profile.name)
    try:
        summary = train_policy(spec, args.data, profile, checkpoint, seed=args.seed, resume=not args.no_resume,
                               imagenet_weights=args.weights)
    except ValueError as exc:
        raise UserError(f"train {spec.name}: {exc}") from None
    if int(__import__("os").environ.get("RANK", "0")) == 0:
        print(json.dumps(summary) if args.json else
              f"wrote {summary['checkpoint']} after {summary['epochs']} epochs "
              f"(best validation loss {summary['best_val_loss']:.4f}; log {summary['log']})")
    return 0


def _cmd_evaluate_offline(args: argparse.Namespace) -> int:
    from gefu_sim.evaluation.open_loop import evaluate_offline

    specs = [_load_spec(n) for n in args.policy.split(",") if n]
    summary = evaluate_offline(specs, args.data, Path(args.out_dir), profile=args.profile, n_boot=args.bootstrap)
    if args.json:
        print(json.dumps(summary))
        return 0
    print(f"{'policy':<10} {'condition':<14} {'n':>6} {'RMSE deg':>18} {'EVA':>18} {'dir. acc':>9}")
    for name, groups in summary["results"].items():
        for g, m in groups.items():
            r, e, d = m["rmse_deg"], m["eva"], m["direction_acc"]
            print(f"{name:<10} {g:<14} {m['n']:>6} {r[0]:>6.2f} [{r[1]:5.2f},{r[2]:5.2f}] {e[0]:>6.2f} "
                  f"[{e[1]:5.2f},{e[2]:5.2f}] {d[0]:>9.2f}")
    print(f"wrote {summary['out']}/ (metrics.csv, table_ii.md, fig2_sequence.png, fig3_wrong_direction.png)")
    return 0


def _scenario_list(text: str) -> list[str]:
    from gefu_sim.env.scenario import load_scenario

    names = [s for s in text.split(",") if s]
    try:
        for name in names:
            load_scenario(name)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    return names


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from gefu_sim.evaluation.closed_loop import HEADLINE, evaluate_closed_loop, format_table
    from gefu_sim.pipeline import closed_loop_fingerprint, ensure_checkpoint, policy_fingerprint
    from gefu_sim.policies.base import make_policy

    spec = _load_spec(args.policy)
    scenarios = _scenario_list(args.scenarios)
    if args.episodes < 1 or (args.seconds is not None and args.seconds <= 0):
        raise UserError("--episodes must be >= 1 and --seconds > 0")
    ensure_checkpoint(spec, args.profile, build=not args.no_build, progress=not args.json)
    policy = make_policy(spec, args.profile)
    fp = closed_loop_fingerprint(policy_fingerprint(spec, args.profile), scenarios, args.episodes, args.seconds, args.seed)
    result = evaluate_closed_loop(policy, scenarios, episodes=args.episodes, seed=args.seed, seconds=args.seconds,
                                  n_envs=args.envs, out_dir=Path(args.out_dir), videos=not args.no_video,
                                  progress=not args.json, fingerprint=fp)
    if args.json:
        print(json.dumps({"policy": spec.name, "episodes": args.episodes, "seed": args.seed,
                          "scenarios": result["scenarios"]}, default=float))
    else:
        print(format_table(result))
        print("headline: " + "; ".join(f"{s}: " + ", ".join(f"{k} {m[k]:.2f}" for k in HEADLINE)
                                       for s, m in result["scenarios"].items()))
        print(f"wrote {args.out_dir}/{spec.name}.{{csv,json,md}} and videos/{spec.name}_<scenario>.mp4")
    return 0


def _cmd_compare(args: argparse.Namespace) -> int:
    from gefu_sim.evaluation.compare import compare

    names = [_load_spec(n).name for n in args.policies.split(",") if n]
    out = compare(names, Path(args.out_dir))
    print(out["table"])
    print(f"wrote {out['md']} and {out['png']}")
    return 0


def _cmd_policies(args: argparse.Namespace) -> int:
    from gefu_sim.policies.specs import load_policy_spec, policy_names

    rows = []
    for name in policy_names():
        spec = load_policy_spec(name)
        trained = "n/a" if not spec.learned else ("yes" if spec.checkpoint_path().exists() else "no")
        rows.append({"name": name, "type": spec.type, "trained": trained, "description": spec.description})
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        for r in rows:
            print(f"{r['name']:<14} {r['type']:<9} trained: {r['trained']:<4} {r['description']}")
    return 0


def _cmd_baseline(args: argparse.Namespace) -> int:
    from gefu_sim.policies.sb3_train import train_baseline
    from gefu_sim.policies.specs import PolicySpec

    if args.algo != "ppo":
        raise UserError(f"--algo {args.algo}: only ppo is implemented")
    spec = _load_spec(f"sb3_{args.algo}_{args.obs}") if (REPO_ROOT / "policies" / f"sb3_{args.algo}_{args.obs}.toml").exists() \
        else PolicySpec(name=f"sb3_{args.algo}_{args.obs}", type="sb3", description="", obs=args.obs,
                        checkpoint="checkpoints/{name}.zip")
    out = Path(args.out) if args.out else spec.checkpoint_path()
    summary = train_baseline(args.obs, out, scenario=args.scenario, max_timesteps=args.timesteps, seed=args.seed,
                             curve_dir=REPO_ROOT / "results" / "closed_loop")
    print(f"wrote {summary['out']} after {summary['timesteps']} steps; keeps the lane on {args.scenario}: "
          f"{summary['keeps_lane']}; curve in results/closed_loop/{out.stem}_curve.png")
    return 0


def _cmd_reproduce(args: argparse.Namespace) -> int:
    from gefu_sim.reproduce import reproduce

    path = reproduce(args.profile, command=f"gefu-sim reproduce --profile {args.profile}")
    print(f"wrote {path}")
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from gefu_sim.bench import closed_loop, data, env, models, sensors

    suites = {"sensors": sensors.run, "env": env.run, "data": data.run, "models": models.run,
              "closed_loop": closed_loop.run}
    names = list(suites) if args.suite == "all" else [args.suite]
    for name in names:
        print(f"== bench {name}")
        suites[name](Path(args.out_dir), repeats=args.repeats)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="gefu-sim",
        description="Closed-loop and open-loop evaluation of GEFU event-camera steering models on highway-env.",
    )
    parser.add_argument("--version", action="version", version=f"gefu-sim {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser("events", help="emulate DVS events for a video or a folder of frames")
    p.add_argument("source", help="video file (.mp4, .avi, ...) or folder of images, in display (sRGB) encoding")
    p.add_argument("--out", required=True, help="output .mp4 or .gif: grayscale | ON/OFF event frame")
    p.add_argument("--preset", default="davis346", help="DVS preset: ideal or davis346 (default)")
    p.add_argument("--fps", type=float, default=None, help="frame rate of a folder of images (default 30) or to override the video's")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=_cmd_events)

    p = sub.add_parser("demo", help="sensor demo, a still of every scenario and a night video (results/media/)")
    p.add_argument("--out-dir", default=str(REPO_ROOT / "results" / "media"))
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_cmd_demo)

    p = sub.add_parser("scenarios", help="list the closed-loop conditions in envs/")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_scenarios)

    p = sub.add_parser("render", help="drive a scenario with the expert and write APS | DVS | top-down")
    p.add_argument("--scenario", default="day", help="a name from `gefu-sim scenarios` or a .toml path")
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--out", required=True, help=".gif or .mp4 video, or .png for one still at the end")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_cmd_render)

    p = sub.add_parser("collect", help="record expert drives (with DART noise) as DDD17-format raw recordings")
    p.add_argument("--scenario", required=True, help="comma-separated scenario names, e.g. day,night,tunnel")
    p.add_argument("--minutes", type=float, default=1.0, help="per scenario (rounded up to 6.4 s signal chunks)")
    p.add_argument("--out", default="data/sim", help="output folder (default data/sim)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--noise", type=float, default=0.15, help="std of the steering perturbation (normalised action)")
    p.set_defaults(func=_cmd_collect)

    p = sub.add_parser("dataset", help="build, inspect and draw DDD17 recordings, exports and caches")
    dsub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    b = dsub.add_parser("build", help="recordings (raw or export, files or folders) -> training cache")
    b.add_argument("sources", nargs="+")
    b.add_argument("--window", default="50ms", help="event window, e.g. 10ms, 25ms, 50ms, 100ms, 200ms")
    b.add_argument("--lookahead-ms", type=float, default=0.0, help="label look-ahead (Maqueda et al. use ~300 ms)")
    b.add_argument("--crop", type=int, default=200, help="centre crop side in pixels")
    b.add_argument("--rotate180", action="store_true", help="DDD20 Ford Focus recordings (camera upside down)")
    b.add_argument("--seed", type=int, default=0, help="balancing seed")
    b.add_argument("--out", required=True)
    b.add_argument("--json", action="store_true")
    i = dsub.add_parser("info", help="what a recording, export or cache holds")
    i.add_argument("path")
    i.add_argument("--json", action="store_true")
    s = dsub.add_parser("show", help="draw the APS frame, event frame and signals at a time")
    s.add_argument("path")
    s.add_argument("--at", type=float, required=True, help="seconds from the start")
    s.add_argument("--out", required=True, help="PNG path")
    for q in (b, i, s):
        q.set_defaults(func=_cmd_dataset)

    p = sub.add_parser("train", help="train a GEFU/PilotNet policy on a cache (torchrun for several processes)")
    p.add_argument("--policy", required=True, help="a name from policies/ (aps, dvs, cmb, dbl, maqueda, pilotnet)")
    p.add_argument("--data", required=True, help="a cache built by `gefu-sim dataset build`")
    p.add_argument("--profile", choices=["quick", "paper"], default=None, help="default: the spec's profile")
    p.add_argument("--epochs", type=int, default=None)
    p.add_argument("--batch-size", type=int, default=None)
    p.add_argument("--bf16", choices=["auto", "on", "off"], default=None)
    p.add_argument("--weights", default=None, help="ImageNet ResNet weights (.pth or .safetensors) to start from")
    p.add_argument("--out", default=None, help="checkpoint path (default: the spec's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-resume", action="store_true", help="start over even if an interrupted run can resume")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_train)

    p = sub.add_parser("evaluate-offline", help="open-loop RMSE/EVA/direction accuracy on a cache or recordings")
    p.add_argument("--policy", required=True, help="one policy or a comma-separated list (aps,dvs,cmb,dbl,...)")
    p.add_argument("--data", required=True, help="a cache, or raw/export recordings (files or folders)")
    p.add_argument("--profile", choices=["quick", "paper"], default=None, help="which checkpoint (default: the spec's)")
    p.add_argument("--out-dir", default=str(REPO_ROOT / "results" / "open_loop"))
    p.add_argument("--bootstrap", type=int, default=1000, help="bootstrap resamples for the 95%% intervals")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_evaluate_offline)

    p = sub.add_parser("evaluate", help="closed loop: a policy steers the car through the scenarios")
    p.add_argument("--policy", required=True, help="a name from `gefu-sim policies` or a .toml path")
    p.add_argument("--scenarios", default="day,dusk,night,tunnel,glare,fog,stop_and_go,fast")
    p.add_argument("--episodes", type=int, default=2, help="per scenario, seeds S, S+1, ...")
    p.add_argument("--seconds", type=float, default=15.0, help="episode length (default 15 s)")
    p.add_argument("--seed", type=int, default=EVALUATION_SEED,
                   help=f"first episode's seed (default {EVALUATION_SEED}: recordings use 0, 1, … so these roads are unseen)")
    p.add_argument("--envs", type=int, default=2, help="vectorised environments (processes)")
    p.add_argument("--profile", choices=["quick", "paper"], default=None, help="which checkpoint (default: the spec's)")
    p.add_argument("--no-build", action="store_true", help="fail (exit 2) instead of building a missing checkpoint")
    p.add_argument("--no-video", action="store_true")
    p.add_argument("--out-dir", default=str(REPO_ROOT / "results" / "closed_loop"))
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_evaluate)

    p = sub.add_parser("compare", help="side-by-side closed-loop table and plots of evaluated policies")
    p.add_argument("--policies", default="aps,dvs,cmb,dbl,expert,sb3_ppo_state,straight")
    p.add_argument("--out-dir", default=str(REPO_ROOT / "results" / "closed_loop"))
    p.set_defaults(func=_cmd_compare)

    p = sub.add_parser("policies", help="list the policy specs in policies/ and whether each is trained")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_policies)

    p = sub.add_parser("baseline", help="train the stable-baselines3 baseline")
    bsub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    b = bsub.add_parser("train", help="PPO on privileged state or on the APS/DVS image")
    b.add_argument("--algo", default="ppo")
    b.add_argument("--obs", choices=["state", "aps", "dvs"], default="state")
    b.add_argument("--scenario", default="day")
    b.add_argument("--timesteps", type=int, default=None, help="budget (default 200k for state, 20k for images)")
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--out", default=None)
    b.set_defaults(func=_cmd_baseline)

    p = sub.add_parser("reproduce", help="the whole study: data, training, open and closed loop, results/README.md")
    p.add_argument("--profile", choices=["quick", "paper"], default="quick")
    p.set_defaults(func=_cmd_reproduce)

    p = sub.add_parser("bench", help="run benchmarks and write results/bench/*.json")
    p.add_argument("suite", nargs="?", default="all", choices=["all", "sensors", "env", "data", "models", "closed_loop"])
    p.add_argument("--out-dir", default=str(REPO_ROOT / "results" / "bench"))
    p.add_argument("--repeats", type=int, default=5)
    p.set_defaults(func=_cmd_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except UserError as exc:
        print(f"gefu-sim: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("gefu-sim: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
