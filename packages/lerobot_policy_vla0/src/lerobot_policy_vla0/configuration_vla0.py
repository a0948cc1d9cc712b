"""``VLA0Config``: the LeRobot face of a ``vla0.config.PolicyConfig`` (``--policy.type=vla0``).

The fields are the few a LeRobot user sets on the command line (``--policy.horizon=8``);
their defaults are vla0's own LIBERO preset (``vla0.config.libero_policy``), read from it,
so the recipe has one source. ``to_policy_config`` turns them, plus the action (and state)
statistics of the dataset, into the ``PolicyConfig`` that vla0's encoder and model use;
``from_policy_config`` goes the other way for a checkpoint that already exists.

Normalisation is vla0's: the codec maps each action dimension's min..max to 0..B itself,
so every LeRobot normalisation mode here is IDENTITY.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.optim import AdamWConfig
from lerobot.utils.constants import ACTION, OBS_STATE

from vla0.config import ActionConfig, MaskingConfig, PolicyConfig, PromptConfig, check_bins, libero_policy
from vla0.errors import UserError
from vla0.recipe.ensemble import EnsembleConfig
from vla0.recipe.images import ImageConfig

_RECIPE = libero_policy()  # the defaults below come from vla0's preset, not from a copy of it
OBS_IMAGES_PREFIX = "observation.images."


def _identity_mapping() -> dict[str, NormalizationMode]:
    return {"VISUAL": NormalizationMode.IDENTITY, "STATE": NormalizationMode.IDENTITY,
            "ACTION": NormalizationMode.IDENTITY}  # fmt: skip


def feature_key(camera: str) -> str:
    """A vla0 camera name -> LeRobot's feature key (``image`` -> ``observation.images.image``)."""
    return camera if camera.startswith("observation.") else OBS_IMAGES_PREFIX + camera


