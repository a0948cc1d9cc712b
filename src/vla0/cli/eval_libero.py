"""vla0 eval libero / vla0 eval merge: the LIBERO protocol (see ``vla0.sim.libero``), and the join of
output folders (shards) of ``vla0 eval libero`` or ``vla0 eval metaworld`` into one new folder.

vla0 eval libero --policy runs/x/checkpoints/last --suites libero_spatial,libero_object,libero_goal,libero_10
vla0 eval libero --policy CKPT --shard 3/16 --out runs/libero/shard03     # one job of an array
vla0 eval libero --policy CKPT --suites pro --out runs/libero/pro     # + LIBERO-PRO's perturbations: a robustness table
vla0 eval libero --policy CKPT --num-envs 8     # 8 simulator processes, one batched decode call per step
vla0 eval libero --policy CKPT --num-envs 2 --policy-per-env   # a small model on a CPU: a copy decodes in each
vla0 eval merge runs/libero/shard* --out runs/libero/all
vla0 eval merge runs/mw-eval/shard* --out runs/mw-eval/all     # Meta-World shards: the same checks

Ensembling follows the checkpoint (``--ensemble``, ``--execute-steps``, ``--max-chunks``
override it), as in ``vla0 eval metaworld``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vla0.cli import loading  # looked up at each call (tests replace load_checkpoint)
from vla0.cli.eval_flags import (
    add_decode_flags,
    add_ensemble_flags,
    add_parallel_flags,
    add_token_flag,
    check_named_tasks,
    parallel_settings,
)
from vla0.errors import OneLineParser, UserError

FOUR_SUITES = "libero_spatial,libero_object,libero_goal,libero_10"


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("libero", help="run the LIBERO evaluation protocol (resumable, shardable)")
    p.add_argument("--policy", required=True,
                   help="checkpoint folder, ws://HOST:PORT of vla0 serve, or 'zero' (no-op actions: a harness check)")
    add_token_flag(p)
    p.add_argument(
        "--suites",
        default=FOUR_SUITES,
        help=f"comma list (default {FOUR_SUITES}; also libero_90, the LIBERO-PRO perturbations SUITE_swap, "
        "SUITE_object, SUITE_lan, SUITE_task of the four, and 'pro': the four and their 16 "
        "perturbations, with a robustness table)",
    )
    p.add_argument("--tasks", default=None, help="comma list of task indices (0-9) or task names; default all")
    p.add_argument("--episodes", type=int, default=50, help="episodes per task = init states 0..N-1 (default 50)")
    p.add_argument("--out", default="runs/libero", help="output folder (default %(default)s); rerun the same command to resume")
    p.add_argument("--video", action="store_true", help="write one mp4 per episode under OUT/videos")
    p.add_argument(
        "--fast-render", action="store_true", help="no MSAA, shadows, reflections (~2.5x faster; not faithful)"
    )
    p.add_argument("--max-steps", type=int, default=None, help="replace the per-suite step limit (not the protocol)")
    p.add_argument("--seed-every-episode", action="store_true",
                   help="env.seed(7) before every episode (default: once per task, when its env is built, as the authors)")
    add_ensemble_flags(p)
    add_decode_flags(p)
    add_parallel_flags(p)
    p.add_argument("--device", default=None, help="torch device for the model (default cuda if available)")
    p.set_defaults(func=run_libero)

    m = sub.add_parser(
        "merge",
        help="merge LIBERO or Meta-World output folders (shards) into one table",
        description="Join output folders of vla0 eval libero or vla0 eval metaworld: they must hold "
        "the same run.json, no episode may be in two of them, and --out must be new.",
    )
    m.add_argument("dirs", nargs="+", help="output folders of vla0 eval libero, or of vla0 eval metaworld")
    m.add_argument(
        "--out",
        required=True,
        help="a new folder for the merged run.json, episodes.jsonl, results.json, results.md "
        "(a folder that holds results is refused)",
    )
    m.set_defaults(func=run_merge)


def load_policy(args: argparse.Namespace):
    """'zero', a checkpoint or a served policy; returns (policy, the identity recorded with the results)."""
    if args.policy == "zero":
        from vla0.policy.stream import ZeroPolicy

        return ZeroPolicy(7, gripper=-1.0), {"policy": "zero"}
    from types import SimpleNamespace

    from vla0.sim.libero import check_policy
    from vla0.sim.libero_env import RESOLUTION

    def warn_frames(shape):
        if shape and list(shape) != [RESOLUTION, RESOLUTION]:
            print(
                f"warning: {args.policy} was trained on {shape[0]}x{shape[1]} frames; LIBERO's protocol renders "
                f"{RESOLUTION}x{RESOLUTION}",
                file=sys.stderr,
                flush=True,
            )

    def check(config):  # refuse a checkpoint that cannot run LIBERO before loading weights
        check_policy(SimpleNamespace(action_dim=config.action.action_dim, cameras=config.images.cameras))
        warn_frames(config.images.camera_shape)

    if loading.is_served(args.policy):
        policy, identity = loading.load_served(args.policy, args)
        check_policy(policy)  # its action_dim and cameras: the server's metadata
        warn_frames(policy.metadata["camera_shape"])
        return policy, identity
    path = Path(args.policy).expanduser()
    if not path.is_dir():
        raise UserError(f"--policy: {path} is not a checkpoint folder (or give ws://HOST:PORT or 'zero')")

    return loading.load_checkpoint(path, args, check, device=args.device)


def run_libero(args: argparse.Namespace) -> int:
    from vla0.model.devices import check_device
    from vla0.sim import libero

    shard, num_envs = parallel_settings(args)
    check_device(args.device)  # before the weights load: a missing GPU is not a broken checkpoint
    check_named_tasks(args.tasks, libero.resolve_tasks(args.suites, args.tasks))  # before the model loads
    policy, meta = load_policy(args)
    summary = libero.run(
        loading.served_for(policy, args.policy, num_envs),
        args.suites,
        tasks=args.tasks,
        episodes=args.episodes,
        out_dir=args.out,
        shard=shard,
        video=args.video,
        fast_render=args.fast_render,
        max_steps=args.max_steps,
        meta=meta,
        seed_every_episode=args.seed_every_episode,
        num_envs=num_envs,
        policy_per_env=args.policy_per_env,
    )
    print((Path(args.out) / "results.md").read_text().split("\n\n## Per task")[0])
    print(f"{summary['episodes']} episodes in {args.out} (results.json, results.md)")
    return 0


def run_merge(args: argparse.Namespace) -> int:
    from vla0.sim import libero, metaworld
    from vla0.sim.merge import read_settings

    # the first folder says which simulator's table to write; each merge refuses the other's folders
    simulator = metaworld if read_settings(args.dirs[0]).get("suite") == metaworld.SUITE else libero
    summary = simulator.merge(args.dirs, args.out)
    print((Path(args.out) / "results.md").read_text().split("\n\n## Per task")[0])
    print(f"{summary['episodes']} episodes from {len(args.dirs)} folders merged into {args.out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m vla0.cli.eval_libero libero|merge ...``: the same as ``vla0 eval ...``."""
    import os
    import sys

    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    parser = OneLineParser(prog="vla0 eval")
    add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except UserError as e:
        print(f"vla0 eval {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
