"""LIBERO expert demonstrations as a LeRobot v3.0 dataset in the layout of LeRobot's LIBERO data.

    record = generate_demos("libero_spatial", [0, 3], 50, "data/spatial")   # what ``vla0 demos libero`` runs

Episodes. Per task, seeds count up from ``seed_start``; seed s is ``env.seed(s); env.reset()``:
LIBERO's reset samples the objects' placements from the task's BDDL regions with numpy's global
generator, which ``env.seed`` seeds, so a seed gives the same placement in the same env and in a
new one (and the same episode, frame for frame): a dataset is reproducible. Then the protocol's
``SETTLE_STEPS`` steps of ``NOOP`` (``vla0.sim.libero``), then ``LiberoExpert``
(``vla0.sim.libero_expert``) plays until ``env.check_success()``, at most the suite's step limit
(``step_limit``). Only successful episodes are kept; a failed seed is listed in
``rejected_seeds``. A seed whose placement is one of the task's 50 evaluation init states (every
object within 1 mm, ``matching_init_state``) is not played: it is listed in ``eval_state_seeds``
with the init state's index, and said so, so no training episode starts where an evaluation
episode does. ``max_tries`` seeds per task (default 2 * episodes + 10), then UserError. Playing one
seed: ``vla0.sim.libero_seeds`` (its names are importable from here too).

Frames: the keys of the ``lerobot/libero`` preset (``vla0.train.dataset.KEY_PRESETS``), so that
``vla0 train --data.keys lerobot/libero`` (and ``--preset libero``) reads the dataset as it is:
``observation.images.image`` (agentview) and ``observation.images.image2`` (wrist), turned upright
as ``vla0 eval libero`` shows them; ``observation.state`` [8] (eef position, eef axis-angle, the
two gripper joints: robosuite's, as ``vla0.sim.libero.observation`` gives it); ``action`` [7]
(the action sent to ``env.step``: OSC_POSE delta, gripper already -1 / +1); ``task`` (the task's
instruction). No other features, so the dataset has lerobot/libero's features. The record of
seeds is ``meta/vla0_demos.json``.

fps: 10, that of LeRobot's LIBERO datasets (lerobot/libero's info.json). LIBERO's control rate is
20 Hz: one frame per ``env.step``, and the fps only sets the timestamps (frame_index / fps);
vla0's training takes the next H frames by index, not by time.

Images. The env is the protocol's (``make_env``: 256x256), which ``vla0 eval libero`` renders
whatever the checkpoint was trained on (it warns when its ``camera_shape`` differs). So at the
default ``--image-size 256`` a training frame is exactly what the evaluation gives the policy,
and the policy's own centre crop and resize (``vla0.recipe.images``) do the same to both. A
smaller size is that frame shrunk with the resize the policy uses (antialiased bilinear,
``torchvision``), not a render at that size (another rasterisation: other anti-aliasing), so
training sees the evaluation's pixels at a lower resolution; prefer 256 for LIBERO policies.

Folder and resume. As Meta-World's (``vla0.sim.demos``): built in ``OUT.partial/dataset``, moved
to ``OUT`` when finished; a finished ``OUT`` is left as it is; other settings are refused in one
line. Unlike Meta-World's (whose episodes take a second and start over), an unfinished dataset
resumes: lerobot 0.6.1's ``LeRobotDataset.resume`` appends to a *finalized* dataset, but a killed
writer leaves parquet files without footers, so every ``CHECKPOINT_EVERY`` episodes (and on an
error or Ctrl-C) the dataset is finalized and checkpointed (``vla0.sim.demos.save_checkpoint``),
and the same command after a kill goes back to the last checkpoint (``restore_checkpoint``) and
goes on with the next seed: the same episodes as a run never killed. ``num_envs`` simulator
processes play seeds ahead; the dataset is the one process's.
"""

from __future__ import annotations

import shutil
import sys
from collections.abc import Sequence
from pathlib import Path

