"""`gefu-sim reproduce | report | sweep | bench | realism`: the whole study, its report rewritten
from stored results, dose-response sweeps, the benchmarks, the simulator's realism."""

from __future__ import annotations

import argparse
from pathlib import Path

from gefu_sim.cli.common import number, shard_arg
from gefu_sim.conventions import DEFAULT_ENVS, MAX_EPISODE_S
from gefu_sim.errors import UserError


def _cmd_reproduce(args: argparse.Namespace) -> int:
    from gefu_sim.reproduce import reproduce
    from gefu_sim.study import PROFILE_STUDY, load_study

    name = args.study or PROFILE_STUDY[args.profile]
    study = load_study(name)  # a bad study file fails here, before any work
    command = f"gefu-sim reproduce --study {name}" + (" --backend ray" if args.backend == "ray" else "")
    path = reproduce(study, command=command, backend=args.backend)
    print(f"wrote {path}")
    return 0


def _cmd_report(args: argparse.Namespace) -> int:
    from gefu_sim.report_rewrite import rewrite_report
    from gefu_sim.study import PROFILE_STUDY, load_study

    study = load_study(args.study or PROFILE_STUDY[args.profile])
    print(f"wrote {rewrite_report(study)}")
    return 0


def _sweep_values(args: argparse.Namespace) -> tuple[float, ...] | None:
    """--values V1,V2,... or --log-range LO:HI:N as floats; one clear line for anything else."""
    from gefu_sim.sweep.config import log_range

    if args.values and args.log_range:
        raise UserError("give --values or --log-range, not both")
    if args.values:
        try:
            return tuple(float(v) for v in args.values.split(",") if v.strip())
        except ValueError:
            raise UserError(f"--values {args.values!r} is not a comma-separated list of numbers, e.g. 0.1,0.3,1") from None
    if args.log_range:
        try:
            lo, hi, n = args.log_range.split(":")
            return log_range(float(lo), float(hi), int(n))
        except ValueError as exc:
            if isinstance(exc, UserError):
                raise
            raise UserError(f"--log-range {args.log_range!r} is not LO:HI:N, e.g. 1:1e-4:8") from None
    return None


def _cmd_sweep(args: argparse.Namespace) -> int:
    import dataclasses

    from gefu_sim.plans import ClosedLoopPlan
    from gefu_sim.sweep.config import SweepOpenLoop, adhoc_sweep, load_sweep, sweep_names
    from gefu_sim.sweep.run import run_sweep, sweep_dirs

    if args.list:
        for name in sweep_names():
            cfg = load_sweep(name)
            print(f"{name:14s} {cfg.param} over {cfg.base}: {cfg.description}")
        return 0
    values = _sweep_values(args)
    policies = tuple(p for p in args.policies.split(",") if p) if args.policies else None
    if args.name:
        if values is not None or args.param or args.base or args.out_name:
            raise UserError("a named sweep brings its own --base/--param/values and folder name (--out-name); "
                            "drop them or drop the name")
        cfg = load_sweep(args.name, **({"policies": policies} if policies else {}))
    else:
        if not (args.base and args.param and values):
            raise UserError("name a sweep (`gefu-sim sweep --list`) or give --base, --param and --values/--log-range")
        cfg = adhoc_sweep(args.base, args.param, values, policies or ("aps", "dvs", "cmb", "dbl"), name=args.out_name)
    plan = cfg.closed_loop
    cfg = dataclasses.replace(cfg, closed_loop=ClosedLoopPlan(
        args.episodes if args.episodes is not None else plan.episodes,
        args.seconds if args.seconds is not None else plan.seconds,
        args.seed if args.seed is not None else plan.seed))
    if args.open_loop_seconds is not None:
        cfg = dataclasses.replace(cfg, open_loop=SweepOpenLoop(args.open_loop_seconds))
    summary = run_sweep(cfg, Path(args.out_dir) if args.out_dir else None, n_envs=args.envs, build=not args.no_build,
                        shard=args.shard, backend=args.backend, ray_address=args.ray_address)
    if "shard" in summary:
        print(f"sweep {cfg.name}: shard {args.shard[0]}/{args.shard[1]} drove {summary['episodes_run']} episodes")
        return 0
    for policy, point in summary["breaking"]["points"].items():
        where = f"breaks at {cfg.param} = {point['value']:g}" if point else "did not break in the range"
        print(f"{policy:10s} {where}")
    out, _ = sweep_dirs(cfg, Path(args.out_dir) if args.out_dir else None)
    print(f"wrote {out}/ (table.md, table.csv, summary.json, {', '.join(summary['plots'])})")
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from gefu_sim.bench import closed_loop, data, env, models, scaling, sensors

    suites = {"sensors": sensors.run, "env": env.run, "data": data.run, "models": models.run,
              "closed_loop": closed_loop.run, "scaling": scaling.run}
    names = list(suites) if args.suite == "all" else [args.suite]
    for name in names:
        print(f"== bench {name}")
        suites[name](Path(args.out_dir), repeats=args.repeats)
    return 0


