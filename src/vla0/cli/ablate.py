"""vla0 ablate: the paper's ablation table (Table 2) in one command.

  vla0 ablate metaworld --out runs/ablations            # CPU: every variant x 3 training seeds
  vla0 ablate libero --dataset lerobot/libero --out runs/ablations-libero   # GPUs

Each variant is a set of `vla0 train` / `vla0 eval` flags that differs from `full` in one
setting; `--variants` picks them (full, no-ensemble, no-masking, bins-250, bins-4000,
untiled). The same command again resumes: finished runs are reused, a half-trained one
continues from its checkpoint. Writes OUT/ablations.md, .json and .png; `--report-only true`
writes them from the evaluations finished so far and runs nothing."""

from __future__ import annotations

import argparse
import shlex
import sys

from vla0.cli.flags import add_config_flags, apply_flags


def add_parser(sub: argparse._SubParsersAction) -> None:
    from vla0.experiments.ablate import VARIANTS, LiberoAblation, MetaWorldAblation

    p = sub.add_parser(
        "ablate",
        help="the paper's ablation table: every variant x training seed",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    benchmarks = p.add_subparsers(dest="benchmark", required=True, metavar="BENCHMARK")
    epilog = "variants:\n" + "\n".join(f"  {v.name:12} {v.what} ({v.flags})" for v in VARIANTS.values())
    m = benchmarks.add_parser(
        "metaworld",
        help="on Meta-World, on a CPU (tiny model)",
        epilog=epilog,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_config_flags(m, MetaWorldAblation, "ablation settings")
    m.set_defaults(func=run_metaworld)
    lib = benchmarks.add_parser(
        "libero",
        help="on LIBERO, with `vla0 train --preset libero` (GPUs)",
        epilog=epilog,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_config_flags(lib, LiberoAblation, "ablation settings")
    lib.set_defaults(func=run_libero)


def _command(benchmark: str) -> str:
    return (
        shlex.join(["vla0", "ablate", benchmark, *sys.argv[sys.argv.index(benchmark) + 1 :]])
        if benchmark in sys.argv
        else f"vla0 ablate {benchmark}"
    )


def run_metaworld(args: argparse.Namespace) -> int:
    from vla0.experiments.ablate import MetaWorldAblation, ablate_metaworld

    print(ablate_metaworld(apply_flags(MetaWorldAblation(), args), _command("metaworld")))
    return 0


def run_libero(args: argparse.Namespace) -> int:
    from vla0.experiments.ablate import LiberoAblation, ablate_libero

    print(ablate_libero(apply_flags(LiberoAblation(), args), _command("libero")))
    return 0
