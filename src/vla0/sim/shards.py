"""Which shard of an evaluation this process plays: ``--shard i/n``, or the launcher's environment.

``resolve_shard`` reads torchrun's RANK and WORLD_SIZE, or a SLURM array's
SLURM_ARRAY_TASK_ID and SLURM_ARRAY_TASK_COUNT, when ``--shard`` is not given.
"""

from __future__ import annotations

import os
from collections.abc import Mapping

from vla0.errors import UserError

# the launchers whose environment says which shard a process is: (rank variable, count variable, name)
SHARD_LAUNCHERS = (
    ("RANK", "WORLD_SIZE", "torchrun"),
    ("SLURM_ARRAY_TASK_ID", "SLURM_ARRAY_TASK_COUNT", "a SLURM job array"),
)


def is_shard(i: int, n: int) -> bool:
    return n >= 1 and 0 <= i < n


def check_shard(shard: tuple[int, int]) -> tuple[int, int]:
    """``shard`` = (i, n) with 0 <= i < n, or one line."""
    i, n = shard
    if not is_shard(i, n):
        raise UserError(f"shard must be i/n with 0 <= i < n, got {i}/{n}")
    return i, n


def parse_shard(text: str) -> tuple[int, int]:
    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise UserError(f"--shard must look like i/n (e.g. 0/8), got {text!r}") from None
    return check_shard((i, n))


def resolve_shard(text: str | None, environ: Mapping[str, str] = os.environ) -> tuple[tuple[int, int], str]:
    """``--shard i/n`` if given, else the launcher's: torchrun's RANK/WORLD_SIZE, or a SLURM job
    array's SLURM_ARRAY_TASK_ID/SLURM_ARRAY_TASK_COUNT (less SLURM_ARRAY_TASK_MIN, so that
    ``--array=1-8`` gives 0/8 .. 7/8), else 0/1 -> ((i, n), where it came from)."""
    if text is not None:
        return parse_shard(text), "--shard"
    found = []
    for rank, count, name in SHARD_LAUNCHERS:
        if (rank in environ) != (count in environ):
            have, lack = (rank, count) if rank in environ else (count, rank)
            raise UserError(f"{have} is set but {lack} is not: cannot tell this process's shard; give --shard i/n")
        if rank not in environ:
            continue
        try:
            i, n = int(environ[rank]), int(environ[count])
            if rank.startswith("SLURM"):
                i -= int(environ.get("SLURM_ARRAY_TASK_MIN", 0))
        except ValueError:
            raise UserError(
                f"{rank}={environ[rank]!r} and {count}={environ[count]!r} are not a shard (integers "
                "expected); give --shard i/n"
            ) from None
        if not is_shard(i, n):
            raise UserError(f"{rank}/{count} give shard {i}/{n}, not i/n with 0 <= i < n; give --shard i/n")
        found.append(((i, n), f"{rank}/{count} ({name})"))
    if len(found) == 2 and found[0][0] != found[1][0]:
        (a, wa), (b, wb) = found
        raise UserError(f"{wa} say shard {a[0]}/{a[1]} but {wb} say {b[0]}/{b[1]}; give --shard i/n")
    return found[0] if found else ((0, 1), "default")


def shard_line(shard: tuple[int, int], source: str) -> str:
    return f"shard {shard[0]}/{shard[1]} (from {source})"
