"""Configuration: one dataclass per concern, validated on construction, with presets.

``PolicyConfig`` is everything a checkpoint needs to act (saved as ``vla0_config.json``
beside the weights and the processor): the base model, the action codec (horizon, bins,
per-dimension min/max), the images, the prompt options, the masked-action augmentation
used in training, and the default ensembling. Training options live in
``vla0.train.config.TrainConfig``.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path

from vla0.errors import UserError, check_choice
from vla0.recipe.codec import ActionCodec
from vla0.recipe.ensemble import EnsembleConfig, check_execute_steps
from vla0.recipe.images import ImageConfig
from vla0.recipe.masking import MaskingConfig
from vla0.storage.records import read_json, write_atomic

DEFAULT_MODEL = "Qwen/Qwen2.5-VL-3B-Instruct"
CONSTRAINTS = ("tokens", "grammar")  # PolicyConfig.constraint: what decoding may write (vla0.model.decode)
# B, the action bins: the paper uses 1000 and ablates 250 and 4000. Far outside that is a slip (B = 1 is a
# 2-level codec, 10^6 writes 7 digits per number for no resolution a robot has): refused.
BINS_RANGE = (10, 100_000)


def check_bins(bins: int, name: str = "action bins B") -> None:
    """Refuse a number of bins outside ``BINS_RANGE``, naming the paper's values (``name``: the flag, where
    a command has its own, e.g. quickstart's ``--bins``)."""
    low, high = BINS_RANGE
    if not low <= bins <= high:
        raise UserError(
            f"{name} must be {low}..{high} (each action dimension is written as an integer 0..B; the "
            f"paper uses B = 1000 and ablates 250 and 4000), got {bins}"
        )


@dataclass
class ActionConfig:
    horizon: int = 8  # H: actions predicted per chunk
    bins: int = 1000  # B: integers are 0..B
    low: list[float] | None = None  # per-dimension min of the training actions
    high: list[float] | None = None  # per-dimension max

    def __post_init__(self):
        if self.horizon < 1:
            raise UserError(f"horizon must be >= 1, got {self.horizon}")
        check_bins(self.bins)
        if (self.low is None) != (self.high is None):
            raise UserError("give both action low and high, or neither")
        if self.low is not None:
            ActionCodec(self.low, self.high, self.bins)  # validates the statistics

    @property
    def action_dim(self) -> int | None:
        return None if self.low is None else len(self.low)

    def codec(self) -> ActionCodec:
        if self.low is None:
            raise UserError("the action statistics (low/high) are not set: they come from the dataset")
        return ActionCodec(self.low, self.high, self.bins)


@dataclass
class PromptConfig:
    use_state: bool = False  # append the proprioceptive state to the instruction (not in the paper)
    state_low: list[float] | None = None  # state statistics, used when use_state
    state_high: list[float] | None = None
    add_vision_id: bool | None = None  # Qwen's "Picture N:" labels; None = when more than one image


@dataclass
class PolicyConfig:
    model: str = DEFAULT_MODEL  # hub id or local folder of the base VLM
    action: ActionConfig = field(default_factory=ActionConfig)
    images: ImageConfig = field(default_factory=ImageConfig)
    prompt: PromptConfig = field(default_factory=PromptConfig)
    masking: MaskingConfig = field(default_factory=MaskingConfig)
    ensemble: EnsembleConfig = field(default_factory=EnsembleConfig)
    # decoding constraint: "tokens" (digits, space, end of turn: the paper's) or "grammar" (only text
    # the codec reads without repair); checkpoints older than the field load as "tokens"
    constraint: str = "tokens"

    def __post_init__(self):
        check_choice("constraint", self.constraint, CONSTRAINTS)
        # a checkpoint whose default ensembling cannot run would fail at every use: refused where it is built
        names = ("ensemble.execute_steps", "action.horizon")
        check_execute_steps(self.ensemble.execute_steps, self.action.horizon, names)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> PolicyConfig:
        return from_dict(cls, d)

    def save(self, folder: str | Path) -> None:
        from vla0.keys import CONFIG_FILE

        write_atomic(Path(folder) / CONFIG_FILE, json.dumps(self.to_dict(), indent=2))

    @classmethod
    def load(cls, folder: str | Path) -> PolicyConfig:
        from vla0.keys import CONFIG_FILE

        path = Path(folder) / CONFIG_FILE
        if not path.is_file():
            raise not_a_checkpoint(folder)
        data = read_json(path)
        try:
            return cls.from_dict(data)
        except UserError as e:
            raise UserError(f"{path}: {e}") from e