from vla0.errors import UserError
from vla0.sim import libero_expert
from vla0.sim.demos import (
    WRITER_THREADS,
    build_demos,
    check_counts,
    played_in_order,
    quiet_dataset_bars,
    restore_checkpoint,
    save_checkpoint,
    simulator_pool,
    unfinished_record,
)
from vla0.sim.libero import ENV_HORIZON, FPS, NOOP, SETTLE_STEPS, resolve_tasks
from vla0.sim.libero_env import RESOLUTION, LiberoTask, step_limit
from vla0.sim.libero_pro import PRO
from vla0.sim.libero_seeds import (  # noqa: F401  (one seed's names, importable from here too)
    EVAL_STATE,
    FAILED,
    MATCH_TOLERANCE,
    NOISE_DIMS,
    OK,
    ROBOT_JOINTS,
    Player,
    matching_init_state,
    object_columns,
    place,
    play_in_worker,
    play_seed,
    resize,
)
from vla0.sim.metaworld import DEMOS_META_FILE
from vla0.storage.records import write_record

DATASET_FPS = 10  # LeRobot's LIBERO datasets; the control rate is 20 Hz (FPS)
DEFAULT_IMAGE_SIZE = RESOLUTION
MIN_IMAGE_SIZE = 16
DEMO_SEED_START = 0
CHECKPOINT_EVERY = 5  # episodes between checkpoints: at most this many are played again after a kill
REPO_ID = "vla0/libero-demos"
ROBOT_TYPE = "panda"
CHECKPOINTS = "checkpoint"  # OUT.partial/checkpoint
STATE_NAMES = ["x", "y", "z", "axis_angle1", "axis_angle2", "axis_angle3", "gripper", "gripper"]
ACTION_NAMES = ["x", "y", "z", "axis_angle1", "axis_angle2", "axis_angle3", "gripper"]
CAMERAS = {"observation.images.image": "image", "observation.images.image2": "wrist_image"}


def features(image_size: int, video: bool) -> dict:
    image = {
        "dtype": "video" if video else "image",
        "shape": (image_size, image_size, 3),
        "names": ["height", "width", "channel"],
    }
    out = {key: dict(image) for key in CAMERAS}
    out["observation.state"] = {"dtype": "float32", "shape": (8,), "names": {"motors": STATE_NAMES}}
    out["action"] = {"dtype": "float32", "shape": (7,), "names": {"motors": ACTION_NAMES}}
    return out


def generate_demos(suite: str, tasks: str | Sequence | None, episodes: int, out_dir: str | Path, *,
                   seed_start: int = DEMO_SEED_START, image_size: int = DEFAULT_IMAGE_SIZE, video: bool = False,
                   max_steps: int | None = None, max_tries: int | None = None, fast_render: bool = False,
                   repo_id: str = REPO_ID, progress: bool = True, num_envs: int = 1, noise: float = 0.0) -> dict:
    """Record ``episodes`` successful expert episodes of each task of ``suite`` (``tasks``: indices
    or names as ``vla0 eval libero --tasks`` takes them; None: all) as a LeRobot v3.0 dataset in
    ``out_dir``; return the record also written to ``meta/vla0_demos.json``. ``max_steps``: the
    suite's step limit by default. ``fast_render``: no MSAA, shadows, reflections (faster; the
    images differ slightly from the protocol's). The same call after a kill resumes; on a
    finished ``out_dir`` it returns at once; other settings are refused, naming the first.
    ``noise``: the standard deviation of a Gaussian added to the translation of each executed action
    (``NOISE_DIMS``; the recorded action is the expert's own, from the state reached): the demos then
    show how the expert comes back from being pushed off its path (DART, Laskey et al. 2017)."""
    check_counts(episodes, num_envs)
    if not 0 <= noise <= 1:
        raise UserError(f"--noise must be in 0..1 (a fraction of the action's range), got {noise}")
    if not MIN_IMAGE_SIZE <= image_size <= RESOLUTION:
        raise UserError(
            f"--image-size must be in {MIN_IMAGE_SIZE}..{RESOLUTION} (LIBERO renders "
            f"{RESOLUTION}x{RESOLUTION}; smaller frames are resized from it), got {image_size}"
        )
    if max_tries is not None and max_tries < 1:
        raise UserError(f"--max-tries must be >= 1, got {max_tries}")
    max_tries = max_tries or 2 * episodes + 10
    if seed_start < 0 or seed_start + max_tries > 2**32:
        raise UserError(f"--seed-start must be in 0..{2**32 - max_tries} (numpy seeds), got {seed_start}")
    chosen = demo_tasks(suite, tasks)
    suite = chosen[0].suite
    check_expert(chosen)
    limit = step_limit(suite) if max_steps is None else max_steps
    if not 1 <= limit <= ENV_HORIZON - SETTLE_STEPS:
        raise UserError(f"--max-steps must be in 1..{ENV_HORIZON - SETTLE_STEPS}, got {limit}")
    settings = {
        "suite": suite,
        "tasks": [t.index for t in chosen],
        "episodes": episodes,
        "seed_start": seed_start,
        "image_size": image_size,
        "video": video,
        "max_steps": limit,
        "max_tries": max_tries,
        "fast_render": fast_render,
        "repo_id": repo_id,
    }
    if noise:  # absent when off: the folders recorded before it stay the same settings
        settings["noise"] = noise
    return build_demos(Path(out_dir), settings, "vla0 demos libero",
                       lambda staging: _record(chosen, staging, settings, progress, num_envs))


