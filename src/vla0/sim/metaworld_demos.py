"""Meta-World expert demonstrations as a LeRobot v3.0 dataset, all or nothing.

    record = generate_demos(["reach-v3"], 50, "data/reach")   # what ``vla0 demos metaworld`` runs

Only successful expert episodes are kept; their seeds, the rejected seeds and the settings
go to ``meta/vla0_demos.json`` (read back by ``vla0.sim.metaworld.load_demos_meta``). The
dataset is built in ``OUT.partial/dataset`` and renamed to ``OUT`` when finished, so a kill
never leaves a half-made ``OUT``; the same call again starts an unfinished one over.
``num_envs=N`` plays N seeds at once in spawned simulator processes and keeps their episodes
in seed order: the same dataset as one process, in about 1/N of the time on N cores (the
single process keeps one core busy; PNG encoding and the renderer's threads take little).
"""

from __future__ import annotations

import multiprocessing
import shutil
from collections import deque
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from vla0.errors import UserError
from vla0.keys import IMAGES, INSTRUCTION, STATE
from vla0.sim import metaworld as mw
from vla0.sim.metaworld import (
    DEFAULT_MAX_STEPS,
    DEMO_SEED_START,
    DEMOS_META_FILE,
    EVAL_SEED_START,
    SUITE,
    ExpertPolicy,
    check_max_steps,
    partial_folder,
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
    check_tasks,
)
from vla0.storage.folders import claim, identity_difference
from vla0.storage.lock import FolderLock
from vla0.storage.records import read_record, write_record

WRITER_THREADS = 2  # PNG encoding overlaps rendering: ~1.6x faster demos on 2 cores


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
    if episodes < 1:
        raise UserError(f"--episodes must be >= 1, got {episodes}")
    if not cameras:
        raise UserError("at least one camera is needed")
    if num_envs < 1:
        raise UserError(f"--num-envs must be >= 1, got {num_envs}")
    check_max_steps(max_steps)
    max_tries = max_tries or 2 * episodes + 10
    out = Path(out_dir)
    settings = {"tasks": tasks, "episodes": episodes, "seed_start": seed_start, "image_size": image_size,
                "cameras": list(cameras), "video": video, "max_steps": max_steps, "max_tries": max_tries,
                "repo_id": repo_id}  # fmt: skip
    if _finished_demos(out, settings) is not None:  # before the lock: a finished folder needs none
        return _finished_demos(out, settings)
    work = partial_folder(out)
    with FolderLock(work, "vla0 demos metaworld"):
        record = _finished_demos(out, settings)  # another process may have finished it meanwhile
        if record is None:
            record = _record_demos(tasks, episodes, work / "dataset", settings, progress, num_envs)
            if out.exists():
                out.rmdir()  # empty (checked): the finished dataset takes its place
            (work / "dataset").rename(out)
    shutil.rmtree(work, ignore_errors=True)
    return record


def _finished_demos(out: Path, settings: dict) -> dict | None:
    """The record of a complete dataset made with ``settings`` in ``out``; None if ``out``
    is missing or empty; UserError for anything else there."""
    if not out.exists() or (out.is_dir() and not any(out.iterdir())):
        return None
    fix = "choose a new output folder"

    def refuse(old: dict, changed: list[str]) -> str:
        return f"{out} holds demos recorded with other settings: {identity_difference(old, settings, changed)}; {fix}"

    return claim(out, settings, DEMOS_META_FILE, refuse=refuse, section="settings", fix=fix,
                 missing=f"{out} already exists and is not empty (and is no dataset of this vla0 version); {fix}")


def _play(task: str, seed: int, image_size: int, cameras: Sequence[str], max_steps: int) -> tuple:
    """One expert episode: (success, steps, frames); runs in a simulator process too."""
    with MetaWorldEnv(task, seed, image_size=image_size, cameras=cameras) as env:
        return mw.rollout(ExpertPolicy(task), env, max_steps, record=True)


def _episodes(pool: ProcessPoolExecutor | None, ahead_n: int, task: str, seeds: Sequence[int],
              settings: dict) -> Iterator[tuple]:
    """(seed, success, steps, frames) for ``seeds`` in order. With a pool, ``ahead_n`` seeds
    are played at once; seeds played but not consumed are dropped."""
    args = (settings["image_size"], settings["cameras"], settings["max_steps"])
    if pool is None:
        for seed in seeds:
            yield (seed, *_play(task, seed, *args))
        return
    todo, ahead = iter(seeds), deque()
    try:
        for seed in todo:
            ahead.append((seed, pool.submit(_play, task, seed, *args)))
            if len(ahead) > ahead_n:  # ahead_n playing while this process writes the one before
                seed, future = ahead.popleft()
                yield (seed, *future.result())
        while ahead:
            seed, future = ahead.popleft()
            yield (seed, *future.result())
    finally:
        for _, future in ahead:
            future.cancel()


def _record_demos(tasks: list[str], episodes: int, staging: Path, settings: dict, progress: bool,
                  num_envs: int = 1) -> dict:
    import datasets
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from tqdm import tqdm

    if staging.exists():  # an unfinished run: the same settings start over, others are refused
        found = read_record(staging / DEMOS_META_FILE, fix=f"delete {staging.parent} to start over")
        old = None if found is None else found.get("settings", {})
        difference = old is not None and identity_difference(old, settings)
        if difference:
            raise UserError(f"{staging.parent} holds an unfinished demo dataset recorded with other settings: "
                            f"{difference}; rerun with its settings, or delete "
                            f"{staging.parent} to start over")  # fmt: skip
        if old is None and not (staging / "meta" / "info.json").is_file():
            raise UserError(f"{staging} is not an unfinished vla0 demo dataset; delete it or choose another --out")
        shutil.rmtree(staging)
    s = settings
    image_size, cameras, max_steps, max_tries = s["image_size"], s["cameras"], s["max_steps"], s["max_tries"]
    dataset = LeRobotDataset.create(s["repo_id"], fps=FPS, features=_features(cameras, image_size, s["video"]),
                                    root=staging, robot_type="sawyer", use_videos=s["video"],
                                    image_writer_threads=WRITER_THREADS, video_backend="pyav")  # fmt: skip
    record = {"suite": SUITE, "fps": FPS, "image_size": image_size, "cameras": list(cameras),
              "max_steps": max_steps, "eval_seed_start": EVAL_SEED_START, "settings": settings,
              "complete": False, "tasks": {}}  # fmt: skip
    write_record(staging / DEMOS_META_FILE, record)
    bar = tqdm(total=len(tasks) * episodes, desc="demos", unit="ep", disable=not progress)
    seed_start = s["seed_start"]
    bars_were_on = not datasets.are_progress_bars_disabled()
    datasets.disable_progress_bars()  # save_episode's `Map` bar, once per episode, under ours
    # spawned, not forked: MuJoCo's GL contexts and torch's threads do not survive a fork
    pool = ProcessPoolExecutor(num_envs, mp_context=multiprocessing.get_context("spawn")) if num_envs > 1 else None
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
                        frame.update({"observation.state": obs[STATE],
                                      "observation.environment_state": obs[RAW_OBS].astype(np.float32),
                                      "action": action.astype(np.float32), "seed": np.array([seed], dtype=np.int64),
                                      "task": obs[INSTRUCTION]})  # fmt: skip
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
        if bars_were_on:
            datasets.enable_progress_bars()
        dataset.finalize()
        write_record(staging / DEMOS_META_FILE, record)
    record["complete"] = True
    write_record(staging / DEMOS_META_FILE, record)
    return record


