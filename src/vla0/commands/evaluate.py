"""``vla0 eval <simulator>``: run a policy on seeded episodes; write results.json and results.md.

  vla0 eval metaworld --policy runs/ckpt --tasks reach-v3 --episodes 20 --out runs/eval

``--policy`` is a checkpoint folder, a served policy (``ws://HOST:PORT`` of ``vla0 serve``, with
``--token``) or a baseline: ``expert`` (the scripted expert),
``zero`` (no-op actions) or ``blind`` (replays a training demo of ``--demos``, goal-blind).
A rerun with the same ``--out`` skips finished episodes. ``--num-envs N`` steps N simulator
processes and batches their observations into one decode call per step (the same results);
``--shard i/n`` (default: from torchrun's RANK/WORLD_SIZE or a SLURM array's
SLURM_ARRAY_TASK_ID/SLURM_ARRAY_TASK_COUNT) plays every n-th episode; ``vla0 eval merge`` joins the
shards' folders. ``vla0.commands.eval_libero`` adds ``libero`` and ``merge``.
"""

from __future__ import annotations

import sys
from pathlib import Path

from vla0.errors import UserError

BASELINES = ("expert", "zero", "blind")


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser("eval", help="evaluate a policy in a simulator", description=__doc__.split("\n")[0].replace("``", ""))
    simulators = parser.add_subparsers(dest="simulator", required=True, metavar="SIMULATOR")
    add_metaworld_parser(simulators)
    from vla0.commands import eval_libero

    eval_libero.add_parser(simulators)  # libero, merge


def add_metaworld_parser(simulators) -> None:
    from vla0.sim import metaworld as mw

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
                        f"({mw.STATE_DIM} numbers, the demos' observation.state; default) or full ({mw.FULL_STATE_DIM}, "
                        "goal included, observation.environment_state: a privileged diagnostic)")
    p.set_defaults(func=run_metaworld)


def add_ensemble_flags(p) -> None:
    """One rule for every runner: the checkpoint's ensembling, unless a flag overrides it."""
    from vla0.ensemble import MODES

    p.add_argument("--ensemble", choices=MODES, default=None,
                   help="temporal ensembling: none, v1 (the paper's), v2, act (default: the checkpoint's)")
    p.add_argument("--execute-steps", "--action-horizon", dest="execute_steps", type=int, default=None,
                   help="actions executed per model call (default: the checkpoint's; the paper's is 1)")
    p.add_argument("--max-chunks", type=int, default=None,
                   help="chunks kept for ensembling (default: the checkpoint's; the paper's is 8)")


def add_parallel_flags(p) -> None:
    """--num-envs, --shard and --policy-per-env, the same for every simulator (``vla0.sim.runner``)."""
    p.add_argument("--num-envs", type=int, default=1,
                   help="simulator processes stepped at once; a checkpoint decodes their observations in one "
                        "batched call per step; the same per-episode results as 1 (default %(default)s)")
    p.add_argument("--shard", default=None,
                   help="i/n: this process's part (LIBERO: every n-th task from i, all its episodes in order; with "
                        "--seed-every-episode, and in Meta-World, every n-th (task, episode) from i); join the "
                        "shards' folders with vla0 eval merge. Default: RANK/WORLD_SIZE when set (torchrun), "
                        "else SLURM_ARRAY_TASK_ID/SLURM_ARRAY_TASK_COUNT (a SLURM job array, less "
                        "SLURM_ARRAY_TASK_MIN), else 0/1; the shard used and where it came from are printed")
    p.add_argument("--policy-per-env", action="store_true",
                   help="with --num-envs N: a copy of the checkpoint decodes in each simulator process, one "
                        "observation per call, instead of one batched call here (for a small model on a CPU: "
                        "N cores side by side; the quickstart's evaluation twice as fast on 2 cores; the same episodes)")


