"""Small LeRobot datasets made in the tests (format v3.0, images or video)."""

from pathlib import Path

import numpy as np


def make_dataset(
    root: Path,
    episodes: int = 3,
    length: int = 12,
    cameras=("observation.images.front", "observation.images.wrist"),
    action_key: str = "action",
    state_key: str | None = "observation.state",
    dims: int = 4,
    side: int = 32,
    video: bool = False,
    fps: int = 10,
    lengths: list[int] | None = None,
    action_fn=None,
    seed: int = 0,
):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    rng = np.random.default_rng(seed)
    features = {c: {"dtype": "video" if video else "image", "shape": (side, side, 3),
                    "names": ["height", "width", "channels"]} for c in cameras}  # fmt: skip
    features[action_key] = {"dtype": "float32", "shape": (dims,), "names": None}
    if state_key:
        features[state_key] = {"dtype": "float32", "shape": (3,), "names": None}
    ds = LeRobotDataset.create(repo_id=f"test/{Path(root).name}", fps=fps, features=features, root=root,
                               use_videos=video)  # fmt: skip
    lengths = lengths or [length] * episodes
    for e, n in enumerate(lengths):
        for t in range(n):
            frame = {c: rng.integers(0, 256, (side, side, 3), dtype=np.uint8) for c in cameras}
            a = action_fn(e, t) if action_fn else rng.uniform(-1, 1, dims)
            frame[action_key] = np.asarray(a, dtype=np.float32)
            if state_key:
                frame[state_key] = rng.uniform(-1, 1, 3).astype(np.float32)
            frame["task"] = f"task number {e % 2}"
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()
    return root
