"""A fixed action sequence played open-loop: the goal-blind baseline of every simulator.

    ReplayPolicy(actions)   # [T, D]: one action per step, then still with the last gripper command
    episode_actions(dataset, episode_index) -> [T, D]   # one episode's actions from a LeRobot dataset folder
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vla0.policy.stream import ChunkPolicy
from vla0.recipe.ensemble import EnsembleConfig


class ReplayPolicy(ChunkPolicy):
    """Plays a fixed action sequence open-loop, then holds still with the last gripper command
    (the last dimension)."""

    horizon, cameras = 1, ()

    def __init__(self, actions: np.ndarray):
        super().__init__(EnsembleConfig(mode="none"))
        self.actions = np.asarray(actions, dtype=np.float64)  # [T, D]
        if self.actions.ndim != 2 or not len(self.actions):
            raise ValueError(f"a replay needs actions of shape [T, D] with T >= 1, got {self.actions.shape}")
        self.action_dim = self.actions.shape[1]
        self.t = 0

    def reset(self) -> None:
        super().reset()
        self.t = 0

    def predict_chunk(self, obs: dict) -> np.ndarray:
        if self.t < len(self.actions):
            action = self.actions[self.t]
        else:
            action = np.zeros(self.action_dim)
            action[-1] = self.actions[-1, -1]
        self.t += 1
        return action[None].copy()


def episode_actions(dataset: str | Path, episode_index: int) -> np.ndarray:  # [T, D]
    """The ``action`` column of one episode of a local LeRobot v3.0 dataset, in frame order."""
    import pyarrow.parquet as pq

    files = sorted((Path(dataset) / "data").glob("**/*.parquet"))
    table = pq.read_table(files, columns=["episode_index", "frame_index", "action"]).to_pandas()
    rows = table[table.episode_index == episode_index].sort_values("frame_index")
    return np.stack(rows.action.to_numpy())
