"""``vla0 eval <simulator>``: run a policy on seeded episodes; write results.json and results.md.

  vla0 eval metaworld --policy runs/ckpt --tasks reach-v3 --episodes 20 --out runs/eval

``--policy`` is a checkpoint folder, a served policy (``ws://HOST:PORT`` of ``vla0 serve``, with
``--token``) or a baseline: ``expert`` (the scripted expert),
``zero`` (no-op actions) or ``blind`` (replays a training demo of ``--demos``, goal-blind).
A rerun with the same ``--out`` skips finished episodes. ``--num-envs N`` steps N simulator
processes and batches their observations into one decode call per step (the same results);
``--shard i/n`` (default: from torchrun's RANK/WORLD_SIZE or a SLURM array's
SLURM_ARRAY_TASK_ID/SLURM_ARRAY_TASK_COUNT) plays every n-th episode; ``vla0 eval merge`` joins the
shards' folders. ``vla0.cli.eval_libero`` adds ``libero`` and ``merge``.
"""

from __future__ import annotations

import sys
from pathlib import Path

from vla0.cli import loading  # looked up at each call (tests replace load_checkpoint)
from vla0.cli.eval_flags import (
    BASELINES,
    add_decode_flags,
    add_ensemble_flags,
    add_parallel_flags,
    add_token_flag,
    parallel_settings,
)
from vla0.errors import UserError


def add_metaworld_parser(simulators) -> None:
    from vla0.sim import metaworld as mw
    from vla0.sim import metaworld_env as mwe

    p = simulators.add_parser("metaworld", help="Meta-World v3 tasks",
                              description=__doc__.split("\n\n")[1].replace("\n", " "))
    p.add_argument("--policy", required=True,
                   help=f"checkpoint folder, ws://HOST:PORT of vla0 serve, or one of {', '.join(BASELINES)}")
    add_token_flag(p)
    p.add_argument("--tasks", required=True, help="comma-separated Meta-World v3 tasks")
    p.add_argument("--episodes", type=int, required=True, help="episodes per task")
    p.add_argument("--out", required=True, help="results folder (reused: finished episodes are skipped)")
    p.add_argument("--seed-start", type=int, default=mw.EVAL_SEED_START,
                   help="seed of episode 0; episode i gets seed-start + i (default %(default)s)")
    p.add_argument("--max-steps", type=int, default=mw.DEFAULT_MAX_STEPS,
                   help="steps before an episode counts as failed (default %(default)s)")
    p.add_argument("--demos", default=None,
                   help="the training demo dataset: its seeds are refused for evaluation; needed by --policy blind")
    add_ensemble_flags(p)
    add_decode_flags(p)
    add_parallel_flags(p)
    p.add_argument("--image-size", type=int, default=None,
                   help="rendered image side (default: the checkpoint's training frames, else those of --demos, else 224)")
    p.add_argument("--cameras", default=None, help="comma-separated cameras (default: the policy's)")
    p.add_argument("--video", action="store_true", help="write an mp4 of every episode under OUT/videos")
    p.add_argument("--state", choices=("proprio", "full"), default="proprio",
                   help="what obs['state'] holds for a policy trained with the state in its prompt: proprio "
                        f"({mwe.STATE_DIM} numbers, the demos' observation.state; default) or full ({mwe.FULL_STATE_DIM}, "
                        "goal included, observation.environment_state: a privileged diagnostic)")
    p.set_defaults(func=run_metaworld)


def load_policy(args):
    """``(policy, identity)``: a policy object, or a ``task -> policy`` factory for the per-task baselines."""
    import functools

    from vla0.policy.stream import ZeroPolicy
    from vla0.sim import metaworld as mw

    spec = args.policy
    if spec == "expert":
        return mw.ExpertPolicy, {"policy": "expert"}
    if spec == "zero":
        return ZeroPolicy(mw.ACTION_DIM), {"policy": "zero"}
    if spec == "blind":
        if args.demos is None:
            raise UserError("--policy blind replays a training demo: give the dataset with --demos")
        demos = str(Path(args.demos).resolve())
        # a partial, not a lambda: --num-envs sends it to the simulator processes
        return functools.partial(mw.goal_blind_policy, args.demos), {"policy": "blind", "demos": demos}
    if loading.is_served(spec):
        policy, identity = loading.load_served(spec, args)
        if policy.action_dim != mw.ACTION_DIM:
            raise UserError(f"{spec} predicts {policy.action_dim}-D actions; Meta-World needs {mw.ACTION_DIM}")
        return policy, identity
    if not Path(spec).is_dir():
        raise UserError(f"--policy {spec!r} is neither a checkpoint folder nor one of {', '.join(BASELINES)}")

    def check(config):
        if config.action.action_dim != mw.ACTION_DIM:
            raise UserError(f"{spec} predicts {config.action.action_dim}-D actions; Meta-World needs {mw.ACTION_DIM}")

    return loading.load_checkpoint(spec, args, check)


def run_metaworld(args) -> int:
    from vla0.sim import metaworld as mw
    from vla0.sim import metaworld_env as mwe
    from vla0.sim.results import markdown_table

    tasks = mw.check_tasks(args.tasks)
    if args.episodes < 1:
        raise UserError(f"--episodes must be >= 1, got {args.episodes}")
    if args.image_size is not None:  # 0 is a size, not "not given"
        mwe.check_image_size(args.image_size)
    shard, num_envs = parallel_settings(args)
    seeds = mw.eval_seeds(args.episodes, args.seed_start)  # before anything is created
    demos_size = None
    if args.demos:  # checked before a model is loaded
        mw.check_disjoint(tasks, seeds, args.demos)
        demos_size = mw.load_demos_meta(args.demos)["image_size"]
    policy, identity = load_policy(args)
    policy = loading.served_for(policy, args.policy, num_envs)
    # render as the training frames were rendered, so the policy's own crop and resize match
    meta = getattr(policy, "metadata", None)  # a checkpoint, local or served; the baselines render only for videos
    checkpoint = meta is not None
    trained = (loading.trained_image_size(policy) or demos_size) if checkpoint else None
    image_size = args.image_size if args.image_size is not None else trained or demos_size or mw.DEFAULT_IMAGE_SIZE
    if args.image_size is not None and trained and args.image_size != trained:
        print(
            f"warning: rendering at {args.image_size} px, but {args.policy} was trained on {trained} px frames",
            file=sys.stderr,
            flush=True,
        )
    cameras = mw.camera_names(args.cameras) if args.cameras else None
    if checkpoint and meta["use_state"]:
        trained, dim = meta["state_dim"], mwe.FULL_STATE_DIM if args.state == "full" else mwe.STATE_DIM
        if trained != dim:
            hint = {mwe.STATE_DIM: "proprio", mwe.FULL_STATE_DIM: "full"}.get(trained)
            raise UserError(f"{args.policy} was trained with a {trained}-D state in its prompt; --state "
                            f"{args.state} gives {dim}" + (f": use --state {hint}" if hint else ""))
    summary = mw.run(policy, tasks, args.episodes, seeds, args.out,
                     max_steps=args.max_steps, image_size=image_size, cameras=cameras, video=args.video,
                     demos=args.demos, meta=identity, full_state=args.state == "full", shard=shard,
                     num_envs=num_envs, policy_per_env=args.policy_per_env)
    print(markdown_table(summary))
    print(f"results written to {args.out}")
    return 0
