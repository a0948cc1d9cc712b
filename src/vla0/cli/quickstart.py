"""vla0 quickstart: demos -> training -> closed-loop evaluation on Meta-World, on a CPU.

Every field is a flag: --out, --model (e.g. Qwen/Qwen2.5-VL-3B-Instruct with a GPU and a
larger --steps), --tasks, --demos, --episodes, --steps, --batch-size, --lr, ...
--sim libero runs the same on LIBERO (scripted experts, the LIBERO protocol, LIBERO-PRO's
perturbations), with its own defaults (--suite libero_object --tasks 0,3, --out quickstart-libero)."""

from __future__ import annotations

import argparse
import dataclasses

from vla0.cli.flags import add_config_flags, apply_flags
from vla0.errors import UserError


def add_parser(sub: argparse._SubParsersAction) -> None:
    from vla0.experiments.quickstart import QuickstartConfig

    p = sub.add_parser(
        "quickstart",
        help="the whole recipe on Meta-World in minutes, on a CPU",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    from vla0.experiments.quickstart_libero import LiberoQuickstartConfig

    p.add_argument("--sim", choices=SIMS, default="metaworld",
                   help="the simulator (default %(default)s); libero's defaults are LiberoQuickstartConfig's")
    shared = add_config_flags(p, QuickstartConfig, "quickstart settings")
    add_config_flags(p, LiberoQuickstartConfig, "settings of --sim libero only", skip=set(shared))
    p.set_defaults(_config_cls=QuickstartConfig)
    # the field's old name, still accepted
    p.add_argument(
        "--action-horizon",
        "--action_horizon",
        dest="cfg:execute_steps",
        default=argparse.SUPPRESS,
        metavar="V",
        help=argparse.SUPPRESS,
    )
    p.set_defaults(func=run)


SIMS = ("metaworld", "libero")


def run(args: argparse.Namespace) -> int:
    if args.sim == "libero":
        from vla0.experiments.quickstart_libero import LiberoQuickstartConfig, quickstart

        print(quickstart(apply_flags(LiberoQuickstartConfig(), args)))
        return 0
    from vla0.experiments.quickstart import QuickstartConfig, quickstart
    from vla0.experiments.quickstart_libero import LiberoQuickstartConfig

    mine = {f.name for f in dataclasses.fields(QuickstartConfig)}
    theirs = sorted(k[4:] for k in vars(args) if k.startswith("cfg:") and k[4:] not in mine)
    if theirs:
        names = ", ".join(f"--{k.replace('_', '-')}" for k in theirs)
        raise UserError(f"{names}: a setting of --sim libero ({LiberoQuickstartConfig.__name__}), not of Meta-World's quickstart")
    print(quickstart(apply_flags(QuickstartConfig(), args)))
    return 0
