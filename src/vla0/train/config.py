"""The configuration of a training run: ``TrainConfig`` (the loop's settings, checked on
construction), ``RunConfig`` (policy + data + train), the presets ``libero`` and ``debug``, and
the completion of the policy config from the dataset (cameras, action/state statistics, frame
size) that ``train`` applies before the model loads.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from vla0.config import PolicyConfig, debug_policy, libero_policy
from vla0.errors import UserError, check_finite
from vla0.train.dataset import DataConfig, open_dataset


@dataclass
class TrainConfig:
    out: str = "runs/vla0"  # run folder
    steps: int | None = None  # optimizer steps (or give epochs)
    epochs: float | None = None
    batch_size: int = 8  # per device, per micro-batch
    grad_accum: int = 1  # micro-batches per optimizer step (global batch = batch x accum x devices)
    lr: float = 5e-6
    scale_lr_by_world: bool = False  # lr x number of processes (the authors' LIBERO config)
    weight_decay: float = 0.0
    betas: list[float] = field(default_factory=lambda: [0.9, 0.999])
    schedule: str = "constant"  # constant | cosine
    warmup_steps: int = 0
    max_grad_norm: float = 0.0  # 0 = no clipping (the paper)
    mixed_precision: str = "auto"  # auto (bf16 on GPUs that have it, else fp16; none on CPU) | bf16 | fp16 | no
    gradient_checkpointing: bool = False
    lora_rank: int = 0  # > 0: train LoRA adapters (peft) instead of the full model
    fsdp: bool = False  # shard parameters/gradients/optimizer (full fine-tuning of 3B on small cards)
    save_every: int = 1000
    keep_last: int = 3  # periodic checkpoints kept (0 = all)
    log_every: int = 10
    val_every: int = 0  # 0 = validate only at the end (if there are held-out episodes)
    val_samples: int = 64
    seed: int = 0
    threads: int = 0  # torch CPU threads (0 = leave as is)
    tensorboard: bool = True
    wandb: bool = False
    record_samples: bool = False  # write the frame indices each rank trained on (checks sharding)

    def __post_init__(self):
        check_finite(self, "--train.")  # lr inf, weight_decay nan, epochs inf: refused here, not in torch
        if self.schedule not in ("constant", "cosine"):
            raise UserError(f"schedule must be constant or cosine, got {self.schedule!r}")
        if self.mixed_precision not in ("auto", "bf16", "fp16", "no"):
            raise UserError(f"mixed_precision must be auto, bf16, fp16 or no, got {self.mixed_precision!r}")
        for name in ("batch_size", "grad_accum", "save_every", "log_every"):
            if getattr(self, name) < 1:
                raise UserError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.steps is not None and self.steps < 1:
            raise UserError(f"--train.steps must be >= 1, got {self.steps}")
        if self.epochs is not None and self.epochs <= 0:
            raise UserError(f"--train.epochs must be > 0, got {self.epochs}")
        if self.steps is not None and self.epochs is not None:
            raise UserError("give --steps or --epochs, not both")
        if not self.lr > 0:
            raise UserError(f"--train.lr must be > 0, got {self.lr}")
        for name in ("keep_last", "warmup_steps", "val_every", "threads", "lora_rank", "weight_decay", "max_grad_norm"):
            if getattr(self, name) < 0:
                raise UserError(f"--train.{name.replace('_', '-')} must be >= 0, got {getattr(self, name)}")
        if self.val_samples < 1:
            raise UserError(f"--train.val-samples must be >= 1, got {self.val_samples}")
        if len(self.betas) != 2 or not all(0 <= b < 1 for b in self.betas):
            raise UserError(f"--train.betas must be two numbers in [0, 1), got {self.betas}")


@dataclass
class RunConfig:
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)


def libero_run() -> RunConfig:
    """The paper's LIBERO recipe (authors' LIBERO config: 24 epochs, batch 8 per GPU), with gradient
    checkpointing: a full fine-tune of the 3B at batch 8 needs ~98 GiB per GPU without it, ~70 GiB with it
    (``vla0.train.memory``), so it fits an 80 GB card."""
    policy = libero_policy()
    policy.images.cameras = []  # from the dataset's key preset
    return RunConfig(
        policy=policy,
        data=DataConfig(dataset="lerobot/libero", keys="lerobot/libero"),
        train=TrainConfig(epochs=24, batch_size=8, lr=5e-6, mixed_precision="auto", save_every=2000,
                          gradient_checkpointing=True),
    )


def debug_run() -> RunConfig:
    """A tiny random model (built on the fly) for smoke runs on a CPU."""
    policy = debug_policy(model="")
    policy.images.cameras = []  # all the dataset's cameras
    return RunConfig(
        policy=policy,
        train=TrainConfig(steps=20, batch_size=4, lr=1e-3, save_every=10, log_every=1, val_samples=8),
    )


RUN_PRESETS = {"libero": libero_run, "debug": debug_run}


def policy_from_dataset(cfg: RunConfig) -> PolicyConfig:
    """The policy config a new run of ``cfg`` trains and saves: ``cfg.policy`` completed from
    its dataset as ``train`` completes it (``cfg`` itself is left as it is)."""
    pc = PolicyConfig.from_dict(cfg.policy.to_dict())
    _, info = open_dataset(cfg.data, cameras=pc.images.cameras or None, horizon=pc.action.horizon,
                           with_state=pc.prompt.use_state)  # fmt: skip
    fill_from_dataset(pc, info, resumed=False)
    return pc


def fill_from_dataset(pc: PolicyConfig, info, resumed: bool) -> None:
    """Complete the policy config from the dataset (cameras, action/state statistics, frame size).

    A resumed run keeps its own statistics (its codec): a dataset that no longer matches them
    is refused instead of silently retraining on another codec.
    """
    pc.images.cameras = info.cameras
    low, high = info.action_low.tolist(), info.action_high.tolist()
    if resumed and pc.action.low is not None:
        if len(pc.action.low) != len(low):
            raise UserError(f"the run was trained on {len(pc.action.low)}-D actions but the dataset "
                            f"{info.repo_id} now has {len(low)}-D ones; resume on the run's data")  # fmt: skip
        if [pc.action.low, pc.action.high] != [low, high]:
            raise UserError(f"the action min/max of the dataset {info.repo_id} differ from the run's (the data "
                            "changed since the run started); resume on the run's data or start a new run")  # fmt: skip
    pc.action.low, pc.action.high = low, high
    pc.action.__post_init__()
    if pc.prompt.use_state and not (resumed and pc.prompt.state_low is not None):
        pc.prompt.state_low, pc.prompt.state_high = info.state_low.tolist(), info.state_high.tolist()
    pc.images.camera_shape = frame_shape(info.features.get(info.cameras[0], {}))


def frame_shape(feature: dict) -> list[int] | None:
    """[H, W] of a LeRobot image/video feature (its shape is (H, W, 3), or named otherwise)."""
    shape, names = feature.get("shape"), feature.get("names")
    if not shape or len(shape) != 3:
        return None
    if isinstance(names, list) and "height" in names and "width" in names:
        return [int(shape[names.index("height")]), int(shape[names.index("width")])]
    return [int(shape[0]), int(shape[1])]
