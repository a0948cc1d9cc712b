"""vla0 train: fine-tune a VLM into a VLA-0 policy on a LeRobot dataset."""

from __future__ import annotations

import argparse
import json
import os

from vla0.cliconfig import add_config_flags, apply_flags

SHORTCUTS = {  # flag -> config field
    "dataset": "data.dataset",
    "model": "policy.model",
    "out": "train.out",
    "steps": "train.steps",
    "epochs": "train.epochs",
    "batch_size": "train.batch_size",
    "save_every": "train.save_every",
    "cameras": "policy.images.cameras",
}


def add_parser(sub: argparse._SubParsersAction) -> None:
    from vla0.train import RUN_PRESETS, RunConfig

    p = sub.add_parser(
        "train",
        help="train a VLA-0 policy on a LeRobot dataset",
        description="Train on one CPU/GPU, or launch with `accelerate launch -m vla0.cli train ...` "
        "or `torchrun --nproc-per-node N -m vla0.cli train ...` for several.",
    )
    p.add_argument("--preset", choices=sorted(RUN_PRESETS), default="debug",
                   help="libero: the paper's recipe (Qwen2.5-VL-3B, H 8, B 1000, lr 5e-6, bf16); debug: tiny model")  # fmt: skip
    p.add_argument("--dataset", help="LeRobot dataset: hub id or local folder (v3.0)")
    p.add_argument("--model", help="base VLM: hub id or folder (debug preset: a tiny model is built if omitted)")
    p.add_argument("--out", help="run folder")
    p.add_argument("--steps", help="optimizer steps")
    p.add_argument("--epochs", help="epochs (instead of --steps)")
    p.add_argument("--batch-size", dest="batch_size", help="per device micro-batch")
    p.add_argument("--save-every", dest="save_every", help="checkpoint every N steps")
    p.add_argument("--cameras", help="comma-separated dataset camera keys, in prompt order")
    p.add_argument("--resume", action="store_true", help="continue from the run folder's last checkpoint")
    p.add_argument("--print-config", action="store_true", help="print the resolved configuration and exit")
    add_config_flags(p, RunConfig)
    p.set_defaults(func=run)


def build_config(args: argparse.Namespace):
    from vla0.train import RUN_PRESETS

    cfg = RUN_PRESETS[args.preset]()
    extra = {field: getattr(args, flag) for flag, field in SHORTCUTS.items() if getattr(args, flag, None) is not None}
    if args.steps is not None and args.epochs is None:
        extra["train.epochs"] = "none"
    if args.epochs is not None and args.steps is None:
        extra["train.steps"] = "none"
    return apply_flags(cfg, args, extra)


def run(args: argparse.Namespace) -> int:
    import dataclasses

    from vla0.train import train

    cfg = build_config(args)
    if args.print_config:
        print(json.dumps(dataclasses.asdict(cfg), indent=2))
        return 0
    final = train(cfg, resume=args.resume)
    if int(os.environ.get("RANK", "0")) == 0:
        print(f"final checkpoint: {final}")
    return 0