def _cmd_realism(args: argparse.Namespace) -> int:
    from gefu_sim.realism.figures import run

    print(f"wrote {run(Path(args.out_dir))}")
    return 0


def add_parsers(sub) -> None:
    p = sub.add_parser("reproduce", help="the whole study: data, training, open and closed loop, results/README.md")
    p.add_argument("--study", default=None,
                   help="a study definition: a name from studies/ (quick, full) or a .toml path (default: the profile's)")
    p.add_argument("--profile", choices=["quick", "paper"], default="quick",
                   help="without --study, run this profile's study (quick: quick, paper: full)")
    p.add_argument("--backend", choices=["local", "ray"], default="local",
                   help="where the closed loop runs (ray: a local Ray, or the cluster in RAY_ADDRESS)")
    p.set_defaults(func=_cmd_reproduce)

    p = sub.add_parser("report", help="rewrite results/claims.json, results/README.md and the sweeps' summaries "
                                      "from the study's stored results (nothing trained or driven in closed loop; a "
                                      "missing data cache is rebuilt from its seeded recordings, which drives the expert)")
    p.add_argument("--study", default=None, help="a study definition, as for reproduce (default: the profile's)")
    p.add_argument("--profile", choices=["quick", "paper"], default="quick", help="without --study, this profile's study")
    p.set_defaults(func=_cmd_report)

    p = sub.add_parser("sweep", help="dose-response: vary one scenario key, drive every policy at each value")
    p.add_argument("name", nargs="?", default=None, help="a named sweep (sweeps/*.toml, see --list) or a .toml path")
    p.add_argument("--list", action="store_true", help="list the named sweeps")
    p.add_argument("--policies", default=None,
                   help="comma-separated models (default: the sweep's, or aps,dvs,cmb,dbl); expert and straight are added")
    p.add_argument("--base", default=None, help="the scenario the values are derived from (without a name)")
    p.add_argument("--param", default=None, help="the numeric scenario key varied, e.g. lighting.ambient, speed.speed_kmh")
    p.add_argument("--values", default=None, help="comma-separated values, in order of rising stress")
    p.add_argument("--log-range", default=None, metavar="LO:HI:N", help="N log-spaced values from LO to HI")
    p.add_argument("--out-name", default=None, help="the folder under results/sweeps/ (default: <base>-<param>)")
    p.add_argument("--episodes", type=number(int, 1), default=None, help="per value and policy (default: the sweep's)")
    p.add_argument("--seconds", type=number(float, 0, MAX_EPISODE_S, lo_open=True, unit="s"), default=None)
    p.add_argument("--seed", type=number(int, 0), default=None, help="first episode's seed")
    p.add_argument("--open-loop-seconds", type=number(float, 0, 600, unit="s"), default=None,
                   help="noise-free expert drive recorded per value for the open-loop RMSE (0: none)")
    p.add_argument("--envs", type=number(int, 1, 64), default=DEFAULT_ENVS)
    p.add_argument("--no-build", action="store_true", help="fail (exit 2) instead of training a missing checkpoint")
    p.add_argument("--shard", type=shard_arg, default=(1, 1), metavar="I/N",
                   help="drive only the I-th of N slices of each policy's episodes (merge the stores, then rerun)")
    p.add_argument("--backend", choices=["local", "ray"], default="local")
    p.add_argument("--ray-address", default=None)
    p.add_argument("--out-dir", default=None, help="results root (default: results/sweeps)")
    p.set_defaults(func=_cmd_sweep)

    p = sub.add_parser("bench", help="run benchmarks and write results/bench/*.json")
    p.add_argument("suite", nargs="?", default="all",
                   choices=["all", "sensors", "env", "data", "models", "closed_loop", "scaling"])
    p.add_argument("--out-dir", default="results/bench")
    p.add_argument("--repeats", type=number(int, 1), default=5)
    p.set_defaults(func=_cmd_bench)

    p = sub.add_parser("realism", help="measure the simulator against published sensor figures (results/realism/)")
    p.add_argument("--out-dir", default="results/realism")
    p.set_defaults(func=_cmd_realism)