def parallel_settings(args) -> tuple[tuple[int, int], int]:
    """(shard, num_envs) from the flags and the launcher's environment; prints the shard's source.
    Refuses --policy-per-env where there is nothing to copy (a baseline, a served policy) or one env."""
    from vla0.sim.runner import resolve_shard, shard_line

    if args.num_envs < 1:
        raise UserError(f"--num-envs must be >= 1, got {args.num_envs}")
    if getattr(args, "policy_per_env", False):
        if args.num_envs < 2:
            raise UserError("--policy-per-env copies the checkpoint into each simulator process: give it with "
                            f"--num-envs 2 or more (got --num-envs {args.num_envs})")
        if args.policy in BASELINES or is_served(args.policy):
            raise UserError(f"--policy-per-env copies a checkpoint into each simulator process; --policy "
                            f"{args.policy} is not a checkpoint")
    shard, source = resolve_shard(args.shard)
    print(shard_line(shard, source), flush=True)
    return shard, args.num_envs


def add_token_flag(p) -> None:
    p.add_argument("--token", default=None, help="the token of a served policy (--policy ws://HOST:PORT)")


def is_served(spec: str) -> bool:
    return spec.startswith(("ws://", "wss://"))


def load_served(url: str, args):
    """A policy served by ``vla0 serve`` and the identity the runner records: the URL, the served
    checkpoint and its digest, and the server's ensembling (so a folder made through one served
    checkpoint refuses another). ``(client, identity)``."""
    from vla0.client import PolicyClient
    from vla0.ensemble import EnsembleConfig
    from vla0.sim.runner import ensemble_identity

    for flag in ("ensemble", "execute_steps", "max_chunks"):
        if getattr(args, flag, None) is not None:
            raise UserError(f"--{flag.replace('_', '-')}: a served policy ensembles on the server; give the flag "
                            "to vla0 serve")  # fmt: skip
    client = PolicyClient(url, token=getattr(args, "token", None))
    meta = client.metadata
    identity = {"policy": url, "policy_digest": meta.get("policy_digest"), "served_checkpoint": meta.get("checkpoint")}
    return client, {**identity, **ensemble_identity(EnsembleConfig(**meta["ensemble"]))}


class ServedFactory:
    """A served policy for ``--num-envs`` > 1: every simulator process opens its own connection on
    first use (one episode stream each; the server batches their requests). A ``task -> policy``
    factory, so the runner sends it to the workers rather than batching here."""

    def __init__(self, client):
        self.url, self.token, self.metadata = client.url, client.token, client.metadata
        self._client = client  # the main process's, until the factory is sent to a worker

    def __call__(self, task: str):
        if self._client is None:
            from vla0.client import PolicyClient

            self._client = PolicyClient(self.url, token=self.token)
        return self._client

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_client": None}


def served_for(policy, spec: str, num_envs: int):
    """``policy`` itself, or for a served one run in several simulator processes a ``ServedFactory``."""
    return ServedFactory(policy) if is_served(spec) and num_envs > 1 else policy


def add_decode_flags(p) -> None:
    """How a checkpoint decodes, for every command that runs one (``docs/decoding.md``)."""
    p.add_argument("--decode", choices=("greedy", "speculative"), default="greedy",  # vla0.decode.DECODES
                   help="greedy, or speculative: each chunk drafted from the previous one and verified in one "
                        "forward; the same actions in fewer forwards (default %(default)s)")
    p.add_argument("--constraint", choices=("tokens", "grammar"), default=None,  # vla0.config.CONSTRAINTS
                   help="what decoding may write: tokens (digits, space, end of turn anywhere: the paper's) or "
                        "grammar (exactly H*D integers in 0..B: nothing left to repair) (default: the checkpoint's)")


def load_checkpoint(path: str | Path, args, check=None, device: str | None = None):
    """A checkpoint as a policy, with the ensembling flags of ``args`` over its own, and the
    identity the runner records: ``(policy, identity)``. ``check(config)`` may refuse the
    checkpoint before its weights are loaded."""
    import dataclasses

    from vla0.config import PolicyConfig
    from vla0.policy import Policy  # the model stack, loaded only for a real checkpoint
    from vla0.sim.runner import checkpoint_identity, ensemble_identity

    path = Path(path).expanduser()
    config = PolicyConfig.load(path)
    if check is not None:
        check(config)
    flags = (("mode", args.ensemble), ("execute_steps", args.execute_steps), ("max_chunks", args.max_chunks))
    try:
        ensemble = dataclasses.replace(config.ensemble, **{k: v for k, v in flags if v is not None})
    except ValueError as e:
        raise UserError(str(e)) from None
    decode, constraint = getattr(args, "decode", "greedy"), getattr(args, "constraint", None)
    device = device or _launcher_device()
    policy = Policy.from_pretrained(path, ensemble=ensemble, device=device, decode=decode, constraint=constraint)
    identity = {**checkpoint_identity(path), **ensemble_identity(ensemble)}
    if constraint not in (None, config.constraint):  # the checkpoint's own is in its digest; decode changes nothing
        identity["constraint"] = constraint
    return policy, identity


