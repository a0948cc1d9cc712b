"""Meta-World v3: seeded episodes, expert demonstrations as a LeRobot dataset, and the runner.

  MetaWorldEnv(task, seed)        one episode's env: upright camera images, state, success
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

Observations follow ``vla0.keys``; ``obs[STATE]`` is proprioception only (hand xyz and
gripper opening, the first 4 numbers of Meta-World's vector), because the full vector
holds object and goal positions that a vision policy must not be given. The full vector is
passed as ``obs[RAW_OBS]`` for the scripted expert. This module knows nothing about models;
the episode loop, log, folder identity, lock, progress and videos are ``vla0.sim.runner``'s.
metaworld and mujoco are imported inside functions, so importing this module is cheap.
"""

from __future__ import annotations

import atexit
import os
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from vla0.ensemble import EnsembleConfig
from vla0.errors import UserError
from vla0.keys import IMAGES, INSTRUCTION, STATE
from vla0.policy_base import ChunkPolicy
from vla0.records import read_record
from vla0.sim.merge import merge_folders
from vla0.sim.results import write_results
from vla0.sim.runner import WorkItem, check_shard, decode_rates, policy_identity, run_episodes

SUITE = "metaworld"
FPS = 80  # Meta-World's control rate
ACTION_DIM = 4  # dx, dy, dz (hand), gripper effort (-1 open .. 1 close)
STATE_DIM = 4  # hand xyz, gripper opening
FULL_STATE_DIM = 39  # Meta-World's whole observation: hand, gripper, objects, goal (privileged)
RAW_OBS = "metaworld_obs"  # extra obs key: Meta-World's full 39-D vector
DEFAULT_CAMERAS = ("corner", "gripperPOV")
DEFAULT_IMAGE_SIZE = 224
DEFAULT_MAX_STEPS = 300  # env limit is 500; the experts need 30-150 steps
DEMO_SEED_START = 0
EVAL_SEED_START = 10_000
DEMOS_META_FILE = "meta/vla0_demos.json"  # inside a demo dataset: task -> seeds, episodes
PARTIAL_SUFFIX = ".partial"  # OUT.partial/dataset: a demo dataset being recorded

INSTRUCTIONS = {
    "assembly-v3": "pick up the nut and place it onto the peg",
    "basketball-v3": "dunk the basketball into the basket",
    "bin-picking-v3": "move the puck from one bin to the other bin",
    "box-close-v3": "pick up the lid and close the box with it",
    "button-press-topdown-v3": "press the button from the top",
    "button-press-topdown-wall-v3": "reach over the wall and press the button from the top",
    "button-press-v3": "press the button",
    "button-press-wall-v3": "reach around the wall and press the button",
    "coffee-button-v3": "push the button on the coffee machine",
    "coffee-pull-v3": "pull the mug away from the coffee machine",
    "coffee-push-v3": "push the mug under the coffee machine",
    "dial-turn-v3": "rotate the dial",
    "disassemble-v3": "pick the nut off the peg",
    "door-close-v3": "close the door",
    "door-lock-v3": "lock the door by turning the lock",
    "door-open-v3": "open the door",
    "door-unlock-v3": "unlock the door by turning the lock",
    "drawer-close-v3": "push the drawer closed",
    "drawer-open-v3": "open the drawer",
    "faucet-close-v3": "turn the faucet clockwise to close it",
    "faucet-open-v3": "turn the faucet counter-clockwise to open it",
    "hammer-v3": "hammer the nail into the wall",
    "hand-insert-v3": "insert the gripper into the hole",
    "handle-press-side-v3": "press the handle down from the side",
    "handle-press-v3": "press the handle down",
    "handle-pull-side-v3": "pull the handle up from the side",
    "handle-pull-v3": "pull the handle up",
    "lever-pull-v3": "pull the lever up",
    "peg-insert-side-v3": "insert the peg into the hole from the side",
    "peg-unplug-side-v3": "unplug the peg from the side",
    "pick-out-of-hole-v3": "pick the peg out of the hole",
    "pick-place-v3": "pick up the puck and place it at the goal",
    "pick-place-wall-v3": "pick up the puck and place it at the goal behind the wall",
    "plate-slide-back-side-v3": "slide the plate sideways out of the cabinet",
    "plate-slide-back-v3": "slide the plate back out of the cabinet",
    "plate-slide-side-v3": "slide the plate sideways into the cabinet",
    "plate-slide-v3": "slide the plate into the cabinet",
    "push-back-v3": "push the puck back to the goal",
    "push-v3": "push the puck to the goal",
    "push-wall-v3": "push the puck around the wall to the goal",
    "reach-v3": "reach the goal position",
    "reach-wall-v3": "reach over the wall to the goal position",
    "shelf-place-v3": "pick up the puck and place it on the shelf",
    "soccer-v3": "kick the ball into the goal",
    "stick-pull-v3": "grab the stick and pull the box with it",
    "stick-push-v3": "grab the stick and push the box with it",
    "sweep-into-v3": "sweep the puck into the hole",
    "sweep-v3": "sweep the puck off the table",
    "window-close-v3": "slide the window closed",
    "window-open-v3": "slide the window open",
}


