"""LeRobot datasets as VLA-0 training samples.

``open_dataset`` checks a dataset before any training starts (keys, cameras, finite and
non-constant actions, episode lengths), splits off the held-out episodes (the last N) and
computes the per-dimension action (and state) min/max over the training episodes alone:
``dataset_keys``, ``check_features``, ``split_episodes``, ``action_range``/``state_range``.
``FrameDataset`` turns frame ``t`` into a sample whose target is actions ``t .. t+H-1``
(``FutureActions``: the last action repeated past an episode's end, as lerobot's
``delta_timestamps`` query does), encoded by the same ``SampleEncoder`` the policy uses at
run time. ``ShardedBatchSampler`` gives each rank its own slice of every global batch,
deterministically from (seed, position), which makes resumed runs replay exactly what an
uninterrupted run would have seen.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from vla0.errors import UserError, check_choice
from vla0.keys import IMAGES, INSTRUCTION, STATE, camera_key
from vla0.train.lerobot_source import DAMAGED, check_version, find_dataset, load_lerobot  # noqa: F401 (DAMAGED: re-export)

# Key names of known datasets: cameras (in prompt order), action, state.
# (`physical-intelligence/libero` is not here: it is format v2.0, which vla0 does not read;
# `lerobot/libero` is the same data in v3.0.)
KEY_PRESETS = {
    "lerobot/libero": {
        "cameras": ["observation.images.image", "observation.images.image2"],
        "action_key": "action",
        "state_key": "observation.state",
    },
}
LEROBOT_DEFAULTS = {"action_key": "action", "state_key": "observation.state"}
KEY_CHOICES = ("auto", "lerobot", *KEY_PRESETS)
VIDEO_BACKENDS = ("pyav", "torchcodec")  # what lerobot's decode_video_frames accepts


@dataclass
class DataConfig:
    dataset: str = ""  # hub id or local folder of a LeRobot dataset (format v3.0)
    keys: str = "auto"  # key preset: auto (by dataset id), lerobot/libero, lerobot (action / observation.state)
    action_key: str | None = None  # default from the preset ("action")
    state_key: str | None = None  # default from the preset ("observation.state"); "" = no state
    val_episodes: int = 0  # the last N episodes are held out for validation
    drop_short_episodes: bool = False  # skip episodes shorter than the horizon instead of failing
    allow_constant_dims: bool = False  # a constant action dimension gets the range value +- 1 instead of an error
    video_backend: str = "pyav"  # video decoder: pyav | torchcodec (needs FFmpeg's shared libraries)
    num_workers: int | None = None  # DataLoader worker processes; None: 4 on a GPU, 0 on the CPU

    def __post_init__(self):
        check_choice("--data.keys", self.keys, KEY_CHOICES)
        check_choice("--data.video-backend", self.video_backend, VIDEO_BACKENDS)
        for name in ("num_workers", "val_episodes"):
            if getattr(self, name) is not None and getattr(self, name) < 0:
                raise UserError(f"--data.{name.replace('_', '-')} must be >= 0, got {getattr(self, name)}")


@dataclass
class DatasetInfo:
    """What ``open_dataset`` learned about a dataset."""

    repo_id: str
    root: Path | None
    fps: int
    cameras: list[str]
    action_key: str
    state_key: str | None
    action_low: np.ndarray
    action_high: np.ndarray
    state_low: np.ndarray | None
    state_high: np.ndarray | None
    train_episodes: list[int]
    val_episodes: list[int]
    episode_lengths: dict[int, int]
    features: dict = field(repr=False, default_factory=dict)


def _camera_feature(name: str, features, camera_keys: list[str]) -> str:
    """A camera as the dataset names it: ``name`` itself, or for a short name (as ``vla0 demos`` /
    ``eval`` take them) the one camera key it is the last dotted part of (corner ->
    observation.images.corner: ``vla0.keys.camera_key``'s rule); else ``name``, refused by the caller."""
    if name in features:
        return name
    found = [key for key in camera_keys if camera_key(key, (name,)) is not None]
    return found[0] if len(found) == 1 else name


def open_dataset(cfg: DataConfig, cameras: list[str] | None, horizon: int, with_state: bool = False):
    """Validate the dataset and return (LeRobotDataset, DatasetInfo). Raises UserError on bad input."""
    if not cfg.dataset:
        raise UserError("no dataset given: pass --dataset (a LeRobot hub id or a local folder)")
    repo_id, root = find_dataset(cfg.dataset)
    preset, action_key, state_key = dataset_keys(cfg)
    ds = load_lerobot(repo_id, root, cfg.dataset, video_backend=cfg.video_backend)
    check_version(ds.meta.info, cfg.dataset)
    cameras, state_key = check_features(ds.meta, cfg.dataset, cameras or preset.get("cameras"), action_key,
                                        state_key, with_state)  # fmt: skip
    columns = ds.hf_dataset.with_format("numpy")
    actions, episodes = _actions(columns, action_key)
    lengths, train_episodes, val_episodes = split_episodes(cfg, episodes, horizon)
    # The statistics (the codec's min..max) come from the training episodes alone: the held-out
    # episodes are what validation judges the codec on, and the dropped short ones are not trained on.
    train_rows = np.isin(episodes, train_episodes)
    low, high = action_range(cfg, actions[train_rows], action_key)
    state_low, state_high = state_range(cfg, columns, state_key, train_rows) if with_state else (None, None)
    info = DatasetInfo(
        repo_id=repo_id, root=root, fps=int(ds.meta.fps), cameras=cameras, action_key=action_key,
        state_key=state_key, action_low=low, action_high=high, state_low=state_low, state_high=state_high,
        train_episodes=train_episodes, val_episodes=val_episodes, episode_lengths=lengths, features=ds.meta.features,
    )  # fmt: skip
    return ds, info


def dataset_keys(cfg: DataConfig) -> tuple[dict, str, str | None]:
    """(key preset, action key, state key or None) of ``cfg``: its preset (auto: by dataset id) under the key flags."""
    preset_name = cfg.keys
    if preset_name == "auto":
        preset_name = next((k for k in KEY_PRESETS if cfg.dataset.rstrip("/").endswith(k)), "lerobot")
    if preset_name != "lerobot" and preset_name not in KEY_PRESETS:
        raise UserError(f"unknown key preset {cfg.keys!r}; known: auto, lerobot, {', '.join(KEY_PRESETS)}")
    preset = KEY_PRESETS.get(preset_name, LEROBOT_DEFAULTS)
    action_key = cfg.action_key or preset["action_key"]
    state_key = preset["state_key"] if cfg.state_key is None else (cfg.state_key or None)
    return preset, action_key, state_key


def check_features(meta, name: str, cameras: list[str] | None, action_key: str, state_key: str | None,
                   with_state: bool) -> tuple[list[str], str | None]:  # fmt: skip
    """(the cameras as the dataset names them, the state key or None), checked in lerobot's ``meta``: the cameras
    (None: all) are image or video features, the action key is there, and the state key if the prompt takes it."""
    features = meta.features
    camera_keys = list(meta.camera_keys)
    cameras = list(cameras or camera_keys)
    if not cameras:
        raise UserError(f"dataset {name} has no camera features; features: {sorted(features)}")
    cameras = [_camera_feature(c, features, camera_keys) for c in cameras]
    missing = [c for c in cameras if c not in features]
    if missing:
        raise UserError(f"camera(s) {missing} not in dataset {name}; its cameras are {camera_keys}")
    not_images = [c for c in cameras if c not in camera_keys]
    if not_images:
        raise UserError(f"{not_images} are not image or video features; the cameras are {camera_keys}")
    for role, key in (("action", action_key), ("state", state_key if with_state else None)):
        if key is not None and key not in features:
            raise UserError(f"{role} key {key!r} not in dataset {name}; features: {sorted(features)}")
    return cameras, state_key if state_key in features else None


def _actions(columns, action_key: str) -> tuple[np.ndarray, np.ndarray]:
    """(actions [N, D] as float64, each frame's episode index [N]), refusing NaN/inf actions."""
    actions = np.asarray(columns[action_key], dtype=np.float64)
    episodes = np.asarray(columns["episode_index"])
    actions = actions.reshape(len(actions), -1)
    bad = ~np.isfinite(actions)
    if bad.any():
        rows = np.flatnonzero(bad.any(axis=1))
        raise UserError(
            f"{action_key!r} has NaN/inf in {rows.size} frame(s) (e.g. frame {int(rows[0])} of episode "
            f"{int(episodes[rows[0]])}, dimension(s) {np.flatnonzero(bad[rows[0]]).tolist()}); clean the data first"
        )
    return actions, episodes


def split_episodes(cfg: DataConfig, episodes: np.ndarray, horizon: int) -> tuple[dict[int, int], list[int], list[int]]:
    """({episode: frames}, training episodes, held-out ones: the last ``cfg.val_episodes``) from each frame's
    episode index; episodes shorter than the horizon are refused (``--data.drop-short-episodes``: left out)."""
    ids, counts = np.unique(episodes, return_counts=True)
    lengths = {int(e): int(n) for e, n in zip(ids, counts)}
    short = [e for e, n in lengths.items() if n < horizon]
    if short and not cfg.drop_short_episodes:
        raise UserError(
            f"{len(short)} episode(s) are shorter than the horizon H={horizon} (e.g. episode {short[0]}: "
            f"{lengths[short[0]]} frames); pass --data.drop-short-episodes true to skip them, or lower the horizon"
        )
    usable = [e for e in lengths if e not in short]
    if cfg.val_episodes >= len(usable):
        raise UserError(f"--data.val-episodes {cfg.val_episodes} leaves no training episode ({len(usable)} usable)")
    split = len(usable) - cfg.val_episodes
    return lengths, usable[:split], usable[split:]


def action_range(cfg: DataConfig, actions: np.ndarray, action_key: str) -> tuple[np.ndarray, np.ndarray]:
    """Per-dimension (min, max) of the training frames' ``actions`` [N, D]: the codec's range. A constant
    dimension is refused, or with ``--data.allow-constant-dims`` gets its value +- 1."""
    low, high = actions.min(axis=0), actions.max(axis=0)
    flat = np.flatnonzero(high <= low)
    if flat.size and not cfg.allow_constant_dims:
        raise UserError(
            f"action dimension(s) {flat.tolist()} of {action_key!r} are constant ({low[flat].tolist()}) over the "
            "training episodes; VLA-0 maps each dimension's min..max to 0..B, so a constant one cannot be encoded: "
            "drop it from the data, or pass --data.allow-constant-dims true to give it the range value +- 1 (it "
            "then encodes as B/2)"
        )
    low[flat] -= 1.0
    high[flat] += 1.0
    return low, high


def state_range(cfg: DataConfig, columns, state_key: str | None, train_rows: np.ndarray) -> tuple[np.ndarray, ...]:
    """Per-dimension (min, max) of the state over ``train_rows``; a constant dimension's max is min + 1."""
    if state_key is None:
        raise UserError(f"the state is to go into the prompt but dataset {cfg.dataset} has no state key")
    states = np.asarray(columns[state_key], dtype=np.float64).reshape(len(train_rows), -1)
    if not np.isfinite(states).all():
        raise UserError(f"{state_key!r} has NaN/inf values")
    state_low, state_high = states[train_rows].min(axis=0), states[train_rows].max(axis=0)
    return state_low, np.where(state_high <= state_low, state_low + 1.0, state_high)


def frames_of(ds, episodes: list[int]) -> np.ndarray:
    """Frame indices (into the whole dataset) of the given episodes, in order."""
    ep = np.asarray(ds.hf_dataset.with_format("numpy")["episode_index"])
    return np.flatnonzero(np.isin(ep, episodes))


class FutureActions(torch.utils.data.Dataset):
    """A LeRobot dataset whose frame ``t`` holds the actions ``t .. t+H-1`` of its episode, the
    last one repeated past the episode's end: what lerobot's ``delta_timestamps`` query gives
    (indices clamped to ``[dataset_from_index, dataset_to_index)``), gathered here from the
    action column held in memory. Lerobot's own query reads the H rows whole, so it also decodes
    every camera image of the H - 1 rows ahead and drops them (5x the PNGs per frame at H = 4:
    29.5 against 6.6 ms per quickstart frame, ``benchmarks/data_loading.py``)."""

    def __init__(self, lerobot_ds, action_key: str, horizon: int):
        self.ds = lerobot_ds
        self.action_key = action_key
        columns = lerobot_ds.hf_dataset.with_format("numpy")
        actions = np.asarray(columns[action_key])
        self.actions = actions.reshape(len(actions), -1)
        index = np.asarray(columns["index"], dtype=np.int64)  # each row's frame index in the whole dataset
        episode = np.asarray(columns["episode_index"])
        meta = lerobot_ds.meta.episodes
        start = dict(zip(meta["episode_index"], meta["dataset_from_index"]))
        end = dict(zip(meta["episode_index"], meta["dataset_to_index"]))
        first = np.array([start[int(e)] for e in episode], dtype=np.int64)[:, None]
        last = np.array([end[int(e)] for e in episode], dtype=np.int64)[:, None] - 1
        wanted = np.clip(index[:, None] + np.arange(horizon)[None, :], first, last)  # [N, H] frame indices
        order = np.argsort(index, kind="stable")
        rows = order[np.clip(np.searchsorted(index, wanted, sorter=order), 0, len(index) - 1)]
        if not np.array_equal(index[rows], wanted):
            raise UserError(f"dataset {lerobot_ds.repo_id}: frames named by its episodes' index ranges are missing "
                            "from its data files; re-save it with lerobot")  # fmt: skip
        self.rows = rows  # [N, H]: the rows holding frame t's actions t .. t+H-1

    def __len__(self) -> int:
        return len(self.ds)

    def __getitem__(self, index: int) -> dict:
        frame = self.ds[index]
        frame[self.action_key] = torch.from_numpy(self.actions[self.rows[index]])
        return frame


def open_frames(info: DatasetInfo, horizon: int, video_backend: str = "pyav") -> FutureActions:
    """The dataset again, now returning H future actions per frame and uint8 images."""
    ds = load_lerobot(info.repo_id, info.root, video_backend=video_backend, return_uint8=True)
    return FutureActions(ds, info.action_key, horizon)


def to_sample(frame: dict, info: DatasetInfo, with_actions: bool = True) -> dict:
    """A lerobot frame -> the observation dict of ``vla0.keys`` (+ actions [H, D])."""
    sample = {
        IMAGES: {c: frame[c] for c in info.cameras},
        INSTRUCTION: str(frame["task"]),
    }
    if info.state_key is not None:
        sample[STATE] = np.asarray(frame[info.state_key], dtype=np.float64).reshape(-1)
    if with_actions:
        sample["actions"] = np.asarray(frame[info.action_key], dtype=np.float64).reshape(
            -1, len(info.action_low)
        )
    return sample


class FrameDataset(torch.utils.data.Dataset):
    """Indexed by ``(epoch, frame)`` pairs so augmentation is a pure function of them."""

    def __init__(self, lerobot_ds, info: DatasetInfo, encoder, train: bool, seed: int):
        self.ds = lerobot_ds
        self.info = info
        self.encoder = encoder
        self.train = train
        self.seed = seed

    def __len__(self) -> int:
        return len(self.ds)

    def __getitem__(self, key) -> dict:
        epoch, index = key
        rng = np.random.default_rng([self.seed, int(epoch), int(index)])
        feat = self.encoder.encode(to_sample(self.ds[int(index)], self.info), train=self.train, rng=rng)
        feat["index"] = int(index)
        return feat


class ShardedBatchSampler(torch.utils.data.Sampler):
    """Yields this rank's micro-batches of ``(epoch, frame)`` keys, forever, from ``start``.

    Every epoch is a fresh permutation of ``frames`` from ``(seed, epoch)``; each global
    batch of ``world * batch_size`` frames is cut into one disjoint slice per rank (the
    epoch's tail that does not fill a global batch is dropped).
    """

    def __init__(self, frames: np.ndarray, batch_size: int, rank: int, world: int, seed: int, start: int = 0):
        self.frames = np.asarray(frames)
        self.batch_size, self.rank, self.world, self.seed = batch_size, rank, world, seed
        self.per_epoch = len(self.frames) // (batch_size * world)
        if self.per_epoch == 0:
            raise UserError(
                f"{len(self.frames)} training frames cannot fill one global batch of {batch_size} x {world} ranks"
            )
        self.start = start

    def batch(self, position: int) -> list[tuple[int, int]]:
        epoch, step = divmod(position, self.per_epoch)
        perm = np.random.default_rng([self.seed, epoch]).permutation(len(self.frames))
        g = self.batch_size * self.world
        mine = perm[step * g + self.rank * self.batch_size : step * g + (self.rank + 1) * self.batch_size]
        return [(epoch, int(self.frames[i])) for i in mine]

    def __iter__(self):
        position = self.start
        while True:
            yield self.batch(position)
            position += 1

    def __len__(self) -> int:  # one epoch; the iterator itself is endless
        return self.per_epoch