def _launcher_device() -> str | None:
    """Under torchrun each rank is one shard: it takes its own GPU (LOCAL_RANK), not all cuda:0."""
    import os

    import torch

    local = os.environ.get("LOCAL_RANK")
    return f"cuda:{local}" if local is not None and local.isdigit() and torch.cuda.is_available() else None


def load_policy(args):
    """``(policy, identity)``: a policy object, or a ``task -> policy`` factory for the per-task baselines."""
    import functools

    from vla0.policy_base import ZeroPolicy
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
    if is_served(spec):
        policy, identity = load_served(spec, args)
        if policy.action_dim != mw.ACTION_DIM:
            raise UserError(f"{spec} predicts {policy.action_dim}-D actions; Meta-World needs {mw.ACTION_DIM}")
        return policy, identity
    if not Path(spec).is_dir():
        raise UserError(f"--policy {spec!r} is neither a checkpoint folder nor one of {', '.join(BASELINES)}")

    def check(config):
        if config.action.action_dim != mw.ACTION_DIM:
            raise UserError(f"{spec} predicts {config.action.action_dim}-D actions; Meta-World needs {mw.ACTION_DIM}")

    return load_checkpoint(spec, args, check)


def trained_image_size(policy) -> int | None:
    """The side of the frames the checkpoint was trained on (``camera_shape`` of its metadata), if known."""
    shape = (getattr(policy, "metadata", None) or {}).get("camera_shape")
    return int(shape[0]) if shape else None


def run_metaworld(args) -> int:
    from vla0.sim import metaworld as mw
    from vla0.sim.results import markdown_table

    tasks = mw.check_tasks(args.tasks)
    if args.episodes < 1:
        raise UserError(f"--episodes must be >= 1, got {args.episodes}")
    shard, num_envs = parallel_settings(args)
    seeds = mw.eval_seeds(args.episodes, args.seed_start)
    demos_size = None
    if args.demos:  # checked before a model is loaded
        mw.check_disjoint(tasks, seeds, args.demos)
        demos_size = mw.load_demos_meta(args.demos)["image_size"]
    policy, identity = load_policy(args)
    policy = served_for(policy, args.policy, num_envs)
    # render as the training frames were rendered, so the policy's own crop and resize match
    meta = getattr(policy, "metadata", None)  # a checkpoint, local or served; the baselines render only for videos
    checkpoint = meta is not None
    trained = (trained_image_size(policy) or demos_size) if checkpoint else None
    image_size = args.image_size or trained or demos_size or mw.DEFAULT_IMAGE_SIZE
    if args.image_size and trained and args.image_size != trained:
        print(f"warning: rendering at {args.image_size} px, but {args.policy} was trained on {trained} px frames",
              file=sys.stderr, flush=True)  # fmt: skip
    cameras = mw.camera_names(args.cameras) if args.cameras else None
    if checkpoint and meta["use_state"]:
        trained, dim = meta["state_dim"], mw.FULL_STATE_DIM if args.state == "full" else mw.STATE_DIM
        if trained != dim:
            hint = {mw.STATE_DIM: "proprio", mw.FULL_STATE_DIM: "full"}.get(trained)
            raise UserError(f"{args.policy} was trained with a {trained}-D state in its prompt; --state "
                            f"{args.state} gives {dim}" + (f": use --state {hint}" if hint else ""))
    summary = mw.run(policy, tasks, args.episodes, seeds, args.out,
                     max_steps=args.max_steps, image_size=image_size, cameras=cameras, video=args.video,
                     demos=args.demos, meta=identity, full_state=args.state == "full", shard=shard,
                     num_envs=num_envs, policy_per_env=args.policy_per_env)
    print(markdown_table(summary))
    print(f"results written to {args.out}")
    return 0