def check_tasks(tasks: str | Sequence[str]) -> list[str]:
    """Task names from a list or a comma-separated string; UserError for unknown ones."""
    if isinstance(tasks, str):
        tasks = [t.strip() for t in tasks.split(",") if t.strip()]
    unknown = [t for t in tasks if t not in INSTRUCTIONS]
    if unknown:
        raise UserError(f"unknown Meta-World task(s) {', '.join(unknown)}; valid: {', '.join(INSTRUCTIONS)}")
    if not tasks:
        raise UserError("no Meta-World task given")
    return list(tasks)


def camera_names(cameras: str | Sequence[str] | None) -> tuple[str, ...]:
    """Camera names from a list or comma string; accepts dataset keys (observation.images.X)."""
    if cameras is None:
        return ()
    if isinstance(cameras, str):
        cameras = cameras.split(",")
    return tuple(c.strip().removeprefix("observation.images.") for c in cameras if c.strip())


class _Renderer:
    """What ``mujoco.Renderer`` draws (an offscreen RGB image of a named camera), with its GL and
    MuJoCo render contexts made once per process, task and image size instead of once per
    episode: making them takes ~0.6 s (textures, meshes and fonts uploaded) against ~14 ms a
    frame. Every episode of a task is built from the same model file, so the uploaded assets
    are the same; the scene is the episode's own. Freed at exit (an EGL context left to the
    garbage collector errors at interpreter exit)."""

    _contexts: dict = {}  # (task, size) -> (GLContext, MjrContext)

    def __init__(self, model, task: str, size: int):
        import mujoco

        key = (task, size)
        if key not in self._contexts:
            model.vis.quality.offsamples = 0  # no MSAA; read when the render context is made
            model.vis.global_.offwidth = model.vis.global_.offheight = size  # a buffer of the image's size
            gl = mujoco.GLContext(size, size)
            gl.make_current()
            context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150.value)
            mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, context)
            if not self._contexts:
                atexit.register(_Renderer.free_all)
            self._contexts[key] = (gl, context)
        self.gl, self.context = self._contexts[key]
        self.model, self.size = model, size
        self.scene = mujoco.MjvScene(model, maxgeom=10000)
        self.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        self.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self.option = mujoco.MjvOption()
        self.rect = mujoco.MjrRect(0, 0, size, size)
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FIXED

    def render(self, data, camera: str) -> np.ndarray:
        """[size, size, 3] uint8 of the named camera."""
        import mujoco

        self.camera.fixedcamid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        mujoco.mjv_updateScene(self.model, data, self.option, None, self.camera, mujoco.mjtCatBit.mjCAT_ALL.value,
                               self.scene)  # fmt: skip
        self.gl.make_current()
        mujoco.mjr_render(self.rect, self.scene, self.context)
        out = np.empty((self.size, self.size, 3), dtype=np.uint8)
        mujoco.mjr_readPixels(out, None, self.rect, self.context)
        return out[::-1]

    @classmethod
    def free_all(cls) -> None:
        for gl, context in cls._contexts.values():
            try:
                gl.make_current()
                context.free()
                gl.free()
            except Exception:  # the EGL display is gone already (robosuite's exit handler, in a process
                # that also ran LIBERO, terminates it first) and its contexts with it: nothing to free,
                # and nothing for the context's __del__ to report at exit
                if hasattr(gl, "_context"):
                    gl._context = None
        cls._contexts.clear()