# Fields renamed since a checkpoint could have been written: (class, old name) -> new name.
RENAMED_FIELDS = {("EnsembleConfig", "action_horizon"): "execute_steps"}


def from_dict(cls, d: dict, where: str = ""):
    """Build a (nested) dataclass from a dict, rejecting unknown keys and wrong types by name."""
    where = where or cls.__name__
    if not isinstance(d, dict):
        raise UserError(f"{where} must be a mapping, got {type(d).__name__}")
    d = {RENAMED_FIELDS.get((cls.__name__, k), k): v for k, v in d.items()}
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - set(fields))
    if unknown:
        raise UserError(f"unknown {cls.__name__} field(s) {unknown}; known: {sorted(fields)}")
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for name, value in d.items():
        sub = _dataclass_type(fields[name])
        if sub is not None:
            kwargs[name] = from_dict(sub, value, f"{where}.{name}")
            continue
        if not _matches(value, hints[name]):
            raise UserError(f"{where}.{name} must be {_describe(hints[name])}, got {value!r}")
        kwargs[name] = value
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as e:  # a value the dataclass itself rejects (UserError passes through)
        if isinstance(e, UserError):
            raise
        raise UserError(f"{where}: {e}") from e


def _matches(value, hint) -> bool:
    """Does a JSON value fit a field annotation (int, float, bool, str, list[X], X | None)?"""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        return any(_matches(value, h) for h in typing.get_args(hint))
    if hint is type(None):
        return value is None
    if origin is list:
        (item,) = typing.get_args(hint) or (typing.Any,)
        return isinstance(value, list) and all(_matches(v, item) for v in value)
    if hint is typing.Any:
        return True
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    return isinstance(value, hint) if isinstance(hint, type) else True


def _describe(hint) -> str:
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(h) for h in typing.get_args(hint))
    if hint is type(None):
        return "null"
    if origin is list:
        return f"a list of {_describe(typing.get_args(hint)[0])}" if typing.get_args(hint) else "a list"
    return {bool: "true or false", int: "an integer", float: "a number", str: "a string"}.get(hint, str(hint))


def _dataclass_type(f: dataclasses.Field):
    factory = f.default_factory if f.default_factory is not dataclasses.MISSING else None
    if factory is not None and isinstance(factory, type) and dataclasses.is_dataclass(factory):
        return factory
    return None


# -- presets ------------------------------------------------------------------------
def libero_policy() -> PolicyConfig:
    """The paper's LIBERO recipe: Qwen2.5-VL-3B, H 8, B 1000, two tiled 224 crops."""
    return PolicyConfig(
        model=DEFAULT_MODEL,
        action=ActionConfig(horizon=8, bins=1000),
        images=ImageConfig(cameras=["image", "wrist_image"], size=224, crop_scale=0.875, tile=True),
        prompt=PromptConfig(add_vision_id=True),  # the authors label even the single tiled image "Picture 1:"
        masking=MaskingConfig(enabled=True, p_unmasked=0.1, max_fraction=0.4),
        ensemble=EnsembleConfig(mode="v1", execute_steps=1, max_chunks=8),
    )


def debug_policy(model: str = "") -> PolicyConfig:
    """Tiny and fast: a small random model, small images, short horizon."""
    return PolicyConfig(
        model=model,
        action=ActionConfig(horizon=4, bins=100),
        images=ImageConfig(cameras=["image", "wrist_image"], size=56, crop_scale=0.875, tile=True),
        ensemble=EnsembleConfig(mode="v1", execute_steps=1, max_chunks=4),
    )


POLICY_PRESETS = {"libero": libero_policy, "debug": debug_policy}


# Folders users pass where a checkpoint is wanted, and where its checkpoint is inside them.
_HOLDS_A_CHECKPOINT = (
    ("checkpoints/last", "a run folder: its last checkpoint is"),
    ("vla0", "a LeRobot policy folder: its vla0 checkpoint is"),
    ("pretrained_model/vla0", "a LeRobot training checkpoint: its vla0 checkpoint is"),
)


def not_a_checkpoint(folder: str | Path) -> UserError:
    """The error for a folder without a vla0 config, naming the checkpoint inside it if it holds one."""
    from vla0.keys import CONFIG_FILE

    message = f"{folder} is not a vla0 checkpoint: {CONFIG_FILE} is missing"
    for inner, what in _HOLDS_A_CHECKPOINT:
        if (Path(folder) / inner / CONFIG_FILE).is_file():
            return UserError(f"{message}; it is {what} {Path(folder) / inner}")
    return UserError(message)
