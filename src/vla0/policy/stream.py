"""The policy interface: numpy in, numpy out.

  reset()                       start a new episode (clears ensembling / queued actions)
  predict_chunk(obs) -> [H, D]  one model call: the next H actions (``steps=k``: only the first k)
  act(obs) -> [D]               the action to execute now

A model policy also decodes many observations in one call: ``predict_chunks(observations) ->
[ChunkResult]``, one per observation, each its chunk (``.actions``), the text the model wrote
(``.text``), what decoding it cost (``.stats``) and what the codec made of the text (``.decoded``).

``obs`` is the dict described in ``vla0.keys``. Runners only ever call ``reset`` and
``act``, so a policy can equally be a local model, a scripted expert or a remote server.

The episode stream is written once, here: ``ChunkPolicy.act`` (ensembling, queued actions, the
previous chunk that drafts the next). A local ``Policy`` is one stream; ``EpisodeStream`` is one
stream of a shared model whose chunks come batched (``vla0 serve``, vectorised evaluation, the
LeRobot plugin), and ``refill`` makes that batched call for the streams that need a chunk.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vla0.model.stats import DecodeStats
from vla0.recipe.codec import DecodeResult
from vla0.recipe.ensemble import ActionEnsembler, EnsembleConfig


@dataclass(frozen=True, eq=False)  # eq=False: results compare (and hash) by identity, not by their arrays
class ChunkResult:
    """One observation's row of a ``predict_chunks`` call. ``np.asarray(result)`` is ``actions``."""

    actions: np.ndarray  # [H, D], or [steps, D]
    text: str | None = None  # as the model wrote it: drafts the stream's next chunk (speculative decoding)
    stats: DecodeStats | None = None  # what decoding this row cost; None: no model decoded it
    decoded: DecodeResult | None = None  # what the codec made of ``text``: its repairs, the integers

    @property
    def repaired(self) -> bool:
        """The text needed repair before it read as actions (``vla0.recipe.codec``)."""
        return self.decoded is not None and self.decoded.repaired

    @property
    def failed(self) -> bool:
        """The text held no whole action: ``actions`` are the codec's mid-range fallback."""
        return self.decoded is not None and self.decoded.failed

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        if copy:
            return np.array(self.actions, dtype=dtype, copy=True)
        return np.asarray(self.actions, dtype=dtype)


def as_result(row) -> ChunkResult:
    """A row of ``predict_chunks``: a ``ChunkResult``, or the bare ``[H, D]`` chunk a policy of its own
    may return (no text, so it drafts nothing; no statistics)."""
    return row if isinstance(row, ChunkResult) else ChunkResult(np.asarray(row))


class ChunkPolicy:
    """Base class: subclasses implement ``predict_chunk``; ``act`` runs the chunks with
    temporal ensembling, calling the model every ``execute_steps`` steps.

    It also keeps what drafts the next chunk under speculative decoding: the text of this
    episode's last chunk (set by ``took``) and the actions ``act`` returned since. The episode
    streams of ``vla0 serve`` and of vectorised evaluation keep it per stream this way."""

    def __init__(self, ensemble: EnsembleConfig | None = None):
        self.ensembler = ActionEnsembler(ensemble or EnsembleConfig())
        self._queue: list[np.ndarray] = []
        self.previous_text: str | None = None  # this episode's last chunk, as the model wrote it
        self.executed = 0  # actions act() returned since that chunk

    def reset(self) -> None:
        self.ensembler.reset()
        self._queue = []
        self.previous_text, self.executed = None, 0

    def took(self, text: str | None) -> None:
        """A new chunk was predicted from ``text``: it drafts the next one."""
        self.previous_text, self.executed = text, 0

    def previous(self) -> tuple[str | None, int]:
        """(the last chunk's text, the timesteps executed since): ``previous=`` of ``Policy.predict_chunks``.
        Without ``act`` calls in between, the shift is the ensembling's ``execute_steps``."""
        return self.previous_text, self.executed or self.ensembler.config.execute_steps

    def predict_chunk(self, obs: dict, steps: int | None = None) -> np.ndarray:  # [H, D] or [steps, D]
        raise NotImplementedError

    def act_steps(self) -> int | None:
        """Timesteps ``act`` asks of each ``predict_chunk`` call; None: the whole chunk."""
        return None

    @property
    def needs_chunk(self) -> bool:
        """Will the next ``act`` call ``predict_chunk``? (The server fetches that chunk in a batch first.)"""
        return not self._queue

    def act(self, obs: dict) -> np.ndarray:  # [D]
        if not self._queue:
            steps = self.act_steps()
            chunk = self.predict_chunk(obs) if steps is None else self.predict_chunk(obs, steps=steps)
            self._queue = list(self.ensembler.add(chunk))
        self.executed += 1
        return self._queue.pop(0)


class EpisodeStream(ChunkPolicy):
    """One episode stream of a shared model: its ensembler, queued actions and previous chunk.
    Its chunks come from a batched call made elsewhere (``refill``, ``vla0 serve``): ``give(chunk,
    text)`` (or set ``chunk`` and call ``took(text)``) just before an ``act`` that ``needs_chunk``."""

    def __init__(self, ensemble: EnsembleConfig | None = None):
        super().__init__(ensemble)
        self.chunk: np.ndarray | None = None

    def give(self, chunk: np.ndarray, text: str | None) -> None:
        """The chunk the next ``act`` ensembles, and the text it was decoded from (drafts the next one)."""
        self.chunk = chunk
        self.took(text)

    def predict_chunk(self, obs: dict, steps: int | None = None) -> np.ndarray:
        # each chunk is used once: a stream that was given none must not replay its last one
        chunk, self.chunk = self.chunk, None
        if chunk is None:
            raise RuntimeError("this EpisodeStream needs a chunk: give() it one before act() when needs_chunk")
        return chunk


def refill(policy, streams: list[EpisodeStream], observations: list[dict]) -> dict[int, ChunkResult]:
    """Give every stream that ``needs_chunk`` its next chunk, all from one ``policy.predict_chunks`` call
    on the streams' observations; then ``streams[i].act(observations[i])`` is each stream's action.

    The call asks for ``policy.act_steps()`` timesteps (one-step decoding without ensembling, as
    ``Policy.act``) and drafts each row from its own stream's previous chunk (the text of its
    ``ChunkResult``). Returns {index of a refilled stream: its ``ChunkResult``}, in stream order;
    empty when no stream needed a chunk (then no call was made)."""
    need = [i for i, stream in enumerate(streams) if stream.needs_chunk]
    if not need:
        return {}
    rows = policy.predict_chunks(
        [observations[i] for i in need], steps=policy.act_steps(), previous=[streams[i].previous() for i in need]
    )
    results = {i: as_result(row) for i, row in zip(need, rows, strict=True)}
    for i, result in results.items():
        streams[i].give(result.actions, result.text)
    return results


class ZeroPolicy(ChunkPolicy):
    """Always the no-op action (zeros, gripper value configurable): a harness check."""

    def __init__(self, action_dim: int, gripper: float | None = None):
        super().__init__(EnsembleConfig(mode="none"))
        self.action = np.zeros(action_dim)
        if gripper is not None:
            self.action[-1] = gripper

    def predict_chunk(self, obs: dict, steps: int | None = None) -> np.ndarray:
        return self.action[None].copy()