def demo_tasks(suite: str, tasks) -> list[LiberoTask]:
    """The tasks of one suite; bad names and indices are one line (``resolve_tasks``)."""
    if not isinstance(suite, str) or "," in suite or suite.strip() == PRO:
        raise UserError(f"--suite takes one LIBERO suite, got {suite!r}")
    return resolve_tasks(suite.strip(), tasks)


def check_expert(tasks: Sequence[LiberoTask]) -> None:
    """Refuse, in one line, tasks whose BDDL goal the scripted expert has no primitive for."""
    from libero.libero.envs import bddl_utils

    goals = {t: bddl_utils.robosuite_parse_problem(t.bddl_file)["goal_state"] for t in tasks}
    missing = [t for t, goal in goals.items() if not libero_expert.covered(goal)]
    if missing:
        names = ", ".join(f"{t.suite}[{t.index}] {t.name}" for t in missing)
        raise UserError(
            f"the scripted LIBERO expert has no primitive for the goal of {names} "
            f"(it covers {', '.join(libero_expert.PRIMITIVES)} goals)"
        )


# ---------------------------------------------------------------- the dataset


def resume_dataset(repo_id: str, staging: Path):
    """``LeRobotDataset.resume`` of a finalized dataset, datasets' progress bars left as they were
    (lerobot 0.6.1's ``load_episodes`` turns them on on its way out)."""
    import datasets
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    off = datasets.are_progress_bars_disabled()
    dataset = LeRobotDataset.resume(repo_id, root=staging, image_writer_threads=WRITER_THREADS, video_backend="pyav")
    if off:
        datasets.disable_progress_bars()
    return dataset


