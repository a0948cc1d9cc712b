"""The LIBERO policies that need no training, behind the runner's policy interface.

    ExpertPolicy()                         the scripted expert (``vla0.sim.libero_expert``); it reads the
                                           simulator, which ``vla0.sim.libero.run_episode`` binds to it
    goal_blind_policy(demos, task_name)    replays one training demo of the task open-loop (a baseline)
    load_demos_meta(dataset)               the record of a ``vla0 demos libero`` dataset

Both look at no image: run them with ``vla0.sim.libero.run(..., cameras=False)``, the same episodes
without a renderer.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vla0.errors import UserError
from vla0.keys import STATE
from vla0.policy.stream import ChunkPolicy
from vla0.recipe.ensemble import EnsembleConfig
from vla0.sim.libero_expert import LiberoExpert
from vla0.sim.replay import ReplayPolicy, episode_actions
from vla0.storage.records import read_record

DEMOS_META_FILE = "meta/vla0_demos.json"
ACTION_DIM = 7


class ExpertPolicy(ChunkPolicy):
    """LIBERO's scripted expert as a policy: ``bind_env(env)`` before ``reset()`` at every episode."""

    action_dim, horizon, cameras = ACTION_DIM, 1, ()

    def __init__(self, task_name: str | None = None):  # a task -> policy factory, as the runner calls it
        super().__init__(EnsembleConfig(mode="none"))
        self.env, self.expert = None, None

    def bind_env(self, env) -> None:
        self.env = env

    def reset(self) -> None:
        super().reset()
        if self.env is None:
            raise ValueError("ExpertPolicy reads the simulator: call bind_env(env) before reset()")
        self.expert = LiberoExpert(self.env)

    def predict_chunk(self, obs: dict) -> np.ndarray:  # [1, 7]
        state = obs[STATE]  # eef position [3], axis-angle [3], gripper joints [2]
        return self.expert.step(state[:3], state[6:8])[None]


def load_demos_meta(dataset_dir: str | Path) -> dict:
    """The record of a finished ``vla0 demos libero`` dataset; UserError for anything else."""
    path = Path(dataset_dir) / DEMOS_META_FILE
    if not path.is_file():
        raise UserError(f"{dataset_dir} is not a vla0 LIBERO demo dataset (no {DEMOS_META_FILE})")
    record = read_record(path, fix="the dataset folder is damaged")
    if record.get("complete") is False:
        raise UserError(f"{dataset_dir} is an unfinished demo dataset: rerun the `vla0 demos libero` command that made it")
    if "libero" not in str(record.get("suite", "")):
        raise UserError(f"{dataset_dir} holds demos of {record.get('suite')!r}, not of a LIBERO suite")
    return record


def goal_blind_policy(demos: str | Path, task_name: str, demo: int = 0) -> ReplayPolicy:
    """The actions of training demo number ``demo`` of the task (its BDDL name), replayed blind: the
    evaluation's init states are not the demos' placements, so this shows how much of a task is
    solved without looking."""
    tasks = load_demos_meta(demos)["tasks"]
    if task_name not in tasks or not tasks[task_name]["episode_index"]:
        raise UserError(f"the demo dataset {demos} has no episode of {task_name}; it has {', '.join(tasks)}")
    return ReplayPolicy(episode_actions(demos, tasks[task_name]["episode_index"][demo]))
