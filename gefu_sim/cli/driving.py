"""`gefu-sim evaluate | compare | policies | baseline train`: the closed loop."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from gefu_sim.cli.common import load_spec, name_list, number, scenario_list, shard_arg
from gefu_sim.conventions import DEFAULT_ENVS, EVALUATION_SEED, MAX_EPISODE_S
from gefu_sim.errors import UserError


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from gefu_sim.study import load_study

    spec = load_spec(args.policy)
    # defaults from the study definition (the scenarios, episodes, length and seed it drives)
    study = load_study(args.study)
    plan = study.closed_loop
    args.episodes = plan.episodes if args.episodes is None else args.episodes
    args.seconds = plan.seconds if args.seconds is None else args.seconds
    args.seed = plan.seed if args.seed is None else args.seed
    scenarios = scenario_list(args.scenarios or ",".join(study.conditions))
    # torch, torchvision and the simulator only once the arguments are known good (~6 s to import)
    from gefu_sim.evaluation.closed_loop import evaluate_closed_loop, format_table
    from gefu_sim.evaluation.closed_loop_metrics import HEADLINE
    from gefu_sim.pipeline import ensure_checkpoint, policy_fingerprint
    from gefu_sim.policies.base import make_policy

    ensure_checkpoint(spec, args.profile, build=not args.no_build, progress=not args.json)
    policy = make_policy(spec, args.profile, trust_pickle=args.trust_pickle)
    result = evaluate_closed_loop(policy, scenarios, episodes=args.episodes, seed=args.seed, seconds=args.seconds,
                                  n_envs=args.envs, out_dir=Path(args.out_dir), videos=not args.no_video,
                                  progress=not args.json, policy_fp=policy_fingerprint(spec, args.profile),
                                  shard=args.shard, backend=args.backend, ray_address=args.ray_address)
    if args.json:
        print(json.dumps({"policy": spec.name, "episodes": args.episodes, "seed": args.seed,
                          "episodes_stored": result["episodes_stored"], "episodes_requested": result["episodes_requested"],
                          "scenarios": result["scenarios"]}, default=float))
    else:
        print(format_table(result))
        print("headline: " + "; ".join(f"{s}: " + ", ".join(f"{k} {m[k]:.2f}" for k in HEADLINE)
                                       for s, m in result["scenarios"].items()))
        videos = "" if (args.no_video or args.backend == "ray") else f" and videos/{spec.name}_<scenario>.mp4"
        print(f"{result['episodes_stored']} of {result['episodes_requested']} episodes in "
              f"{args.out_dir}/store/{spec.name}.jsonl; wrote {args.out_dir}/{spec.name}.{{csv,json,md}}{videos}")
    return 0


def _cmd_merge(args: argparse.Namespace) -> int:
    from gefu_sim.evaluation.store import merge_stores, store_path

    sources = [Path(s) for s in args.stores]
    for s in sources:
        if not s.is_file():
            raise UserError(f"merge: {s} is not a store file; pass <out_dir>/store/<policy>.jsonl files")
    out = Path(args.out) if args.out else store_path(Path(args.out_dir), sources[0].stem)
    summary = merge_stores(sources, out)
    print(f"wrote {summary['out']}: {summary['rows']} episodes from {summary['read']} read "
          f"({summary['duplicates']} duplicates dropped); rerun `gefu-sim evaluate` with the unsharded settings "
          f"to write its tables from it")
    return 0


def _cmd_compare(args: argparse.Namespace) -> int:
    names = [load_spec(n).name for n in name_list(args.policies, "--policies")]
    from gefu_sim.evaluation.compare import compare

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
        width = max(len(r["name"]) for r in rows) + 1
        for r in rows:
            print(f"{r['name']:<{width}} {r['type']:<9} trained: {r['trained']:<4} {r['description']}")
    return 0


def _cmd_baseline(args: argparse.Namespace) -> int:
    from gefu_sim.policies.sb3_train import train_baseline
    from gefu_sim.policies.specs import PolicySpec, policy_names

    if args.algo != "ppo":
        raise UserError(f"--algo {args.algo}: only ppo is implemented")
    name = f"sb3_{args.algo}_{args.obs}"
    spec = load_spec(name) if name in policy_names() else PolicySpec(name=name, type="sb3", description="", obs=args.obs,
                        checkpoint="checkpoints/{name}.safetensors")
    out = Path(args.out) if args.out else spec.checkpoint_path()
    summary = train_baseline(args.obs, out, scenario=args.scenario, max_timesteps=args.timesteps, seed=args.seed,
                             curve_dir=Path("results") / "closed_loop", resume=not args.no_resume)
    print(f"wrote {summary['out']} after {summary['timesteps']} steps; keeps the lane on {args.scenario}: "
          f"{summary['keeps_lane']}; curve in results/closed_loop/{out.stem}_curve.png")
    return 0


def add_parsers(sub) -> None:
    p = sub.add_parser("evaluate", help="closed loop: a policy steers the car through the scenarios")
    p.add_argument("--policy", required=True, help="a name from `gefu-sim policies` or a .toml path")
    p.add_argument("--study", default="quick",
                   help="the study definition (studies/*.toml) whose conditions and closed-loop plan are the defaults")
    p.add_argument("--scenarios", default=None, help="comma-separated scenarios (default: the study's conditions)")
    p.add_argument("--episodes", type=number(int, 1), default=None, help="per scenario, seeds S, S+1, ... (default: the study's)")
    p.add_argument("--seconds", type=number(float, 0, MAX_EPISODE_S, lo_open=True, unit="s"), default=None,
                   help="episode length (default: the study's, 15 s in quick)")
    p.add_argument("--seed", type=number(int, 0), default=None,
                   help=f"first episode's seed (default: the study's, {EVALUATION_SEED}: recordings use other seeds, so "
                        "these roads are unseen)")
    p.add_argument("--envs", type=number(int, 1, 64), default=DEFAULT_ENVS,
                   help="envs driven together, in one process per core (the policy acts on each half "
                        "in one batch); with --backend ray, the number of actors")
    p.add_argument("--profile", choices=["quick", "paper"], default=None, help="which checkpoint (default: the spec's)")
    p.add_argument("--no-build", action="store_true", help="fail (exit 2) instead of building a missing or stale checkpoint")
    p.add_argument("--no-video", action="store_true")
    p.add_argument("--shard", type=shard_arg, default=(1, 1), metavar="I/N",
                   help="run only the I-th of N deterministic slices of the (scenario, seed) list; merge the "
                        "shards' stores with `gefu-sim merge`")
    p.add_argument("--backend", choices=["local", "ray"], default="local",
                   help="local: an env pool on this machine (default); ray: Ray actors (pip install gefu-sim[ray])")
    p.add_argument("--ray-address", default=None,
                   help="Ray cluster to join (default: RAY_ADDRESS if set, else a local Ray with this machine's cores)")
    p.add_argument("--trust-pickle", action="store_true",
                   help="allow an SB3 .zip agent, which loads through pickle and can run code (only from a source you trust)")
    p.add_argument("--out-dir", default="results/closed_loop")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_evaluate)

    p = sub.add_parser("compare", help="side-by-side closed-loop table and plots of evaluated policies")
    p.add_argument("--policies", default="aps,dvs,cmb,dbl,expert,sb3_ppo_state,straight")
    p.add_argument("--out-dir", default="results/closed_loop")
    p.set_defaults(func=_cmd_compare)

    p = sub.add_parser("merge", help="merge per-episode stores (e.g. shards run on several machines) into one")
    p.add_argument("stores", nargs="+", help="store files: <out_dir>/store/<policy>.jsonl")
    p.add_argument("--out", default=None, help="merged file (default: <out-dir>/store/<first file's name>)")
    p.add_argument("--out-dir", default="results/closed_loop")
    p.set_defaults(func=_cmd_merge)

    p = sub.add_parser("policies", help="list the policy specs in policies/ and whether each is trained")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_policies)

    p = sub.add_parser("baseline", help="train the stable-baselines3 baseline")
    bsub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    b = bsub.add_parser("train", help="PPO on privileged state or on the APS/DVS image")
    b.add_argument("--algo", default="ppo")
    b.add_argument("--obs", choices=["state", "aps", "dvs"], default="state")
    b.add_argument("--scenario", default="day")
    b.add_argument("--timesteps", type=number(int, 1), default=None, help="budget (default 200k for state, 20k for images)")
    b.add_argument("--seed", type=number(int, 0), default=0)
    b.add_argument("--out", default=None)
    b.add_argument("--no-resume", action="store_true",
                   help="start over even if an interrupted run left a resume file beside --out")
    b.set_defaults(func=_cmd_baseline)
