"""LeRobot datasets as VLA-0 training samples.

``open_dataset`` checks a dataset before any training starts (keys, cameras, finite and
non-constant actions, episode lengths), splits off the held-out episodes (the last N) and
computes the per-dimension action (and state) min/max over the training episodes alone.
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

from vla0.errors import UserError, check_choice, one_line
from vla0.keys import IMAGES, INSTRUCTION, STATE, camera_key
from vla0.storage.records import read_json, read_record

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
DAMAGED = "the dataset folder is damaged"  # ends the line that a broken file of a local dataset gives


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
    num_workers: int = 0  # DataLoader worker processes

    def __post_init__(self):
        check_choice("--data.keys", self.keys, KEY_CHOICES)
        check_choice("--data.video-backend", self.video_backend, VIDEO_BACKENDS)
        for name in ("num_workers", "val_episodes"):
            if getattr(self, name) < 0:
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


def _resolve_source(name: str) -> tuple[str, Path | None]:
    path = Path(name).expanduser()
    partial = path.with_name(path.name + ".partial")
    if not path.exists() and partial.is_dir():
        raise UserError(f"dataset {name} is not finished: `vla0 demos` was recording it in {partial} and was "
                        "killed or failed; rerun that command")  # fmt: skip
    if path.exists():
        _check_complete(path)
        if not (path / "meta" / "info.json").is_file():
            raise UserError(f"{name} is not a LeRobot dataset folder (meta/info.json is missing)")
        return f"local/{path.resolve().name}", path.resolve()
    if name.startswith((".", "/", "~")) or name.count("/") != 1:
        raise UserError(f"dataset {name!r} not found: no such folder, and not a hub id of the form owner/name")
    return name, None


def _check_complete(root: Path) -> None:
    """A dataset that vla0 is still writing (or that a killed writer left) says so in its record."""
    record = root / "meta" / "vla0_demos.json"
    complete = (read_record(record, fix=DAMAGED) or {}).get("complete", True)
    if complete is False:
        raise UserError(f"dataset {root} is unfinished (complete: false in {record}); rerun the `vla0 demos` "
                        "command that made it")  # fmt: skip


def _read_info(root: Path) -> dict:
    path = root / "meta" / "info.json"
    info = read_json(path, fix=DAMAGED)
    if not isinstance(info, dict):
        raise UserError(f"{path} is not a LeRobot info file (a JSON object is expected)")
    return info


def _check_files(root: Path) -> None:
    """Name the damaged file of a local dataset before lerobot fails on it without saying which."""
    import pyarrow.parquet as pq

    for path in sorted((root / "meta").glob("*.json")):
        read_json(path, fix=DAMAGED)
    data = sorted((root / "data").rglob("*.parquet"))
    if not data:
        raise UserError(f"dataset folder {root} has no data files (data/**/*.parquet)")
    for path in [root / "meta" / "tasks.parquet", *sorted((root / "meta" / "episodes").rglob("*.parquet")), *data]:
        if not path.exists():
            continue  # lerobot names what it misses
        try:
            pq.read_metadata(path)  # the footer only: cheap, and what truncation destroys
        except Exception as e:
            raise UserError(f"{path} is not a readable parquet file ({type(e).__name__}: {one_line(e)}); it is "
                            "damaged or was never finished (an interrupted recording)") from e  # fmt: skip


def _chain(e: BaseException) -> list[BaseException]:
    """``e`` and the exceptions behind it (``__cause__``, else ``__context__``), outermost first."""
    out = [e]
    while (nxt := out[-1].__cause__ or out[-1].__context__) is not None and nxt not in out:
        out.append(nxt)
    return out


def _cause_text(e: BaseException) -> str:
    """``Type: first line`` of ``e``, plus that of its innermost cause where there is one."""
    inner = _chain(e)[-1]
    text = f"{type(e).__name__}: {one_line(e)}"
    return text + (f" (caused by {type(inner).__name__}: {one_line(inner)})" if inner is not e else "")


def _old_format_message(name: str, version: str) -> str:
    return (
        f"dataset {name} is in LeRobot format {version}; vla0 reads v3.0. Convert it with lerobot's converter "
        "(`python -m lerobot.scripts.convert_dataset_v21_to_v30 --repo-id <id>`; v2.0 data needs lerobot's "
        "v2.0->v2.1 step first), or use the same data already in v3.0 (LIBERO: `lerobot/libero` is "
        "physical-intelligence/libero in v3.0)."
    )


def _check_version(info: dict, name: str) -> None:
    version = str(info.get("codebase_version", "?"))
    if not version.startswith("v3"):
        raise UserError(_old_format_message(name, version))


_HUB_MODULES = ("huggingface_hub", "requests", "httpx", "httpcore", "urllib3")


def load_lerobot(repo_id: str, root: Path | None, name: str | None = None, **kwargs):
    """``LeRobotDataset(repo_id, root, **kwargs)``; a failure becomes one line that keeps its cause."""
    import traceback

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    name = name or (str(root) if root else repo_id)
    try:
        return LeRobotDataset(repo_id, root=root, **kwargs)
    except UserError:
        raise
    except Exception as e:  # the hub is unreachable, the id is wrong, files are missing or damaged
        chain = _chain(e)
        # lerobot refuses pre-v3 data from its version check (for v2.0 with a NotImplementedError)
        if any("BackwardCompatibilityError" in (f.line or "") for x in chain for f in traceback.extract_tb(x.__traceback__)):
            raise UserError(_old_format_message(name, "older than v3.0")) from e
        hub = [x for x in chain if type(x).__module__.startswith(_HUB_MODULES)]
        if root is None and hub:  # a hub id and a relative path look alike: a mistyped folder ends up here
            raise UserError(f"dataset {name!r} not found: no such folder (and as a hub id it could not be "
                            f"fetched: {type(hub[0]).__name__}: {one_line(hub[0])})") from e  # fmt: skip
        where = f"folder {root}" if root else f"hub id {repo_id}"
        raise UserError(
            f"cannot open the LeRobot dataset ({where}): {_cause_text(e)} (vla0 --debug shows the traceback)"
        ) from e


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
    repo_id, root = _resolve_source(cfg.dataset)
    if root is not None:
        _check_version(_read_info(root), cfg.dataset)
        _check_files(root)
    preset_name = cfg.keys
    if preset_name == "auto":
        preset_name = next((k for k in KEY_PRESETS if cfg.dataset.rstrip("/").endswith(k)), "lerobot")
    if preset_name != "lerobot" and preset_name not in KEY_PRESETS:
        raise UserError(f"unknown key preset {cfg.keys!r}; known: auto, lerobot, {', '.join(KEY_PRESETS)}")
    preset = KEY_PRESETS.get(preset_name, LEROBOT_DEFAULTS)
    action_key = cfg.action_key or preset["action_key"]
    state_key = preset["state_key"] if cfg.state_key is None else (cfg.state_key or None)

    ds = load_lerobot(repo_id, root, cfg.dataset, video_backend=cfg.video_backend)
    _check_version(ds.meta.info, cfg.dataset)
    features = ds.meta.features
    camera_keys = list(ds.meta.camera_keys)
    cameras = list(cameras or preset.get("cameras") or camera_keys)
    if not cameras:
        raise UserError(f"dataset {cfg.dataset} has no camera features; features: {sorted(features)}")
    cameras = [_camera_feature(c, features, camera_keys) for c in cameras]
    missing = [c for c in cameras if c not in features]
    if missing:
        raise UserError(f"camera(s) {missing} not in dataset {cfg.dataset}; its cameras are {camera_keys}")
    not_images = [c for c in cameras if c not in camera_keys]
    if not_images:
        raise UserError(f"{not_images} are not image or video features; the cameras are {camera_keys}")
    for role, key in (("action", action_key), ("state", state_key if with_state else None)):
        if key is not None and key not in features:
            raise UserError(f"{role} key {key!r} not in dataset {cfg.dataset}; features: {sorted(features)}")
    if state_key is not None and state_key not in features:
        state_key = None

    columns = ds.hf_dataset.with_format("numpy")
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
    train_episodes, val_episodes = usable[:split], usable[split:]

    # The statistics (the codec's min..max) come from the training episodes alone: the held-out
    # episodes are what validation judges the codec on, and the dropped short ones are not trained on.
    train_rows = np.isin(episodes, train_episodes)
    low, high = actions[train_rows].min(axis=0), actions[train_rows].max(axis=0)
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
    state_low = state_high = None
    if with_state:
        if state_key is None:
            raise UserError(f"the state is to go into the prompt but dataset {cfg.dataset} has no state key")
        states = np.asarray(columns[state_key], dtype=np.float64).reshape(len(actions), -1)
        if not np.isfinite(states).all():
            raise UserError(f"{state_key!r} has NaN/inf values")
        state_low, state_high = states[train_rows].min(axis=0), states[train_rows].max(axis=0)
        same = state_high <= state_low
        state_high = np.where(same, state_low + 1.0, state_high)  # a constant state dim encodes to 0

    info = DatasetInfo(
        repo_id=repo_id, root=root, fps=int(ds.meta.fps), cameras=cameras, action_key=action_key,
        state_key=state_key, action_low=low, action_high=high, state_low=state_low, state_high=state_high,
        train_episodes=train_episodes, val_episodes=val_episodes, episode_lengths=lengths, features=features,
    )  # fmt: skip
    return ds, info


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
