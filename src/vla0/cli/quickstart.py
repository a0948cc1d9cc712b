"""vla0 quickstart: demos -> training -> closed-loop evaluation on Meta-World, on a CPU.

Every field is a flag: --out, --model (e.g. Qwen/Qwen2.5-VL-3B-Instruct with a GPU and a
larger --steps), --tasks, --demos, --episodes, --steps, --batch-size, --lr, ..."""

from __future__ import annotations

import argparse

from vla0.cli.flags import add_config_flags, apply_flags


def add_parser(sub: argparse._SubParsersAction) -> None:
    from vla0.experiments.quickstart import QuickstartConfig

    p = sub.add_parser("quickstart", help="the whole recipe on Meta-World in minutes, on a CPU",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    add_config_flags(p, QuickstartConfig, "quickstart settings")
    # the field's old name, still accepted
    p.add_argument("--action-horizon", "--action_horizon", dest="cfg:execute_steps", default=argparse.SUPPRESS,
                   metavar="V", help=argparse.SUPPRESS)  # fmt: skip
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from vla0.experiments.quickstart import QuickstartConfig, quickstart

    print(quickstart(apply_flags(QuickstartConfig(), args)))
    return 0
