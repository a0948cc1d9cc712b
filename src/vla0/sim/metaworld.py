"""Meta-World v3: seeded episodes, expert demonstrations as a LeRobot dataset, and the runner.

  MetaWorldEnv(task, seed)        one episode's env (``vla0.sim.metaworld_env``, with the tasks and cameras)
  ExpertPolicy(task)              Meta-World's scripted expert behind the policy interface
  goal_blind_policy(demos, task)  replays one training demo open-loop (a baseline)
  load_demos_meta(dataset)        the record of a demo dataset (``vla0.sim.metaworld_demos`` writes them)
  MetaWorldSim                    the environment side of ``vla0.sim.runner``'s episode loop
  run(policy, ...) -> summary     the runner contract of ``vla0.sim.results``
  merge(dirs, out) -> summary     shards' folders joined into a new one (``vla0.sim.merge``)

Seeding. In Meta-World 3.1.1 ``env.reset(seed=...)`` ignores its seed, so an episode is
identified by the seed its env was *built* with: every episode gets a fresh
goal-observable env made with ``seed=s`` (its goal and object positions follow from s).
Convention: demonstrations use seeds counting up from ``DEMO_SEED_START`` (0), evaluation
from ``EVAL_SEED_START`` (10_000); ``generate_demos`` refuses to reach into the evaluation
range and ``run`` refuses seeds that a demo dataset recorded for the same task.

This module knows nothing about models; the episode loop, log, folder identity, lock,
progress and videos are ``vla0.sim.runner``'s. metaworld and mujoco are imported inside
functions, so importing this module is cheap.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from vla0.errors import UserError
from vla0.keys import IMAGES
from vla0.policy.stream import ChunkPolicy
from vla0.recipe.ensemble import EnsembleConfig
from vla0.sim.counters import decode_rates
from vla0.sim.episode import WorkItem
from vla0.sim.identity import policy_identity
from vla0.sim.merge import merge_folders
from vla0.sim.metaworld_env import (
    ACTION_DIM,
    DEFAULT_CAMERAS,
    DEFAULT_IMAGE_SIZE,
    FPS,
    INSTRUCTIONS,
    RAW_OBS,
    MetaWorldEnv,
    camera_names,
    check_image_size,
    check_tasks,
)
from vla0.sim.replay import ReplayPolicy, episode_actions
from vla0.sim.results import write_results
from vla0.sim.runner import run_episodes
from vla0.sim.shards import check_shard
from vla0.storage.records import read_record

SUITE = "metaworld"
DEFAULT_MAX_STEPS = 300  # env limit is 500; the experts need 30-150 steps
DEMO_SEED_START = 0
EVAL_SEED_START = 10_000
DEMOS_META_FILE = "meta/vla0_demos.json"  # inside a demo dataset: task -> seeds, episodes
PARTIAL_SUFFIX = ".partial"  # OUT.partial/dataset: a demo dataset being recorded


class ExpertPolicy(ChunkPolicy):
    """Meta-World's scripted expert for one task; reads ``obs[RAW_OBS]``, needs no images."""

    action_dim, horizon, cameras = ACTION_DIM, 1, ()

    def __init__(self, task: str):
        from metaworld.policies import ENV_POLICY_MAP

        super().__init__(EnsembleConfig(mode="none"))
        check_tasks([task])
        self.task = task
        self.expert = ENV_POLICY_MAP[task]()

    def predict_chunk(self, obs: dict) -> np.ndarray:  # [1, 4]
        if RAW_OBS not in obs:
            raise ValueError(f"ExpertPolicy needs obs[{RAW_OBS!r}], the full Meta-World vector (see MetaWorldEnv)")
        with warnings.catch_warnings():  # some experts' gains exceed 1 by design; the env clips, and so do we
            warnings.filterwarnings("ignore", "Constant.*may be too high", UserWarning)
            action = self.expert.get_action(np.asarray(obs[RAW_OBS], dtype=np.float64))
        return np.clip(action, -1.0, 1.0)[None].astype(np.float64)


def partial_folder(out: str | Path) -> Path:
    """Where ``vla0.sim.metaworld_demos.generate_demos`` builds ``out`` (the dataset itself is its ``dataset/``)."""
    return Path(f"{Path(out)}{PARTIAL_SUFFIX}")


def load_demos_meta(dataset_dir: str | Path) -> dict:
    """The record of a finished demo dataset; UserError for an unfinished or foreign folder."""
    path = Path(dataset_dir) / DEMOS_META_FILE
    if not path.exists():
        hint = f"; an unfinished one is in {partial_folder(dataset_dir)}" if partial_folder(dataset_dir).exists() else ""
        raise UserError(f"{dataset_dir} is not a vla0 Meta-World demo dataset (no {DEMOS_META_FILE}){hint}")
    record = read_record(path, fix="the dataset folder is damaged")
    if record.get("complete") is False:  # datasets of older versions have no such field: finished
        raise UserError(
            f"{dataset_dir} is an unfinished demo dataset (complete: false in {DEMOS_META_FILE}): "
            "rerun the `vla0 demos` command that made it"
        )
    return record


