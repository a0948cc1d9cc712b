"""Temporal ensembling of predicted action chunks. Pure numpy.

The policy predicts a chunk of H actions every ``execute_steps`` steps. Before each
new chunk is added, every older chunk drops its first ``execute_steps`` steps (a chunk
left empty is discarded) and only the newest ``max_chunks`` are kept. The executed
actions are, per step, the weighted mean of the chunks that cover that step.

Weights, by mode (age 0 = the newest chunk):
  ``none``  only the newest chunk (no ensembling)
  ``v1``    newest 1, every older chunk 0.5            (VLA-0 "version 1", the paper's)
  ``v2``    ``decay ** age``                           (VLA-0 "version 2")
  ``act``   ``exp(-k * i)``, i = 0 for the oldest chunk (ACT's temporal ensembling)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vla0.errors import UserError, check_choice

MODES = ("none", "v1", "v2", "act")


@dataclass
class EnsembleConfig:
    mode: str = "v1"
    execute_steps: int = 1  # steps executed per model call
    max_chunks: int = 8  # E: chunks kept at most
    decay: float = 0.5  # w for "v2"
    act_k: float = 0.01  # k for "act"

    def __post_init__(self):
        check_choice("ensemble mode", self.mode, MODES)
        if self.execute_steps < 1:
            raise ValueError(f"execute_steps must be >= 1, got {self.execute_steps}")
        if self.max_chunks < 1:
            raise ValueError(f"max_chunks must be >= 1, got {self.max_chunks}")
        if not 0 < self.decay <= 1:
            raise ValueError(f"decay must be in (0, 1], got {self.decay}")
        if not 0 <= self.act_k < float("inf"):  # NaN too: weights exp(-k i) of NaN divide by zero mid-episode
            raise ValueError(
                f"act_k must be a finite number >= 0 (ACT's weights exp(-k i) are largest for the "
                f"oldest chunk), got {self.act_k}"
            )


def check_execute_steps(execute_steps: int, horizon: int, names: tuple[str, str] = ("execute_steps", "horizon")) -> None:
    """Refuse executing more actions per model call than a chunk holds (the queue would run dry
    mid-way and repeat the model call); ``names`` are how the caller spells the two settings."""
    if execute_steps > horizon:
        raise UserError(f"{names[0]} {execute_steps} is more than the {horizon} actions a call predicts ({names[1]})")


class ActionEnsembler:
    def __init__(self, config: EnsembleConfig | None = None):
        self.config = config or EnsembleConfig()
        self.chunks: list[np.ndarray] = []  # oldest first, each [h_i, D]

    def reset(self) -> None:
        self.chunks = []

    def _weights(self, n: int) -> np.ndarray:
        age = np.arange(n - 1, -1, -1, dtype=np.float64)  # oldest first
        mode = self.config.mode
        if mode == "none":
            return (age == 0).astype(np.float64)
        if mode == "v1":
            return np.where(age == 0, 1.0, 0.5)
        if mode == "v2":
            return self.config.decay**age
        return np.exp(-self.config.act_k * np.arange(n, dtype=np.float64))

    def _with(self, chunk) -> list[np.ndarray]:
        """The chunks kept once ``chunk`` ``[h, D]`` is added."""
        chunk = np.asarray(chunk, dtype=np.float64)
        if chunk.ndim != 2 or chunk.shape[0] == 0:
            raise ValueError(f"chunk must have shape [H, D] with H >= 1, got {chunk.shape}")
        if self.chunks and chunk.shape[1] != self.chunks[0].shape[1]:
            raise ValueError(f"chunk has {chunk.shape[1]} dims, earlier chunks {self.chunks[0].shape[1]}")
        step = self.config.execute_steps
        kept = [] if self.config.mode == "none" else self.chunks
        kept = [c[step:] for c in kept if len(c) > step]
        return [*kept, chunk][-self.config.max_chunks :]

    def add(self, chunk) -> np.ndarray:
        """Add a new chunk ``[H, D]``; return the next ``execute_steps`` actions to run."""
        self.chunks = self._with(chunk)
        return self.current(min(self.config.execute_steps, len(self.chunks[-1])))

    def preview(self, first) -> np.ndarray:
        """What ``add`` would return for a new chunk that begins with the timesteps ``first``
        ``[k, D]``, as far as they reach (its first ``min(k, execute_steps)`` actions), without adding
        it: step t mixes only the chunks' rows t, so these are ``add``'s actions, to the bit. A
        streaming policy acts on them while the rest of the chunk is decoded."""
        chunks = self._with(first)
        return _mix(chunks, self._weights(len(chunks)), min(self.config.execute_steps, len(chunks[-1])))

    def current(self, steps: int) -> np.ndarray:
        """Weighted mean over chunks for each of the next ``steps`` steps: ``[steps, D]``."""
        return _mix(self.chunks, self._weights(len(self.chunks)), steps)


def _mix(chunks: list[np.ndarray], weights: np.ndarray, steps: int) -> np.ndarray:
    """Per step t < ``steps``, the ``weights``' mean of the chunks' rows t (of those that reach t)."""
    out = []
    for t in range(steps):
        covering = [(w, c[t]) for w, c in zip(weights, chunks) if len(c) > t and w > 0]
        total = sum(w for w, _ in covering)
        out.append(sum(w * a for w, a in covering) / total)
    return np.stack(out)