@PreTrainedConfig.register_subclass("vla0")
@dataclass
class VLA0Config(PreTrainedConfig):
    # The VLM to start training from (hub id or folder, e.g. one made by `vla0 make-tiny-model`);
    # a trained policy folder brings its own weights in vla0/.
    base_model: str = _RECIPE.model
    horizon: int = _RECIPE.action.horizon  # H: actions per chunk
    bins: int = _RECIPE.action.bins  # B: each action dimension is written as an integer 0..B
    # image features in prompt order; [] = every image feature of the dataset, in its order
    cameras: list[str] = field(default_factory=list)
    image_size: int = _RECIPE.images.size
    crop_scale: float = _RECIPE.images.crop_scale
    tile: bool = _RECIPE.images.tile
    jitter: bool = _RECIPE.images.jitter
    use_state: bool = _RECIPE.prompt.use_state  # observation.state written into the prompt (not in the paper)
    add_vision_id: bool | None = _RECIPE.prompt.add_vision_id
    masking: bool = _RECIPE.masking.enabled  # masked action augmentation in training
    # a constant action dimension gets the range value +- 1 (it then encodes as B/2), as
    # `vla0 train --data.allow-constant-dims true` does; otherwise it is an error
    allow_constant_dims: bool = False
    ensemble_mode: str = _RECIPE.ensemble.mode  # none | v1 | v2 | act
    execute_steps: int = _RECIPE.ensemble.execute_steps  # actions executed per model call
    max_chunks: int = _RECIPE.ensemble.max_chunks
    # The instruction the policy is given instead of the batch's `task` (e.g. LeRobot's Meta-World env
    # sends its own wording, not the one the demos were recorded with); None = the batch's task.
    instruction: str | None = None
    # A `vla0 serve` server to act through instead of a local model (then no weights are loaded).
    server_url: str | None = None
    server_token: str | None = None
    # optimiser (the paper: Adam(W), lr 5e-6, no weight decay, no schedule, no clipping)
    optimizer_lr: float = 5e-6
    optimizer_weight_decay: float = 0.0
    optimizer_grad_clip_norm: float = 0.0  # 0 = none
    normalization_mapping: dict[str, NormalizationMode] = field(default_factory=_identity_mapping)

    def __post_init__(self):
        super().__post_init__()
        if self.horizon < 1:
            raise ValueError(f"policy.horizon must be >= 1, got {self.horizon}")
        if self.execute_steps > self.horizon:
            raise ValueError(f"policy.execute_steps {self.execute_steps} > policy.horizon {self.horizon}")
        try:
            check_bins(self.bins, "policy.bins")
            EnsembleConfig(mode=self.ensemble_mode, execute_steps=self.execute_steps, max_chunks=self.max_chunks)
        except UserError as e:  # LeRobot's config parsing reports a ValueError
            raise ValueError(str(e)) from None
        if self.server_token and not self.server_url:
            raise ValueError("policy.server_token is set but policy.server_url is not")

    # -- LeRobot's contract ------------------------------------------------------------
    @property
    def observation_delta_indices(self) -> None:
        return None  # one frame of history (the paper)

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(self.horizon))  # the target of frame t: actions t .. t+H-1

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self) -> AdamWConfig:
        # grad_clip_norm 0 would make LeRobot clip to zero: "no clipping" is an infinite norm
        clip = self.optimizer_grad_clip_norm if self.optimizer_grad_clip_norm > 0 else float("inf")
        return AdamWConfig(lr=self.optimizer_lr, weight_decay=self.optimizer_weight_decay, grad_clip_norm=clip)

    def get_scheduler_preset(self) -> None:
        return None  # constant learning rate

    def validate_features(self) -> None:
        if self.server_url:
            return
        if not self.image_features:
            raise ValueError("vla0 needs at least one image feature (observation.image or observation.images.*)")
        missing = [c for c in self.cameras if c not in self.image_features]
        if missing:
            raise ValueError(f"policy.cameras {missing} are not image features; they are {list(self.image_features)}")

    # -- vla0's configuration ------------------------------------------------------------
    @property
    def camera_keys(self) -> list[str]:
        return list(self.cameras) or list(self.image_features)

    def to_policy_config(self, action_low, action_high, state_low=None, state_high=None) -> PolicyConfig:
        """This config plus the dataset's statistics -> vla0's ``PolicyConfig`` (validated there)."""
        shapes = {tuple(self.image_features[c].shape[1:]) for c in self.camera_keys if c in self.image_features}
        return PolicyConfig(
            model=self.base_model,
            action=ActionConfig(horizon=self.horizon, bins=self.bins, low=[float(x) for x in action_low],
                                high=[float(x) for x in action_high]),
            images=ImageConfig(cameras=self.camera_keys, size=self.image_size, crop_scale=self.crop_scale,
                               tile=self.tile, jitter=self.jitter,
                               camera_shape=list(shapes.pop()) if len(shapes) == 1 else None),
            prompt=PromptConfig(use_state=self.use_state, add_vision_id=self.add_vision_id,
                                state_low=None if state_low is None else [float(x) for x in state_low],
                                state_high=None if state_high is None else [float(x) for x in state_high]),
            masking=dataclasses.replace(MaskingConfig(), enabled=self.masking),
            ensemble=self.ensemble(),
        )  # fmt: skip

    def ensemble(self) -> EnsembleConfig:
        return EnsembleConfig(mode=self.ensemble_mode, execute_steps=self.execute_steps, max_chunks=self.max_chunks)

    def adopt(self, policy: PolicyConfig) -> None:
        """Take the recipe fields from a checkpoint's config (the checkpoint is what the weights were trained with)."""
        self.base_model = policy.model
        self.horizon, self.bins = policy.action.horizon, policy.action.bins
        self.cameras = [feature_key(c) for c in policy.images.cameras]
        self.image_size, self.crop_scale = policy.images.size, policy.images.crop_scale
        self.tile, self.jitter = policy.images.tile, policy.images.jitter
        self.use_state, self.add_vision_id = policy.prompt.use_state, policy.prompt.add_vision_id
        self.masking = policy.masking.enabled

    @classmethod
    def from_policy_config(cls, policy: PolicyConfig, **overrides) -> VLA0Config:
        """The LeRobot config of an existing vla0 checkpoint: its features, recipe and ensembling."""
        shape = policy.images.camera_shape or [policy.images.size, policy.images.size]
        inputs = {feature_key(c): PolicyFeature(type=FeatureType.VISUAL, shape=(3, *shape)) for c in policy.images.cameras}
        if policy.prompt.use_state:
            inputs[OBS_STATE] = PolicyFeature(type=FeatureType.STATE, shape=(len(policy.prompt.state_low),))
        outputs = {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(policy.action.action_dim,))}
        ens = policy.ensemble
        cfg = cls(input_features=inputs, output_features=outputs, ensemble_mode=ens.mode,
                  execute_steps=ens.execute_steps, max_chunks=ens.max_chunks, **overrides)  # fmt: skip
        cfg.adopt(policy)
        return cfg