def _open(staging: Path, where: Path, settings: dict):
    """(dataset, record): the unfinished dataset at its last checkpoint, or a new one."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    s = settings
    found = unfinished_record(staging, settings)
    record, why = restore_checkpoint(staging, where) if found is not None else (None, "")
    if record is not None:
        kept = sum(len(e["seeds"]) for e in record["tasks"].values())
        dataset = resume_dataset(s["repo_id"], staging)
        if dataset.meta.total_episodes == kept:
            print(f"resuming {staging.parent}: {kept} episodes kept (the last checkpoint)", flush=True)
            return dataset, record
        dataset.finalize()
        why = f"its dataset holds {dataset.meta.total_episodes} episodes, its record {kept}"
    if staging.exists():
        print(f"starting {staging.parent} over: {why or 'no checkpoint'}", flush=True)
        shutil.rmtree(staging)
    shutil.rmtree(where, ignore_errors=True)
    dataset = LeRobotDataset.create(
        s["repo_id"],
        fps=DATASET_FPS,
        features=features(s["image_size"], s["video"]),
        root=staging,
        robot_type=ROBOT_TYPE,
        use_videos=s["video"],
        image_writer_threads=WRITER_THREADS,
        video_backend="pyav",
    )
    record = {
        "suite": s["suite"],
        "fps": DATASET_FPS,
        "control_hz": FPS,
        "image_size": s["image_size"],
        "render_size": RESOLUTION,
        "cameras": {
            "observation.images.image": "agentview, upright",
            "observation.images.image2": "robot0_eye_in_hand, upright",
        },
        "max_steps": s["max_steps"],
        "settle_steps": SETTLE_STEPS,
        "settle_action": NOOP,
        "eval_state_tolerance_m": MATCH_TOLERANCE,
        "settings": settings,
        "complete": False,
        "tasks": {},
    }
    write_record(staging / DEMOS_META_FILE, record)
    return dataset, record


def _entry(task: LiberoTask) -> dict:
    return {
        "suite": task.suite,
        "task_index": task.index,
        "bddl": Path(task.bddl_file).name,
        "instruction": task.instruction,
        "seeds": [],
        "episode_index": [],
        "steps": [],
        "rejected_seeds": [],
        "eval_state_seeds": [],
    }


def _next_seed(entry: dict, seed_start: int) -> int:
    tried = entry["seeds"] + entry["rejected_seeds"] + [seed for seed, _ in entry["eval_state_seeds"]]
    return max(tried, default=seed_start - 1) + 1


def _record(tasks: list[LiberoTask], staging: Path, settings: dict, progress: bool, num_envs: int) -> dict:
    from tqdm import tqdm

    s, where = settings, staging.parent / CHECKPOINTS
    dataset, record = _open(staging, where, settings)
    episodes, seed_start = s["episodes"], s["seed_start"]
    saved = checkpointed = sum(len(e["seeds"]) for e in record["tasks"].values())
    bar = tqdm(total=len(tasks) * episodes, initial=saved, desc="demos", unit="ep", disable=not progress)
    pool = simulator_pool(num_envs)
    player = Player() if pool is None else None
    play = play_in_worker if pool is not None else player.play
    saving = False  # between the first add_frame and the record of a saved episode: no checkpoint then
    try:
        with quiet_dataset_bars():
            for task in tasks:
                entry = record["tasks"].setdefault(task.name, _entry(task))
                if len(entry["seeds"]) >= episodes:
                    continue  # finished before the last checkpoint
                seeds = range(_next_seed(entry, seed_start), seed_start + s["max_tries"])
                played = played_in_order(pool, num_envs, play, ((task, seed, s) for seed in seeds))
                try:
                    for (_, seed, _), (outcome, steps, frames, index) in played:
                        if outcome == EVAL_STATE:
                            entry["eval_state_seeds"].append([seed, index])
                            tqdm.write(
                                f"seed {seed} of {task.suite}[{task.index}] places the objects as its "
                                f"evaluation init state {index}: not played",
                                file=sys.stderr,
                            )
                            continue
                        if outcome == FAILED:
                            entry["rejected_seeds"].append(seed)
                            bar.set_postfix(rejected=sum(len(e["rejected_seeds"]) for e in record["tasks"].values()))
                            continue
                        saving = True
                        for agent, wrist, state, action in frames:
                            dataset.add_frame(
                                {
                                    "observation.images.image": agent,
                                    "observation.images.image2": wrist,
                                    "observation.state": state,
                                    "action": action,
                                    "task": task.instruction,
                                }
                            )
                        dataset.save_episode()
                        entry["episode_index"].append(dataset.meta.total_episodes - 1)
                        entry["seeds"].append(seed)
                        entry["steps"].append(steps)
                        saving, saved = False, saved + 1
                        bar.update(1)
                        if saved - checkpointed >= CHECKPOINT_EVERY:
                            dataset.finalize()
                            save_checkpoint(staging, where, record)
                            checkpointed = saved
                            dataset = resume_dataset(s["repo_id"], staging)
                        if len(entry["seeds"]) == episodes:
                            break
                finally:
                    played.close()
                if len(entry["seeds"]) < episodes:
                    raise UserError(
                        f"the expert solved only {len(entry['seeds'])} of {s['max_tries']} seeds of "
                        f"{task.suite}[{task.index}] {task.name} (wanted {episodes}); the unfinished "
                        f"dataset is in {staging}, listed in {DEMOS_META_FILE}"
                    )
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
        if player is not None:
            player.close()
        bar.close()
        dataset.finalize()
        if not saving:  # the dataset and the record agree: the next run resumes from here
            save_checkpoint(staging, where, record)
    record["complete"] = True
    write_record(staging / DEMOS_META_FILE, record)
    return record