class MetaWorldEnv:
    """One episode of one task, built fresh from its seed (see the module docstring).

    Renders through ``_Renderer`` (MSAA, shadows and reflections off: several times faster
    than gym's ``render()``; its GL contexts are kept per process and task). Cameras whose up
    axis points below the horizon (``corner``, ``corner2``..``4`` in Meta-World's model) are
    turned 180 degrees so that every image comes upright.
    """

    def __init__(self, task: str, seed: int, *, image_size: int = DEFAULT_IMAGE_SIZE,
                 cameras: Sequence[str] = DEFAULT_CAMERAS, full_state: bool = False):
        if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
            os.environ.setdefault("MUJOCO_GL", "egl")  # read at mujoco's import; its default (glfw) needs X
        import mujoco
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

        check_tasks([task])
        self.task, self.seed, self.instruction = task, int(seed), INSTRUCTIONS[task]
        self.env = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{task}-goal-observable"](seed=self.seed)
        model = self.env.model
        self.cameras = tuple(cameras)
        known = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
        missing = [c for c in self.cameras if c not in known]
        if missing:
            raise UserError(f"unknown Meta-World camera(s) {', '.join(missing)}; valid: {', '.join(known)}")
        self.renderer = _Renderer(model, task, image_size) if self.cameras else None
        self._raw = None
        self._rotate: dict[str, bool] = {}
        self.state_dim = FULL_STATE_DIM if full_state else STATE_DIM  # obs["state"]: all 39 (goal included) or proprioception
        # Meta-World's own task distance (reach: hand to goal; push: puck to goal), the
        # closest this episode came: how near a failed episode got
        self.min_target_distance: float | None = None

    def reset(self) -> dict:
        raw, _ = self.env.reset()
        # decided once per episode, so a tracking camera never flips mid-episode
        self._rotate = {c: self.env.data.cam(c).xmat.reshape(3, 3)[2, 1] < 0 for c in self.cameras}
        self._raw = raw
        self.min_target_distance = None
        return self._obs()

    def step(self, action, render: bool = True) -> tuple[dict, bool]:
        """Execute one action; return (observation, success). ``render`` False: the observation
        has no images (rendering is most of a step's time; it changes nothing in the simulation)."""
        action = np.clip(np.asarray(action, dtype=np.float64).reshape(-1), -1.0, 1.0)
        if action.shape != (ACTION_DIM,):
            raise ValueError(f"Meta-World actions have {ACTION_DIM} numbers, got shape {action.shape}")
        self._raw, _, _, _, info = self.env.step(action)
        if "obj_to_target" in info:
            d = float(info["obj_to_target"])
            self.min_target_distance = d if self.min_target_distance is None else min(d, self.min_target_distance)
        return self._obs(render), bool(info["success"])

    def render(self) -> dict[str, np.ndarray]:
        images = {}
        for cam in self.cameras:
            image = self.renderer.render(self.env.data, cam)  # [S, S, 3] uint8
            images[cam] = np.ascontiguousarray(image[::-1, ::-1] if self._rotate[cam] else image)
        return images

    def _obs(self, render: bool = True) -> dict:
        return {
            IMAGES: self.render() if render else {},
            INSTRUCTION: self.instruction,
            STATE: self._raw[: self.state_dim].astype(np.float32),
            RAW_OBS: self._raw.copy(),  # float64, as the experts were written for
        }

    def close(self) -> None:
        self.renderer = None  # its contexts stay for the next episode of the task (``_Renderer``)
        self.env.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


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


