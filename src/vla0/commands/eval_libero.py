"""vla0 eval libero / vla0 eval merge: the LIBERO protocol (see ``vla0.sim.libero``).

vla0 eval libero --policy runs/x/checkpoints/last --suites libero_spatial,libero_object,libero_goal,libero_10
vla0 eval libero --policy CKPT --shard 3/16 --out runs/libero/shard03     # one job of an array
vla0 eval merge runs/libero/shard* --out runs/libero/all
"""

from __future__ import annotations

import argparse
from pathlib import Path

from vla0.errors import UserError

FOUR_SUITES = "libero_spatial,libero_object,libero_goal,libero_10"


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("libero", help="run the LIBERO evaluation protocol (resumable, shardable)")
    p.add_argument("--policy", required=True, help="checkpoint folder, or 'zero' (no-op actions: a harness check)")
    p.add_argument("--suites", default=FOUR_SUITES, help=f"comma list (default {FOUR_SUITES}; also libero_90)")
    p.add_argument("--tasks", default=None, help="comma list of task indices (0-9) or task names; default all")
    p.add_argument("--episodes", type=int, default=50, help="episodes per task = init states 0..N-1 (default 50)")
    p.add_argument("--shard", default="0/1", help="i/n: run every n-th episode from i (default 0/1)")
    p.add_argument("--out", default="runs/libero", help="output folder; rerun the same command to resume")
    p.add_argument("--video", action="store_true", help="write one mp4 per episode under OUT/videos")
    p.add_argument(
        "--fast-render", action="store_true", help="no MSAA, shadows, reflections (~2.5x faster; not faithful)"
    )
    p.add_argument("--max-steps", type=int, default=None, help="replace the per-suite step limit (not the protocol)")
    p.add_argument("--ensemble", default="v1", help="ensembling mode: v1 (paper), v2, act, none")
    p.add_argument("--action-horizon", type=int, default=1, help="steps executed per model call (paper: 1)")
    p.add_argument("--max-chunks", type=int, default=8, help="chunks kept for ensembling (paper: 8)")
    p.add_argument("--device", default=None, help="torch device for the model (default cuda if available)")
    p.set_defaults(func=run_libero)

    m = sub.add_parser("merge", help="merge LIBERO output folders (shards) into one table")
    m.add_argument("dirs", nargs="+", help="output folders of vla0 eval libero")
    m.add_argument("--out", required=True, help="folder for the merged episodes.jsonl, results.json, results.md")
    m.set_defaults(func=run_merge)


def load_policy(args: argparse.Namespace):
    """'zero' or a checkpoint; returns (policy, meta recorded with the results)."""
    from vla0.ensemble import EnsembleConfig

    try:
        ensemble = EnsembleConfig(mode=args.ensemble, execute_steps=args.action_horizon, max_chunks=args.max_chunks)
    except ValueError as e:
        raise UserError(str(e)) from None
    if args.policy == "zero":
        from vla0.policy_base import ZeroPolicy

        return ZeroPolicy(7, gripper=-1.0), {"policy": "zero"}
    path = Path(args.policy).expanduser()
    if not path.is_dir():
        raise UserError(f"--policy: {path} is not a checkpoint folder (or give 'zero')")
    from types import SimpleNamespace

    from vla0.config import PolicyConfig
    from vla0.policy import Policy  # the model stack, loaded only for a real checkpoint
    from vla0.sim.libero import check_policy

    config = PolicyConfig.load(path)  # refuse a checkpoint that cannot run LIBERO before loading weights
    check_policy(SimpleNamespace(action_dim=config.action.action_dim, cameras=config.images.cameras))
    policy = Policy.from_pretrained(path, ensemble=ensemble, device=args.device)
    meta = {"policy": str(path.resolve()), "ensemble": ensemble.mode, "execute_steps": ensemble.execute_steps}
    meta["max_chunks"] = ensemble.max_chunks
    return policy, meta


def run_libero(args: argparse.Namespace) -> int:
    from vla0.sim import libero

    shard = libero.parse_shard(args.shard)
    libero.resolve_tasks(args.suites, args.tasks)  # bad suites/tasks fail before the model loads
    policy, meta = load_policy(args)
    summary = libero.run(
        policy,
        args.suites,
        tasks=args.tasks,
        episodes=args.episodes,
        out_dir=args.out,
        shard=shard,
        video=args.video,
        fast_render=args.fast_render,
        max_steps=args.max_steps,
        meta=meta,
    )
    print((Path(args.out) / "results.md").read_text().split("\n\n## Per task")[0])
    print(f"{summary['episodes']} episodes in {args.out} (results.json, results.md)")
    return 0


def run_merge(args: argparse.Namespace) -> int:
    from vla0.sim import libero

    summary = libero.merge(args.dirs, args.out)
    print((Path(args.out) / "results.md").read_text().split("\n\n## Per task")[0])
    print(f"{summary['episodes']} episodes from {len(args.dirs)} folders merged into {args.out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m vla0.commands.eval_libero libero|merge ...``: the same as ``vla0 eval ...``."""
    import os
    import sys

    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    parser = argparse.ArgumentParser(prog="vla0 eval")
    add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except UserError as e:
        print(f"vla0 eval {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
