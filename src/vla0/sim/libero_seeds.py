"""One seed of ``vla0 demos libero``: place the task's objects as the seed does, refuse a placement
that is one of the task's evaluation init states, and play the scripted expert from it.

Seed s is ``env.seed(s); env.reset()`` (``place``): LIBERO's reset samples the objects' placements
from the task's BDDL regions with numpy's global generator, which ``env.seed`` seeds, so a seed
gives the same placement in the same env and in a new one (and the same episode, frame for frame).
A placement whose objects are all within ``MATCH_TOLERANCE`` of one of the task's 50 evaluation
init states (``matching_init_state``) is not played (``EVAL_STATE``). Otherwise the protocol's
``SETTLE_STEPS`` steps of ``NOOP``, then ``LiberoExpert`` plays until ``env.check_success()``, at most
``max_steps`` (``OK`` with the frames, or ``FAILED``); with ``noise``, each executed action's
translation is pushed (``NOISE_DIMS``) while the recorded action stays the expert's. ``Player``
keeps the last task's env between seeds; ``play_in_worker`` is a simulator process's own.
The dataset the frames go into: ``vla0.sim.libero_demos``.
"""

from __future__ import annotations

import atexit
from collections.abc import Sequence

import numpy as np

from vla0.keys import IMAGES, STATE
from vla0.sim import libero_expert
from vla0.sim.libero import NOOP, SETTLE_STEPS, env_action, observation
from vla0.sim.libero_env import LiberoTask, fast_render, init_states, make_env, reset_env

MATCH_TOLERANCE = 1e-3  # m (rad for hinges): a placement this close to an init state is that state
ROBOT_JOINTS = ("robot0_", "gripper0_")  # robosuite's prefixes of the arm's and the gripper's joints
NOISE_DIMS = slice(0, 3)  # --noise pushes the executed action's translation; rotation and gripper as the expert's
OK, FAILED, EVAL_STATE = "ok", "failed", "eval_state"


def object_columns(model) -> list[int]:
    """Where the objects' positions are in a flattened MuJoCo state ([time, qpos, qvel]): x, y, z
    of each free joint and the coordinate of each other joint (drawers, doors, knobs), the
    robot's own joints left out."""
    import mujoco

    columns = []
    for j in range(model.njnt):
        if model.joint_id2name(j).startswith(ROBOT_JOINTS):
            continue
        start = 1 + int(model.jnt_qposadr[j])
        columns += [start, start + 1, start + 2] if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE else [start]
    return columns


def matching_init_state(
    state: np.ndarray, states: np.ndarray, columns: Sequence[int], tolerance: float = MATCH_TOLERANCE
) -> int | None:
    """The index of the first of ``states`` (a task's init states) whose ``columns`` are all within
    ``tolerance`` of ``state``'s, or None."""
    if not len(columns) or len(states) == 0:
        return None
    columns = np.asarray(columns)
    close = np.abs(np.asarray(states)[:, columns] - np.asarray(state)[columns]).max(axis=1) <= tolerance
    hits = np.flatnonzero(close)
    return int(hits[0]) if len(hits) else None


def place(env, seed: int, fast: bool = False) -> dict:
    """``env.seed(seed); env.reset()``: the raw observation of the seed's placement."""
    env.seed(seed)
    raw = reset_env(env)  # a Ctrl-C in LIBERO's reset stops the run
    if fast:
        fast_render(env)  # after every reset: a hard reset makes a new render context
    return raw


def resize(img: np.ndarray, size: int) -> np.ndarray:
    """An HxWx3 uint8 frame at size x size, resized as the policy resizes (antialiased bilinear)."""
    if img.shape[:2] == (size, size):
        return img
    import torch
    from torchvision.transforms.v2 import functional as F

    t = F.resize(torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1), [size, size], antialias=True)
    return t.permute(1, 2, 0).contiguous().numpy()


def play_seed(env, task: LiberoTask, seed: int, states: np.ndarray, s: dict) -> tuple:
    """One demo seed: (outcome, steps, frames, init state index); frames are (agentview, wrist,
    state, action) of every step of a successful episode, none otherwise."""
    raw = place(env, seed, s["fast_render"])
    index = matching_init_state(env.get_sim_state(), states, object_columns(env.sim.model))
    if index is not None:
        return EVAL_STATE, 0, [], index
    for _ in range(SETTLE_STEPS):
        raw, _, _, _ = env.step(NOOP)
    expert = libero_expert.LiberoExpert(env)  # looked up here: tests replace it
    expert.reset()
    frames, size = [], s["image_size"]
    noise, rng = s.get("noise", 0.0), np.random.default_rng(seed)  # the seed's own pushes: reproducible
    for step in range(1, s["max_steps"] + 1):
        obs = observation(raw, task.instruction)
        action = env_action(expert.act(raw))
        frames.append(
            (
                resize(obs[IMAGES]["image"], size),
                resize(obs[IMAGES]["wrist_image"], size),
                obs[STATE].astype(np.float32),
                np.asarray(action, dtype=np.float32),
            )
        )
        if noise:
            action = np.array(action, dtype=np.float64)
            action[NOISE_DIMS] = np.clip(action[NOISE_DIMS] + rng.normal(0.0, noise, 3), -1.0, 1.0)
        raw, _, done, _ = env.step(action)
        if done or env.check_success():
            return OK, step, frames, None
    return FAILED, s["max_steps"], [], None


class Player:
    """Plays seeds, keeping the last task's env (built in seconds); its resets keep the loaded model
    (``hard_reset=False``: a seed's placement is the same, the reset seconds faster)."""

    def __init__(self):
        self.task, self.env, self.states = None, None, None

    def play(self, task: LiberoTask, seed: int, s: dict) -> tuple:
        if task != self.task:
            self.close()
            self.env, self.states, self.task = make_env(task, hard_reset=False), init_states(task), task
        return play_seed(self.env, task, seed, self.states, s)

    def close(self) -> None:
        if self.env is not None:
            self.env.close()  # EGL's contexts freed now, not in noisy destructors at exit
        self.task, self.env, self.states = None, None, None


_WORKER: Player | None = None  # a simulator process's own


def play_in_worker(task: LiberoTask, seed: int, s: dict) -> tuple:
    global _WORKER
    if _WORKER is None:
        _WORKER = Player()
        atexit.register(_WORKER.close)
    return _WORKER.play(task, seed, s)
