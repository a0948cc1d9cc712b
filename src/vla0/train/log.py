"""The training run's metrics log: ``metrics.jsonl`` in the run folder (one JSON row per logged
step), plus TensorBoard (``tb/``) and wandb when enabled; only the main process writes.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

from vla0.errors import UserError
from vla0.train.config import RunConfig


class MetricsLogger:
    """Writes ``metrics.jsonl`` (main process), and TensorBoard / wandb where enabled."""

    def __init__(self, out: Path, cfg: RunConfig, main: bool):
        self.main = main
        self.path = out / "metrics.jsonl"
        self.tb = self.wandb = None
        if not main:
            return
        if cfg.train.tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(out / "tb"))
        if cfg.train.wandb:
            try:
                import wandb
            except ImportError as e:
                raise UserError("--train.wandb needs the wandb package: pip install wandb") from e
            self.wandb = wandb.init(project="vla0", config=dataclasses.asdict(cfg), dir=str(out))

    def log(self, step: int, values: dict) -> None:
        if not self.main:
            return
        with open(self.path, "a") as f:
            f.write(json.dumps({"step": step, "time": time.time(), **values}) + "\n")
        for k, v in values.items():
            if self.tb is not None:
                self.tb.add_scalar(k, v, step)
        if self.wandb is not None:
            self.wandb.log(values, step=step)

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()
        if self.wandb is not None:
            self.wandb.finish()
