"""One optimizer step of the training loop, and the throughput it logs: ``optimizer_step`` runs
``grad_accum`` micro-batches through the prepared module (backward, clipping, the optimizer and the
lr schedule stepped once) and returns the loss averaged over them and the processes; ``Meter``
counts samples and seconds (waiting for data, computing) between logged steps; ``log_step`` writes
one row of metrics from it.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import torch

from vla0.train.config import TrainConfig
from vla0.train.log import MetricsLogger


@dataclasses.dataclass
class Trainee:
    """The model and what trains it."""

    model: object  # the VLA0Model (its codec, encoder and vlm)
    module: object  # its loss module, prepared by Accelerate
    optimizer: object
    scheduler: object


class Meter:
    """Samples and seconds (waiting for data, computing) since the last logged step."""

    def __init__(self):
        self.reset(time.perf_counter())

    def reset(self, now: float) -> None:
        self.since, self.samples, self.data_s, self.compute_s = now, 0, 0.0, 0.0


def optimizer_step(accelerator, parts: Trainee, tc: TrainConfig, batches, meter: Meter, step: int,
                   record: Path | None) -> float:  # fmt: skip
    """One optimizer step over ``tc.grad_accum`` micro-batches from ``batches`` (``step``: the steps done
    before it); its loss, averaged over the micro-batches and the processes. ``record``: the file this
    rank's frame indices are appended to (None: not recorded)."""
    module, optimizer, scheduler = parts.module, parts.optimizer, parts.scheduler
    losses = []
    for _ in range(tc.grad_accum):
        t0 = time.perf_counter()
        batch, indices = next(batches)
        t1 = time.perf_counter()
        with accelerator.accumulate(module):
            loss = module(**{k: v.to(accelerator.device) for k, v in batch.items()})
            accelerator.backward(loss)
            if tc.max_grad_norm > 0 and accelerator.sync_gradients:
                accelerator.clip_grad_norm_(module.parameters(), tc.max_grad_norm)
            optimizer.step()  # a no-op on all but the last micro-batch
            if accelerator.sync_gradients:
                scheduler.step()  # once per optimizer step, whatever the world size
            optimizer.zero_grad()
        losses.append(loss.detach())
        meter.data_s += t1 - t0
        meter.compute_s += time.perf_counter() - t1
        meter.samples += len(indices) * accelerator.num_processes
        if record is not None:
            with open(record, "a") as f:
                f.write(json.dumps({"step": step, "indices": indices}) + "\n")
    return accelerator.reduce(torch.stack(losses).mean(), reduction="mean").item()


def log_step(logger: MetricsLogger, bar, meter: Meter, step: int, loss: float, lr: float) -> None:
    """One row of metrics.jsonl (and tensorboard/wandb): the loss, the lr and the throughput since the last
    row; the progress bar shows the loss and samples/s."""
    now = time.perf_counter()
    rate = meter.samples / (now - meter.since)
    logger.log(step, {"loss": loss, "lr": lr, "samples_per_s": rate, "data_s": meter.data_s,
                      "compute_s": meter.compute_s})  # fmt: skip
    bar.set_postfix(loss=f"{loss:.4f}", sps=f"{rate:.1f}")
    meter.reset(now)
