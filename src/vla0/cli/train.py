"""vla0 train: fine-tune a VLM into a VLA-0 policy on a LeRobot dataset.

``--resume`` continues a run from its own ``run_config.json`` (a folder without one is
refused: it is a mistyped ``--out``, not a run): flags given beside it may only change the
budget and the cadence; a flag (or a ``--preset``) that would change anything else is refused,
naming the fields. The rules are the library's (``vla0.train.resume``: ``RESUME_MAY_CHANGE``,
``check_unchanged``), which ``train(cfg, resume=True)`` applies to a Python caller's config too;
``vla0.train.run_folder.resume_point`` checks the rest (the process count) once the launch is known.

A preset's image and prompt values are fitted to the family of the ``--model`` it is given
(``vla0.model.families.fit_to_model``, which reads the model's processor, not its weights): SmolVLM2
gets separate square images at a size its processor takes, and one line on stderr says what
was chosen. Values set on the command line are kept as given, and checked when the model loads.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import os
import sys
from pathlib import Path

from vla0.cli.flags import add_config_flags, apply_flags
from vla0.errors import UserError
from vla0.model.families import fit_to_model
from vla0.train.resume import RESOLVED_BY_TRAIN, RESUME_MAY_CHANGE, check_unchanged, saved_config  # noqa: F401
from vla0.train.resume import flatten as _flatten  # noqa: F401  (this and RESOLVED_BY_TRAIN: re-exported)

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
DEFAULT_PRESET = "debug"


def add_parser(sub: argparse._SubParsersAction) -> None:
    from vla0.train.config import RUN_PRESETS, RunConfig

    p = sub.add_parser(
        "train",
        help="train a VLA-0 policy on a LeRobot dataset",
        description="Train on one CPU/GPU, or launch with `accelerate launch -m vla0.cli train ...` "
        "or `torchrun --nproc-per-node N -m vla0.cli train ...` for several.",
    )
    p.add_argument("--preset", choices=sorted(RUN_PRESETS), default=None,
                   help="libero: the paper's recipe (Qwen2.5-VL-3B, H 8, B 1000, lr 5e-6, bf16); "
                        f"debug: tiny model (default: {DEFAULT_PRESET}; with --resume: the run's own configuration)")  # fmt: skip
    p.add_argument("--dataset", help="LeRobot dataset: hub id or local folder (v3.0)")
    p.add_argument("--model", help="base VLM: hub id or folder (debug preset: a tiny model is built if omitted)")
    p.add_argument("--out", help="run folder")
    p.add_argument("--steps", help="optimizer steps")
    p.add_argument("--epochs", help="epochs (instead of --steps)")
    p.add_argument("--batch-size", dest="batch_size", help="per device micro-batch")
    p.add_argument("--save-every", dest="save_every", help="checkpoint every N steps")
    p.add_argument("--cameras", help="comma-separated dataset camera keys, in prompt order")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --out with its own configuration (run_config.json); other flags "
                        "may only change the budget and cadence (steps/epochs, logging, saving, validation)")  # fmt: skip
    p.add_argument("--print-config", action="store_true", help="print the resolved configuration and exit")
    add_config_flags(p, RunConfig)
    p.set_defaults(func=run)


def given_flags(args: argparse.Namespace) -> dict[str, str]:
    """{config field: text} of the flags the user typed (argparse leaves the others out)."""
    flags = {k[4:]: v for k, v in vars(args).items() if k.startswith("cfg:")}
    flags.update({field: getattr(args, flag) for flag, field in SHORTCUTS.items() if getattr(args, flag, None) is not None})
    return flags


def _with_budget(flags: dict[str, str]) -> dict[str, str]:
    """A run trains for steps or for epochs: the one the user gives clears the preset's other."""
    given = {k for k in ("train.steps", "train.epochs") if k in flags and str(flags[k]).lower() not in ("none", "null")}
    if len(given) == 2:
        raise UserError("give --steps or --epochs, not both")
    flags = dict(flags)
    for mine, other in (("train.steps", "train.epochs"), ("train.epochs", "train.steps")):
        if mine in given and other not in flags:
            flags[other] = "none"
    return flags


def _resume_config(args: argparse.Namespace, flags: dict[str, str], run_file: Path):
    """The run's own configuration, with only the budget/cadence flags applied (the library's rules:
    ``vla0.train.resume``)."""
    from vla0.train.config import RUN_PRESETS

    saved = saved_config(run_file.parent)
    candidate = RUN_PRESETS[args.preset]() if args.preset else copy.deepcopy(saved)
    apply_flags(candidate, argparse.Namespace(), flags)
    if args.preset:  # the preset as a new run on the run's model would have it
        fit_to_model(candidate.policy, candidate.policy.model or saved.policy.model, set(flags))
    what = f"--preset {args.preset} and the flags" if args.preset else "the flags"
    check_unchanged(saved, candidate, run_file.parent, given=set(flags), what=what)
    return apply_flags(saved, argparse.Namespace(), {k: v for k, v in flags.items() if k in RESUME_MAY_CHANGE})


def build_config(args: argparse.Namespace):
    from vla0.train.config import RUN_PRESETS
    from vla0.train.run_folder import RUN_CONFIG, check_run_folder

    flags = _with_budget(given_flags(args))
    preset = RUN_PRESETS[args.preset or DEFAULT_PRESET]
    if getattr(args, "resume", False):
        out = Path(flags.get("train.out") or preset().train.out)
        check_run_folder(out, resume=True, config_needed=True)  # a mistyped --out: not a new run in a new folder
        return _resume_config(args, flags, out / RUN_CONFIG)
    cfg = apply_flags(preset(), argparse.Namespace(), flags)
    family, changes = fit_to_model(cfg.policy, cfg.policy.model, set(flags))
    if changes and int(os.environ.get("RANK", "0")) == 0:  # stderr: --print-config's stdout stays JSON
        chosen = ", ".join(f"{path} {_show(value)}" for path, value in changes.items())
        print(f"preset {args.preset or DEFAULT_PRESET} for a {family.name} model: {chosen} (the family's rules)",
              file=sys.stderr)  # fmt: skip
    return cfg


def _show(value) -> str:
    return str(value).lower() if isinstance(value, bool) else str(value)


def run(args: argparse.Namespace) -> int:
    from vla0.train.loop import train
    from vla0.train.run_folder import check_out_folder

    cfg = build_config(args)
    if args.print_config:
        print(json.dumps(dataclasses.asdict(cfg), indent=2))
        return 0
    check_out_folder(Path(cfg.train.out))  # before the lock and the accelerator, let alone the weights
    final = train(cfg, resume=args.resume)
    if int(os.environ.get("RANK", "0")) == 0:
        print(f"final checkpoint: {final}")
    return 0
