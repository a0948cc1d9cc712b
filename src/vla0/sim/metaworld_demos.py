"""Meta-World expert demonstrations as a LeRobot v3.0 dataset, all or nothing.

    record = generate_demos(["reach-v3"], 50, "data/reach")   # what ``vla0 demos metaworld`` runs

Only successful expert episodes are kept; their seeds, the rejected seeds and the settings
go to ``meta/vla0_demos.json`` (read back by ``vla0.sim.metaworld.load_demos_meta``). The
dataset is built in ``OUT.partial/dataset`` and renamed to ``OUT`` when finished, so a kill
never leaves a half-made ``OUT``; the same call again starts an unfinished one over.
``num_envs=N`` plays N seeds at once in spawned simulator processes and keeps their episodes
in seed order: the same dataset as one process, in about 1/N of the time on N cores (the
single process keeps one core busy; PNG encoding and the renderer's threads take little).
The folder, its lock and claim, and the pool are ``vla0.sim.demos``', shared with LIBERO's recorder.
"""

from __future__ import annotations

import contextlib
import shutil
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from vla0.errors import UserError
from vla0.keys import IMAGES, INSTRUCTION, STATE
from vla0.sim import metaworld as mw
from vla0.sim.demos import (
    WRITER_THREADS,
    build_demos,
    check_counts,
    played_in_order,
    quiet_dataset_bars,
    simulator_pool,
    unfinished_record,
)
from vla0.sim.metaworld import (
    DEFAULT_MAX_STEPS,
    DEMO_SEED_START,
    DEMOS_META_FILE,
    EVAL_SEED_START,
    SUITE,
    ExpertPolicy,
    check_max_steps,
)
from vla0.sim.metaworld_env import (
    ACTION_DIM,
    DEFAULT_CAMERAS,
    DEFAULT_IMAGE_SIZE,
    FPS,
    INSTRUCTIONS,
    RAW_OBS,
    STATE_DIM,
    MetaWorldEnv,
    camera_names,
    check_image_size,
    check_tasks,
)
from vla0.storage.records import write_record


def _features(cameras: Sequence[str], image_size: int, video: bool) -> dict:
    image = {"dtype": "video" if video else "image", "shape": (image_size, image_size, 3),
             "names": ["height", "width", "channels"]}
    features = {f"observation.images.{c}": dict(image) for c in cameras}
    features["observation.state"] = {"dtype": "float32", "shape": (STATE_DIM,),
                                     "names": ["hand_x", "hand_y", "hand_z", "gripper"]}
    features["observation.environment_state"] = {"dtype": "float32", "shape": (39,), "names": None}
    features["action"] = {"dtype": "float32", "shape": (ACTION_DIM,), "names": ["dx", "dy", "dz", "gripper"]}
    features["seed"] = {"dtype": "int64", "shape": (1,), "names": None}
    return features


def generate_demos(tasks: str | Sequence[str], episodes: int, out_dir: str | Path, *,
                   seed_start: int = DEMO_SEED_START, image_size: int = DEFAULT_IMAGE_SIZE,
                   cameras: Sequence[str] = DEFAULT_CAMERAS, video: bool = False,
                   max_steps: int = DEFAULT_MAX_STEPS, max_tries: int | None = None,
                   repo_id: str = "vla0/metaworld-demos", progress: bool = True, num_envs: int = 1) -> dict:
    """Record ``episodes`` successful expert episodes per task as a LeRobot v3.0 dataset.

    Seeds count up from ``seed_start`` per task; a seed whose episode fails is skipped
    (and listed), at most ``max_tries`` seeds per task (default 2 * episodes + 10).
    Returns the record also written to ``meta/vla0_demos.json``. ``num_envs`` simulator
    processes play seeds ahead (speed only: the same dataset, bit for bit).

    All or nothing: the dataset is written into ``OUT.partial/dataset`` (its record says
    ``complete: false``) and moved to ``out_dir`` when it is finished, so a kill or an
    error never leaves a half-made ``out_dir``. The same call again restarts an unfinished
    dataset from scratch, or returns at once when ``out_dir`` is complete; other settings
    are refused, naming the first that differs."""
    tasks, cameras = check_tasks(tasks), camera_names(cameras)
    check_counts(episodes, num_envs)
    if not cameras:
        raise UserError("at least one camera is needed")
    check_max_steps(max_steps)
    check_image_size(image_size)
    if not DEMO_SEED_START <= seed_start <= EVAL_SEED_START - episodes:  # demos never play an evaluation seed
        raise UserError(
            f"--seed-start must be in {DEMO_SEED_START}..{EVAL_SEED_START - episodes} for {episodes} "
            f"episodes: seeds from {EVAL_SEED_START} up are the evaluation's, got {seed_start}"
        )
    max_tries = max_tries or 2 * episodes + 10
    out = Path(out_dir)
    settings = {
        "tasks": tasks,
        "episodes": episodes,
        "seed_start": seed_start,
        "image_size": image_size,
        "cameras": list(cameras),
        "video": video,
        "max_steps": max_steps,
        "max_tries": max_tries,
        "repo_id": repo_id,
    }
    return build_demos(out, settings, "vla0 demos metaworld",
                       lambda staging: _record_demos(tasks, episodes, staging, settings, progress, num_envs))


