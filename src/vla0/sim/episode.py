"""One episode: the work item, the simulator contract, and playing one with counters and video.

A simulator module turns its protocol into ``WorkItem``s and a ``Simulator`` (build an
environment, play one episode); ``play_item`` plays one item and measures it (seconds, the
policy's counter deltas) and writes its video when ``VideoRequest`` wants one.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Hashable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from vla0.sim.counters import counters


@dataclass(frozen=True)
class WorkItem:
    suite: str
    task: str  # the name logged
    episode: int  # index within its task
    seed: int
    max_steps: int  # the episode's step limit (the progress bar counts steps)
    env_key: Hashable  # consecutive items with the same key share one environment
    payload: Any = None  # what the simulator needs to play it (a LIBERO task, ...)

    @property
    def key(self) -> tuple[str, str, int]:
        return (self.suite, self.task, self.episode)


class Simulator(Protocol):
    fps: int  # of the videos
    # (optional) True when an episode does not depend on those played before it in its env:
    # then num_envs > 1 may spread one env_key's items over several workers
    independent_episodes: bool

    def make_env(self, item: WorkItem): ...  # has close()

    def play(self, env, policy, item: WorkItem, on_step: Callable[[], None],
             frames: list | None) -> tuple[bool, int, dict]: ...  # (success, steps, extra)

    def video_name(self, item: WorkItem, success: bool) -> str: ...


@dataclass(frozen=True)
class VideoRequest:
    """Where videos go, and which episodes get one (index below ``episodes``; None: every one)."""

    folder: Path
    episodes: int | None = None

    def wants(self, item: WorkItem) -> bool:
        return self.episodes is None or item.episode < self.episodes


def play_item(sim: Simulator, env, policy, item: WorkItem, on_step, videos: VideoRequest | None) -> tuple:
    """One episode -> (success, steps, extra, seconds, the policy's counter deltas, video path or None)."""
    before = counters(policy)
    frames = [] if videos is not None and videos.wants(item) else None
    t0 = time.time()
    success, steps, extra = sim.play(env, policy, item, on_step, frames)
    seconds = round(time.time() - t0, 2)
    counts = {k: v - before[k] for k, v in counters(policy).items()}
    path = None
    if frames:
        path = videos.folder / sim.video_name(item, success)
        write_video(path, frames, sim.fps)
    return success, steps, extra, seconds, counts, path


def write_video(path: Path, frames: list[np.ndarray], fps: int) -> None:
    """H.264 mp4 through PyAV (MPEG-4 where libx264 is missing); odd sides are cropped to even."""
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), mode="w") as container:
        stream = container.add_stream("libx264" if "libx264" in av.codecs_available else "mpeg4", rate=fps)
        height, width = (n // 2 * 2 for n in frames[0].shape[:2])  # yuv420p needs even sides
        stream.height, stream.width, stream.pix_fmt = height, width, "yuv420p"
        for image in frames:
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(image[:height, :width]), format="rgb24")
            container.mux(stream.encode(frame))
        container.mux(stream.encode())
