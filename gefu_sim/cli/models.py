"""`gefu-sim train | evaluate-offline`: GEFU models and their open-loop scores."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from gefu_sim.cli.common import load_spec, name_list, number
from gefu_sim.errors import UserError


def _cmd_train(args: argparse.Namespace) -> int:
    from gefu_sim.models.profiles import get_profile
    from gefu_sim.models.train import train_policy

    spec = load_spec(args.policy)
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
    if int(os.environ.get("RANK", "0")) == 0:
        print(json.dumps(summary) if args.json else
              f"wrote {summary['checkpoint']} after {summary['epochs']} epochs "
              f"(best validation loss {summary['best_val_loss']:.4f}; log {summary['log']})")
    return 0


def _cmd_evaluate_offline(args: argparse.Namespace) -> int:
    from gefu_sim.evaluation.open_loop import evaluate_offline

    specs = [load_spec(n) for n in name_list(args.policy, "--policy")]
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


def add_parsers(sub) -> None:
    p = sub.add_parser("train", help="train a GEFU/PilotNet policy on a cache (torchrun for several processes)")
    p.add_argument("--policy", required=True, help="a name from policies/ (aps, dvs, cmb, dbl, maqueda, pilotnet)")
    p.add_argument("--data", required=True, help="a cache built by `gefu-sim dataset build`")
    p.add_argument("--profile", choices=["quick", "paper"], default=None, help="default: the spec's profile")
    p.add_argument("--epochs", type=number(int, 1), default=None)
    p.add_argument("--batch-size", type=number(int, 1), default=None)
    p.add_argument("--bf16", choices=["auto", "on", "off"], default=None)
    p.add_argument("--weights", default=None, help="ImageNet ResNet weights (.pth or .safetensors) to start from")
    p.add_argument("--out", default=None, help="checkpoint path (default: the spec's)")
    p.add_argument("--seed", type=number(int, 0), default=0)
    p.add_argument("--no-resume", action="store_true", help="start over even if an interrupted run can resume")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_train)

    p = sub.add_parser("evaluate-offline", help="open-loop RMSE/EVA/direction accuracy on a cache or recordings")
    p.add_argument("--policy", required=True, help="one policy or a comma-separated list (aps,dvs,cmb,dbl,...)")
    p.add_argument("--data", required=True, help="a cache, or raw/export recordings (files or folders)")
    p.add_argument("--profile", choices=["quick", "paper"], default=None, help="which checkpoint (default: the spec's)")
    p.add_argument("--out-dir", default="results/open_loop")
    p.add_argument("--bootstrap", type=number(int, 1), default=1000, help="bootstrap resamples for the 95%% intervals")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_evaluate_offline)