def demo_seeds(demos: str | Path | dict) -> dict[str, list[int]]:
    """task -> seeds of the kept training episodes, from a dataset folder or such a dict."""
    if isinstance(demos, dict):
        return {t: [int(s) for s in seeds] for t, seeds in demos.items()}
    return {t: v["seeds"] for t, v in load_demos_meta(demos)["tasks"].items()}


def goal_blind_policy(demos: str | Path, task: str, demo: int = 0) -> ReplayPolicy:
    """A baseline: the actions of training demo number ``demo`` of ``task``, replayed blind.

    Evaluation seeds differ from demo seeds, so this shows how much of a task is solved
    without looking at where the goal is."""
    check_tasks([task])
    tasks = load_demos_meta(demos)["tasks"]
    if task not in tasks or not tasks[task]["episode_index"]:
        raise UserError(f"the demo dataset {demos} has no episode of {task}; it has {', '.join(tasks)}")
    return ReplayPolicy(episode_actions(demos, tasks[task]["episode_index"][demo]))


def check_max_steps(max_steps: int) -> None:
    if not 1 <= max_steps <= 500:
        raise UserError(f"max_steps must be in 1..500 (Meta-World's episode limit), got {max_steps}")


def rollout(policy, env: MetaWorldEnv, max_steps: int, record: bool = False, on_step=None):
    """Run one episode until success or ``max_steps``; ``on_step()`` after every step.
    Returns (success, steps, frames): frames are (obs, action) pairs when ``record``."""
    policy.reset()
    obs, frames = env.reset(), []
    for step in range(1, max_steps + 1):
        action = np.asarray(policy.act(obs), dtype=np.float64).reshape(-1)
        if record:
            frames.append((obs, np.clip(action, -1.0, 1.0)))
        # images only where they are looked at: a chunk policy's next act may not call the model
        obs, success = env.step(action, render=record or getattr(policy, "needs_chunk", True))
        if on_step is not None:
            on_step()
        if success:
            return True, step, frames
    return False, max_steps, frames


def check_disjoint(tasks: Sequence[str], seeds: Sequence[int], demos: str | Path | dict) -> None:
    """UserError if any evaluation seed of a task was one of its training demos."""
    used = demo_seeds(demos)
    for task in tasks:
        overlap = sorted(set(seeds) & set(used.get(task, [])))
        if overlap:
            raise UserError(f"evaluation seeds {overlap[:5]} of {task} were training demos; "
                            f"use seeds from {EVAL_SEED_START} upward")


MAX_SEED = 2**32 - 1  # numpy's seeds, which Meta-World's env is built with, are 0..2**32 - 1


def check_seeds(seeds: Sequence[int], flag: str = "--seed-start") -> None:
    """Refuse seeds Meta-World cannot build an env with (negative, or past ``MAX_SEED``), naming ``flag``."""
    bad = [s for s in seeds if not 0 <= s <= MAX_SEED]
    if bad:
        raise UserError(f"{flag}: Meta-World seeds are 0..{MAX_SEED}, got {bad[0]}")


def eval_seeds(episodes: int, seed_start: int = EVAL_SEED_START) -> list[int]:
    """The seeds of ``episodes`` episodes from ``seed_start`` (checked: before anything is created)."""
    seeds = list(range(seed_start, seed_start + episodes))
    check_seeds(seeds[:1] + seeds[-1:])
    return seeds


class MetaWorldSim:
    """The ``vla0.sim.episode.Simulator`` of Meta-World: one fresh env per episode (its seed
    fixes the goal and objects), rendered at ``image_size``; videos show the cameras side by side."""

    fps = FPS
    independent_episodes = True  # each episode's env is built from its own seed

    def __init__(self, image_size: int, cameras: Sequence[str], full_state: bool):
        self.image_size, self.cameras, self.full_state = image_size, tuple(cameras), full_state

    def make_env(self, item: WorkItem) -> MetaWorldEnv:
        return MetaWorldEnv(
            item.task, item.seed, image_size=self.image_size, cameras=self.cameras, full_state=self.full_state
        )

    def play(self, env: MetaWorldEnv, policy, item: WorkItem, on_step, frames):
        success, steps, pairs = rollout(policy, env, item.max_steps, record=frames is not None, on_step=on_step)
        if frames is not None:
            frames += [np.concatenate([obs[IMAGES][c] for c in self.cameras], axis=1) for obs, _ in pairs]
            frames.append(np.concatenate(list(env.render().values()), axis=1))  # the final state
        extra = {
            "instruction": INSTRUCTIONS[item.task],
            "max_steps": item.max_steps,
            "min_target_distance": env.min_target_distance,
        }
        return success, steps, extra

    def video_name(self, item: WorkItem, success: bool) -> str:
        return f"{item.task}_ep{item.episode:03d}_seed{item.seed}_{'ok' if success else 'fail'}.mp4"