def _play(task: str, seed: int, image_size: int, cameras: Sequence[str], max_steps: int) -> tuple:
    """One expert episode: (success, steps, frames); runs in a simulator process too."""
    with MetaWorldEnv(task, seed, image_size=image_size, cameras=cameras) as env:
        return mw.rollout(ExpertPolicy(task), env, max_steps, record=True)


def _episodes(pool: ProcessPoolExecutor | None, ahead_n: int, task: str, seeds: Sequence[int],
              settings: dict) -> Iterator[tuple]:
    """(seed, success, steps, frames) for ``seeds`` in order. With a pool, ``ahead_n`` seeds
    are played at once; seeds played but not consumed are dropped."""
    args = (settings["image_size"], settings["cameras"], settings["max_steps"])
    played = played_in_order(pool, ahead_n, _play, ((task, seed, *args) for seed in seeds))
    try:
        for (_, seed, *_), result in played:
            yield (seed, *result)
    finally:
        played.close()


def _record_demos(tasks: list[str], episodes: int, staging: Path, settings: dict, progress: bool,
                  num_envs: int = 1) -> dict:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from tqdm import tqdm

    unfinished_record(staging, settings)  # an unfinished run: the same settings start over, others are refused
    if staging.exists():
        shutil.rmtree(staging)
    s = settings
    image_size, cameras, max_steps, max_tries = s["image_size"], s["cameras"], s["max_steps"], s["max_tries"]
    dataset = LeRobotDataset.create(
        s["repo_id"],
        fps=FPS,
        features=_features(cameras, image_size, s["video"]),
        root=staging,
        robot_type="sawyer",
        use_videos=s["video"],
        image_writer_threads=WRITER_THREADS,
        video_backend="pyav",
    )
    record = {
        "suite": SUITE,
        "fps": FPS,
        "image_size": image_size,
        "cameras": list(cameras),
        "max_steps": max_steps,
        "eval_seed_start": EVAL_SEED_START,
        "settings": settings,
        "complete": False,
        "tasks": {},
    }
    write_record(staging / DEMOS_META_FILE, record)
    bar = tqdm(total=len(tasks) * episodes, desc="demos", unit="ep", disable=not progress)
    seed_start = s["seed_start"]
    bars = contextlib.ExitStack()
    bars.enter_context(quiet_dataset_bars())  # save_episode's `Map` bar, once per episode, under ours
    pool = simulator_pool(num_envs)
    try:
        for task in tasks:
            entry = record["tasks"][task] = {"instruction": INSTRUCTIONS[task], "seeds": [], "episode_index": [],
                                             "steps": [], "rejected_seeds": []}
            last = seed_start + max_tries
            if seed_start < EVAL_SEED_START:
                last = min(last, EVAL_SEED_START)  # never played: the evaluation's seeds
            played = _episodes(pool, num_envs, task, range(seed_start, last), s)
            try:
                for seed, success, steps, frames in played:
                    if not success:
                        entry["rejected_seeds"].append(seed)
                        bar.set_postfix(rejected=sum(len(v["rejected_seeds"]) for v in record["tasks"].values()))
                        continue
                    for obs, action in frames:
                        frame = {f"observation.images.{c}": obs[IMAGES][c] for c in cameras}
                        frame.update(
                            {
                                "observation.state": obs[STATE],
                                "observation.environment_state": obs[RAW_OBS].astype(np.float32),
                                "action": action.astype(np.float32),
                                "seed": np.array([seed], dtype=np.int64),
                                "task": obs[INSTRUCTION],
                            }
                        )
                        dataset.add_frame(frame)
                    dataset.save_episode()
                    entry["episode_index"].append(dataset.meta.total_episodes - 1)
                    entry["seeds"].append(seed)
                    entry["steps"].append(steps)
                    bar.update(1)
                    if len(entry["seeds"]) == episodes:
                        break
            finally:
                played.close()
            if len(entry["seeds"]) < episodes and last < seed_start + max_tries:
                raise UserError(f"demo seeds reached {EVAL_SEED_START}, the start of the evaluation seeds")
            if len(entry["seeds"]) < episodes:
                raise UserError(f"the expert solved only {len(entry['seeds'])} of {max_tries} seeds of {task} "
                                f"(wanted {episodes}); the unfinished dataset is in {staging}")
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
        bar.close()
        bars.close()
        dataset.finalize()
        write_record(staging / DEMOS_META_FILE, record)
    record["complete"] = True
    write_record(staging / DEMOS_META_FILE, record)
    return record


