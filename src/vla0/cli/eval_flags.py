"""The flags every command that runs a policy shares (``vla0 eval metaworld``, ``vla0 eval libero``,
``vla0 serve``): ensembling, decoding, the served policy's token, and the parallel run
(``--num-envs``, ``--shard``, ``--policy-per-env``)."""

from __future__ import annotations

from vla0.errors import UserError

BASELINES = ("expert", "zero", "blind")


def add_ensemble_flags(p) -> None:
    """One rule for every runner: the checkpoint's ensembling, unless a flag overrides it."""
    from vla0.recipe.ensemble import MODES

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
    from vla0.cli.loading import is_served
    from vla0.sim.shards import resolve_shard, shard_line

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


def add_decode_flags(p) -> None:
    """How a checkpoint decodes, for every command that runs one (``docs/decoding.md``)."""
    p.add_argument("--decode", choices=("greedy", "speculative"), default="greedy",  # vla0.model.decode.DECODES
                   help="greedy, or speculative: each chunk drafted from the previous one and verified in one "
                        "forward; the same actions in fewer forwards (default %(default)s)")
    p.add_argument("--constraint", choices=("tokens", "grammar"), default=None,  # vla0.config.CONSTRAINTS
                   help="what decoding may write: tokens (digits, space, end of turn anywhere: the paper's) or "
                        "grammar (exactly H*D integers in 0..B: nothing left to repair) (default: the checkpoint's)")
    p.add_argument("--compile", action="store_true",
                   help="torch.compile the decode forwards over a static KV cache (CUDA graphs on a GPU); the same "
                        "actions; the first chunks pay for compiling (docs/decoding.md)")


def check_named_tasks(given: str | None, chosen: list) -> list:
    """``chosen``, the tasks ``--tasks given`` resolved to; a UserError where the flag was given but
    names none (``--tasks ,``: otherwise nothing is played and the command succeeds)."""
    if given is not None and not chosen:
        raise UserError(
            f"--tasks {given!r} names no task: give task indices or names, comma-separated, "
            "or leave --tasks out for all of them"
        )
    return chosen