def run(policy, tasks: str | Sequence[str], episodes: int, seeds: Sequence[int] | None = None,
        out_dir: str | Path = "runs/eval-metaworld", *, max_steps: int = DEFAULT_MAX_STEPS,
        image_size: int = DEFAULT_IMAGE_SIZE, cameras: Sequence[str] | None = None, video: bool = False,
        demos: str | Path | dict | None = None, meta: dict | None = None, progress: bool = True,
        full_state: bool = False, video_dir: str | Path | None = None, shard: tuple[int, int] = (0, 1),
        num_envs: int = 1, video_episodes: int | None = None, policy_per_env: bool = False) -> dict:
    """Evaluate ``policy`` on ``episodes`` seeded episodes of each task; return the summary.

    ``policy`` has ``reset()`` and ``act(obs)``, or is a callable ``task -> policy`` (for
    per-task policies such as ``ExpertPolicy``). Episode i of every task uses ``seeds[i]``
    (default ``EVAL_SEED_START + i``). Episodes already in ``out_dir``'s log are skipped.
    ``cameras`` default to ``policy.cameras`` if it has them, else ``DEFAULT_CAMERAS``.
    ``demos`` (a demo dataset folder or a task -> seeds dict) makes overlapping seeds an error.
    ``full_state`` gives the policy all 39 observation numbers, goal included, as ``obs["state"]``
    (a privileged diagnostic, the demos' ``observation.environment_state``).
    ``meta`` names the policy (``{"policy": ..., "policy_digest": ...}``) and joins the
    folder's identity: a folder made by another policy or other settings is refused.
    Videos go to ``video_dir`` (default ``out_dir/videos``); ``video_episodes`` N: of the first N
    episodes of each task only (default: every episode). ``shard=(i, n)`` plays every n-th
    (task, episode) from i (the episodes are independent; ``merge`` joins the shards); ``num_envs`` > 1 plays that many episodes at once in
    simulator processes, with the same results (``vla0.sim.runner``); ``policy_per_env``: a model
    policy decodes in each of them rather than in batches here.
    """
    tasks = check_tasks(tasks)
    seeds = list(seeds) if seeds is not None else eval_seeds(episodes)
    if len(seeds) < episodes:
        raise UserError(f"{episodes} episodes need {episodes} seeds, got {len(seeds)}")
    seeds = seeds[:episodes]
    check_seeds(seeds, "seeds")
    check_max_steps(max_steps)
    check_image_size(image_size, "image_size")
    if demos is not None:
        check_disjoint(tasks, seeds, demos)
    is_factory = isinstance(policy, type) or not hasattr(policy, "act")
    probe = policy(tasks[0]) if is_factory else policy
    if cameras is None:
        cameras = getattr(probe, "cameras", None)
        cameras = DEFAULT_CAMERAS if cameras is None else cameras
    cameras = camera_names(cameras)
    render_cameras = cameras or (DEFAULT_CAMERAS if video else ())
    name = policy_identity(policy if is_factory else probe)
    if is_factory:
        name.update({k: v for k, v in policy_identity(probe).items() if k != "policy"})
    identity = {
        **name,
        **(meta or {}),
        "suite": SUITE,
        "max_steps": max_steps,
        "image_size": image_size if cameras else None,
        "cameras": list(cameras),
        "state": "full" if full_state else "proprio",
        "seed_start": seeds[0] if seeds else None,  # the seeds: shards, resumes of another --seed-start are refused
    }
    i, n = check_shard(shard)
    items = [
        WorkItem(SUITE, task, episode, seed, max_steps, (task, seed))
        for task in tasks
        for episode, seed in enumerate(seeds)
    ][i::n]

    what = "vla0 eval metaworld" + (f" (shard {i}/{n})" if n > 1 else "")
    write = lambda results: write_metaworld_results(out_dir, results, identity)
    return run_episodes(
        MetaWorldSim(image_size, render_cameras, full_state),
        policy,
        items,
        out_dir,
        identity,
        what=what,
        write=write,
        video=video,
        video_dir=video_dir,
        progress=progress,
        num_envs=num_envs,
        video_episodes=video_episodes,
        policy_per_env=policy_per_env,
    )


def write_metaworld_results(out_dir: str | Path, results: list, identity: dict) -> dict:
    """results.json (the folder's identity and decode rates as ``meta``, the summary, every episode)
    and results.md; return the summary."""
    return write_results(out_dir, results, meta={**identity, "decode": decode_rates(results)})


def merge(dirs: Sequence[str | Path], out_dir: str | Path) -> dict:
    """Join the logs of Meta-World output folders (shards of ``shard=(i, n)``, or runs of other tasks)
    into the new folder ``out_dir``, with the checks of ``vla0.sim.merge`` (equal settings, each
    episode once, nothing overwritten); return the summary."""

    def check(folder: Path, settings: dict) -> None:
        if settings.get("suite") != SUITE:
            raise UserError(f"{folder} is not a Meta-World output folder (its run.json has no suite {SUITE!r})")

    return merge_folders(dirs, out_dir, write_metaworld_results, check=check)
