"""The one episode loop every simulator shares: folder claim, lock, resumable log, progress,
videos and the policy's decode counters.

    results = run_episodes(sim, policy, items, out_dir, identity, what="vla0 eval metaworld")

A simulator module (``vla0.sim.metaworld``, ``vla0.sim.libero``) turns its protocol into a
list of ``WorkItem``s and a ``Simulator`` (``vla0.sim.episode``: build an environment, play one
episode); this module does everything around that and knows neither simulator nor model.
``policy`` is anything with ``reset()`` and ``act(obs)``, or a callable ``task -> policy`` for
per-task scripted policies.

``num_envs=N`` plays N episodes at once, each in a simulator process of its own
(``vla0.sim.vectorised``). A model policy (one with ``predict_chunks``) stays in this process
and decodes for the N envs in batched calls, so every episode gets the actions, and the decode
counters, it gets with N = 1; scripted policies, and a copy of a model policy with
``policy_per_env`` (one observation per decode call, in N processes side by side: faster on a
CPU with a core per env, where one batched call leaves the other cores idle while it runs),
run in the workers. Episodes that share an environment in sequence (LIBERO's env seeded once
per task: later episodes follow from earlier ones) stay together in one worker, in order;
independent ones are spread over the workers.

Which shard a process plays is ``vla0.sim.shards`` (``--shard``, or torchrun's / a SLURM
array's environment).

An output folder belongs to what produced it: ``identity`` (the policy's name or checkpoint
digest, its model's device type and dtype, and every setting that changes results;
``vla0.sim.identity``) is written to ``run.json`` on the first run, and a later run whose
identity differs is refused with the first field that differs, so that episodes of two
policies are never counted together. One writer at a time: the folder is locked
(``vla0.storage.lock.FolderLock``) for the whole run.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from vla0.errors import UserError
from vla0.sim.counters import decode_rates, rates_line
from vla0.sim.episode import Simulator, VideoRequest, WorkItem, play_item
from vla0.sim.identity import claim_folder
from vla0.sim.results import EPISODES_FILE, EpisodeLog, EpisodeResult
from vla0.sim.vectorised import play_vectorised
from vla0.storage.lock import FolderLock

# ---------------------------------------------------------------- the loop


def run_episodes(sim: Simulator, policy, items: Sequence[WorkItem], out_dir: str | Path, identity: dict, *,
                 what: str, write: Callable[[list[EpisodeResult]], Any] | None = None, video: bool = False,
                 video_dir: str | Path | None = None, progress: bool = True, num_envs: int = 1,
                 video_episodes: int | None = None, policy_per_env: bool = False):
    """Play every item not yet in ``out_dir``'s log; return ``write(results)`` (default: the results),
    ``results`` being those of ``items`` (``asked_results``), not every episode the folder holds.

    Videos go to ``video_dir`` (default ``out_dir/videos``), named by ``sim.video_name``; with
    ``video_episodes`` only episodes whose index is below it get one (the first N of each task).
    ``num_envs`` > 1 plays that many episodes at once (see the module docstring); a model policy
    decodes for all of them in batches here, or with ``policy_per_env`` a copy of it runs in each
    simulator process (one observation per call, as with ``num_envs`` 1: on a CPU with a core per
    env the model calls then run side by side)."""
    if num_envs < 1:
        raise UserError(f"--num-envs must be >= 1, got {num_envs}")
    from tqdm import tqdm

    out = Path(out_dir)
    videos = VideoRequest(Path(video_dir) if video_dir is not None else out / "videos", video_episodes) if video else None
    with FolderLock(out, what):
        claim_folder(out, identity)
        log = EpisodeLog(out)
        finished = {r.key: r for r in log.read()}
        todo = []
        for item in items:
            done = finished.get(item.key)
            if done is not None and done.seed != item.seed:
                raise UserError(
                    f"{out} already holds {item.task} episode {item.episode} with seed {done.seed}, "
                    f"not {item.seed}; use another --out"
                )
            if done is None:
                todo.append(item)
        print(f"{what}: {len(items)} episodes, {len(items) - len(todo)} already done in {out}", flush=True)
        bar = tqdm(
            total=sum(i.max_steps for i in todo),
            desc=what.removeprefix("vla0 "),
            unit="step",
            disable=not progress,
            dynamic_ncols=True,
        )
        per_task = isinstance(policy, type) or not hasattr(policy, "act")  # a class is a factory too

        def record(item, success, steps, extra, seconds, counts, video_path):
            nonlocal played, wins
            bar.total -= item.max_steps - steps  # an episode that ends early frees its remaining steps
            extra = {**extra, "seconds": seconds, **counts}
            if video_path is not None:
                extra["video"] = os.path.relpath(video_path, out)
            log.append(EpisodeResult(item.suite, item.task, item.episode, item.seed, success, steps, extra))
            played, wins = played + 1, wins + success
            bar.set_postfix_str(f"episodes {played}/{len(todo)}, success {wins}/{played}", refresh=True)

        played = wins = 0
        try:
            if num_envs > 1 and len(todo) > 1:
                play_vectorised(sim, policy, todo, num_envs, record, bar, videos, policy_per_env)
            else:
                _play_serially(sim, policy, per_task, todo, record, bar, videos)
        finally:
            bar.close()
        results = asked_results(out, items, log.read())
        returned = write(results) if write is not None else results
    rates = decode_rates(results)
    if rates is not None:
        print(rates_line(rates), flush=True)
    return returned


def asked_results(out: Path, items: Sequence[WorkItem], logged: Sequence[EpisodeResult]) -> list[EpisodeResult]:
    """The results of exactly the episodes asked for, in their order: a rerun with fewer episodes
    (or tasks) than the folder holds reports what it asked, not the folder's larger count. The log
    keeps every episode (``vla0 eval merge`` joins logs); a line says how many were left out."""
    by_key = {r.key: r for r in logged}
    results = [by_key[item.key] for item in items if item.key in by_key]
    others = len(by_key) - len(results)
    if others:
        print(
            f"{out} also holds {others} episodes this run did not ask for: results.json counts the "
            f"{len(results)} asked ({EPISODES_FILE} keeps all)",
            flush=True,
        )
    return results


def _play_serially(sim: Simulator, policy, per_task: bool, todo: Sequence[WorkItem], record, bar, videos):
    env = env_key = task = task_policy = None
    try:
        for item in todo:
            if env is None or item.env_key != env_key:
                if env is not None:
                    env.close()
                env, env_key = sim.make_env(item), item.env_key
            if task_policy is None or (per_task and item.task != task):
                task, task_policy = item.task, policy(item.task) if per_task else policy
            record(item, *play_item(sim, env, task_policy, item, lambda: bar.update(1), videos))
    finally:
        if env is not None:
            env.close()