class ReplayPolicy(ChunkPolicy):
    """Plays a fixed action sequence open-loop, then holds still with the last gripper command."""

    action_dim, horizon, cameras = ACTION_DIM, 1, ()

    def __init__(self, actions: np.ndarray):
        super().__init__(EnsembleConfig(mode="none"))
        self.actions = np.asarray(actions, dtype=np.float64)  # [T, 4]
        self.t = 0

    def reset(self) -> None:
        super().reset()
        self.t = 0

    def predict_chunk(self, obs: dict) -> np.ndarray:
        if self.t < len(self.actions):
            action = self.actions[self.t]
        else:
            action = np.zeros(ACTION_DIM)
            action[-1] = self.actions[-1, -1]
        self.t += 1
        return action[None].copy()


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
        raise UserError(f"{dataset_dir} is an unfinished demo dataset (complete: false in {DEMOS_META_FILE}): "
                        "rerun the `vla0 demos` command that made it")  # fmt: skip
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
    import pyarrow.parquet as pq

    check_tasks([task])
    tasks = load_demos_meta(demos)["tasks"]
    if task not in tasks or not tasks[task]["episode_index"]:
        raise UserError(f"the demo dataset {demos} has no episode of {task}; it has {', '.join(tasks)}")
    episode = tasks[task]["episode_index"][demo]
    files = sorted((Path(demos) / "data").glob("**/*.parquet"))
    table = pq.read_table(files, columns=["episode_index", "frame_index", "action"]).to_pandas()
    rows = table[table.episode_index == episode].sort_values("frame_index")
    return ReplayPolicy(np.stack(rows.action.to_numpy()))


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


def eval_seeds(episodes: int, seed_start: int = EVAL_SEED_START) -> list[int]:
    return list(range(seed_start, seed_start + episodes))


class MetaWorldSim:
    """The ``vla0.sim.runner.Simulator`` of Meta-World: one fresh env per episode (its seed
    fixes the goal and objects), rendered at ``image_size``; videos show the cameras side by side."""

    fps = FPS
    independent_episodes = True  # each episode's env is built from its own seed

    def __init__(self, image_size: int, cameras: Sequence[str], full_state: bool):
        self.image_size, self.cameras, self.full_state = image_size, tuple(cameras), full_state

    def make_env(self, item: WorkItem) -> MetaWorldEnv:
        return MetaWorldEnv(item.task, item.seed, image_size=self.image_size, cameras=self.cameras,
                            full_state=self.full_state)  # fmt: skip

    def play(self, env: MetaWorldEnv, policy, item: WorkItem, on_step, frames):
        success, steps, pairs = rollout(policy, env, item.max_steps, record=frames is not None, on_step=on_step)
        if frames is not None:
            frames += [np.concatenate([obs[IMAGES][c] for c in self.cameras], axis=1) for obs, _ in pairs]
            frames.append(np.concatenate(list(env.render().values()), axis=1))  # the final state
        extra = {"instruction": INSTRUCTIONS[item.task], "max_steps": item.max_steps,
                 "min_target_distance": env.min_target_distance}  # fmt: skip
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
    check_max_steps(max_steps)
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
    identity = {**name, **(meta or {}), "suite": SUITE, "max_steps": max_steps,
                "image_size": image_size if cameras else None, "cameras": list(cameras),
                "state": "full" if full_state else "proprio"}  # fmt: skip
    i, n = check_shard(shard)
    items = [WorkItem(SUITE, task, episode, seed, max_steps, (task, seed))
             for task in tasks for episode, seed in enumerate(seeds)][i::n]  # fmt: skip

    what = "vla0 eval metaworld" + (f" (shard {i}/{n})" if n > 1 else "")
    write = lambda results: write_metaworld_results(out_dir, results, identity)
    return run_episodes(MetaWorldSim(image_size, render_cameras, full_state), policy, items, out_dir, identity,
                        what=what, write=write, video=video, video_dir=video_dir, progress=progress,
                        num_envs=num_envs, video_episodes=video_episodes, policy_per_env=policy_per_env)  # fmt: skip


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
