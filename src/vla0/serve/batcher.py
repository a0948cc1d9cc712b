"""Requests -> model calls for ``vla0 serve``: the model runs in one worker thread fed by a queue;
every request waiting when the model becomes free goes into the next ``Policy.predict_chunks``
call (up to ``max_batch``, one call per number of timesteps asked for), so N robots share one GPU.
At most ``max_pending`` requests wait (a caller past it waits before its request is queued). A
request that fails inside a batch is retried alone, so one bad observation never fails its
neighbours. Each row carries its own stream's previous chunk, which drafts it under ``--decode
speculative`` (greedy ignores it).
"""

from __future__ import annotations

import asyncio
from collections import Counter
from concurrent.futures import ThreadPoolExecutor

from vla0.policy.stream import ChunkResult, as_result


class Batcher:
    """Requests -> model calls: one worker thread, every request waiting when it is free in one call."""

    def __init__(self, policy, max_batch: int, max_pending: int):
        self.policy, self.max_batch, self.max_pending = policy, max_batch, max_pending
        self.queue: asyncio.Queue | None = None
        self.executor = ThreadPoolExecutor(1, thread_name_prefix="vla0-model")
        self.batch_sizes: Counter[int] = Counter()  # model calls by their batch size

    async def predict(
        self, obs: dict, steps: int | None = None, previous: tuple[str | None, int] = (None, 1)
    ) -> ChunkResult:
        """One observation and its stream's previous chunk (text, timesteps since) -> its row of the
        batched ``predict_chunks`` call: the chunk ``[H, D]`` or ``[steps, D]``, its text, its repairs."""
        future = asyncio.get_running_loop().create_future()
        await self.queue.put((obs, steps, previous, future))  # waits while max_pending requests are queued
        return await future

    async def run(self) -> None:
        self.queue = asyncio.Queue(maxsize=self.max_pending)
        loop = asyncio.get_running_loop()
        while True:
            batch = [await self.queue.get()]
            while len(batch) < self.max_batch and not self.queue.empty():
                batch.append(self.queue.get_nowait())
            groups: dict[int | None, list] = {}  # one call per number of timesteps asked for
            for obs, steps, previous, future in batch:
                if not future.done():  # a cancelled request: its client left
                    groups.setdefault(steps, []).append((obs, previous, future))
            for steps, group in groups.items():
                observations, drafts = [o for o, _, _ in group], [p for _, p, _ in group]
                outcomes = await loop.run_in_executor(self.executor, self._predict, observations, steps, drafts)
                for (_, _, future), outcome in zip(group, outcomes):
                    if future.done():
                        continue
                    if isinstance(outcome, BaseException):
                        future.set_exception(outcome)
                    else:
                        future.set_result(outcome)

    def _predict(self, observations: list[dict], steps: int | None, previous: list) -> list:
        """In the worker thread: one call for the batch; if it fails, each alone (so errors stay per request)."""
        try:
            return self._call(observations, steps, previous)
        except Exception as e:
            if len(observations) == 1:
                return [e]
        outcomes = []
        for obs, prev in zip(observations, previous):
            try:
                outcomes.extend(self._call([obs], steps, [prev]))
            except Exception as e:
                outcomes.append(e)
        return outcomes

    def _call(self, observations: list[dict], steps: int | None, previous: list) -> list[ChunkResult]:
        """``previous`` (each row's own previous chunk) drafts speculative decoding; greedy ignores it."""
        asked = {} if steps is None else {"steps": steps}
        rows = self.policy.predict_chunks(observations, previous=previous, **asked)
        self.batch_sizes[len(observations)] += 1
        results = [as_result(row) for row in rows]
        if len(results) != len(observations):
            raise RuntimeError(f"predict_chunks returned {len(results)} rows for {len(observations)} observations")
        return results
