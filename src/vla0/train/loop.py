"""Training: one loop for one CPU, one GPU, or N GPUs on N nodes, through Accelerate.

Launch with ``vla0 train ...`` (one process) or ``accelerate launch -m vla0.cli train ...`` /
``torchrun --nproc-per-node N -m vla0.cli train ...``. The run folder holds:

  run_config.json          the resolved configuration, and the process count (a resume needs the same)
  metrics.jsonl, tb/       losses, learning rate, samples/s, validation
  checkpoints/step_NNNNNN  policy checkpoints (weights + processor + vla0_config.json)
                           with training_state/ (optimizer, scheduler, RNG, data position;
                           LoRA: the adapters). The weights are stored once, at the root.
  checkpoints/last         link to the newest complete checkpoint
  .vla0.lock               held by the running training (one writer per run folder)

Checkpoints are written to a temporary folder and renamed into place, so a crash (or a full
disk) never leaves a broken ``last``. ``--resume`` continues from ``last`` exactly, with the
run's own configuration: on the CPU a run killed and resumed logs the same losses as one that
was never interrupted.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from datetime import timedelta
from pathlib import Path

import numpy as np
import torch

from vla0.errors import UserError
from vla0.model.devices import auto_precision, precision_dtype
from vla0.storage.lock import FolderLock
from vla0.train.config import RunConfig, TrainConfig, fill_from_dataset
from vla0.train.dataset import FrameDataset, ShardedBatchSampler, frames_of, open_dataset, open_frames, to_sample
from vla0.train.fsdp import fsdp_plugin, prepare_for_training
from vla0.train.log import MetricsLogger
from vla0.train.lora import add_lora
from vla0.train.run_folder import (  # noqa: F401  (last_checkpoint, checkpoint_dir: re-exported)
    ADAPTERS,
    PROCESSES,
    RUN_CONFIG,
    STATE_DIR,
    TRAINER_STATE,
    check_run_folder,
    check_shared_folder,
    checkpoint_dir,
    keep_weights_out_of_state,
    last_checkpoint,
    load_adapters,
    load_training_state,
    resume_point,
    save_checkpoint,
    truncate_metrics,
)


# -- the loop ------------------------------------------------------------------------
class _Collate:
    def __init__(self, encoder):
        self.encoder = encoder

    def __call__(self, feats):
        return self.encoder.collate(feats, "right"), [f["index"] for f in feats]


def _resolve_model(cfg: RunConfig, out: Path, accelerator) -> str:
    if cfg.policy.model:
        return cfg.policy.model
    tiny = out / "base-model"
    if accelerator.is_main_process and not (tiny / "config.json").is_file():
        from vla0.testing.tiny import make_tiny_model

        make_tiny_model(tiny)
    accelerator.wait_for_everyone()
    cfg.policy.model = str(tiny)
    return str(tiny)


def _lr_lambda(cfg: TrainConfig, total: int):
    def f(step: int) -> float:
        if cfg.warmup_steps and step < cfg.warmup_steps:
            return (step + 1) / cfg.warmup_steps
        if cfg.schedule == "cosine":
            progress = (step - cfg.warmup_steps) / max(1, total - cfg.warmup_steps)
            return 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))
        return 1.0

    return f


# How long a rank waits in a collective before the run is declared hung (torch's NCCL default is
# 10 minutes). It must cover what the main process does alone while the others wait: writing a
# checkpoint (a 3B full fine-tune: ~12 GB of weights plus ~24 GB of Adam state) or validating.
PROCESS_GROUP_TIMEOUT = timedelta(hours=2)


def _make_accelerator(cfg: TrainConfig):
    from accelerate import Accelerator
    from accelerate.utils import InitProcessGroupKwargs, set_seed

    mp = auto_precision() if cfg.mixed_precision == "auto" else cfg.mixed_precision
    kwargs = {}
    if cfg.fsdp and not torch.cuda.is_available():
        # Accelerate keeps a CPU run at plain DDP (it drops the FSDP plugin): say so instead of
        # training unsharded.
        raise UserError("--train.fsdp true needs GPUs (FSDP does not run on the CPU); leave it off here")
    if cfg.fsdp:
        kwargs["fsdp_plugin"] = fsdp_plugin(mp)
    cpu = not torch.cuda.is_available()  # torchrun on CPUs: accelerate only goes distributed (gloo) with cpu=True
    acc = Accelerator(gradient_accumulation_steps=cfg.grad_accum, mixed_precision=mp, cpu=cpu,
                      kwargs_handlers=[InitProcessGroupKwargs(timeout=PROCESS_GROUP_TIMEOUT)], **kwargs)  # fmt: skip
    if cfg.fsdp and cfg.lora_rank and acc.num_processes == 1:
        # One process does not shard (torch falls back to NO_SHARD), and that path fails inside torch
        # on LoRA's frozen, tied embeddings after the model has loaded: say so before.
        raise UserError("--train.fsdp true with LoRA needs two or more processes; on one GPU leave --train.fsdp off")
    set_seed(cfg.seed)
    return acc


def validate(model, val_ds, info, frames: np.ndarray, n: int, batch_size: int) -> dict:
    """Held-out action L1 (in action units and in bins) and the share of repaired outputs."""
    pick = frames[np.linspace(0, len(frames) - 1, num=min(n, len(frames))).astype(int)]
    span = model.codec.span
    errs, repaired, failed = [], 0, 0
    for i in range(0, len(pick), batch_size):
        samples = [to_sample(val_ds[int(j)], info) for j in pick[i : i + batch_size]]
        results, _ = model.predict([{**s, "actions": None} for s in samples])
        for r, s in zip(results, samples):
            errs.append(np.abs(r.actions - s["actions"]))
            repaired += r.repaired
            failed += r.failed
    err = np.stack(errs)  # [N, H, D]
    return {
        "val/l1": float(err.mean()),
        "val/l1_bins": float((err / span * model.codec.bins).mean()),
        "val/repair_rate": repaired / len(pick),
        "val/failure_rate": failed / len(pick),
        "val/samples": len(pick),
    }


def train(cfg: RunConfig, resume: bool = False) -> Path:
    """Run (or, with ``resume``, continue) training; return the final checkpoint folder.

    The main process holds ``FolderLock(out)`` for the whole run: a second writer into the
    same run folder is refused with the holder's pid and command line. With several processes,
    every rank must see rank 0's run folder (checked first); the process group is destroyed at
    the end, whether the run finished or failed.
    """
    tc = cfg.train
    if tc.threads:
        torch.set_num_threads(tc.threads)
    out = Path(tc.out)
    accelerator = _make_accelerator(tc)
    lock = None
    try:
        # before the lock, which makes the folder: a file there or a mistyped --out to resume is one line, and
        # no new folder; the checks of what the run holds come after it (a busy folder names its holder)
        check_run_folder(out, resume)
        lock = FolderLock(out, "vla0 train").acquire() if accelerator.is_main_process else None
        check_shared_folder(accelerator, out)
        return _train(cfg, resume, accelerator, out)
    finally:
        if lock is not None:
            lock.release()
        accelerator.end_training()  # destroys the process group (NCCL warns at exit otherwise)


def _train(cfg: RunConfig, resume: bool, accelerator, out: Path) -> Path:
    from vla0.model.vlm import VLA0Model

    tc = cfg.train
    main = accelerator.is_main_process
    resume_from = resume_point(out, resume, accelerator.num_processes)
    if resume and resume_from is None and main:
        print(f"{out} has no checkpoint yet (the run stopped before its first); starting it from step 0")

    # Everything the user could have got wrong is checked before the model is loaded.
    pc = cfg.policy
    ds, info = open_dataset(cfg.data, cameras=pc.images.cameras or None, horizon=pc.action.horizon,
                                 with_state=pc.prompt.use_state)  # fmt: skip
    fill_from_dataset(pc, info, resumed=resume_from is not None)
    frames = frames_of(ds, info.train_episodes)
    val_frames = frames_of(ds, info.val_episodes) if info.val_episodes else np.empty(0, int)
    del ds
    world, rank = accelerator.num_processes, accelerator.process_index
    steps_per_epoch = len(frames) // (tc.batch_size * world * tc.grad_accum)
    if steps_per_epoch == 0:
        raise UserError(f"{len(frames)} frames cannot fill one step of {tc.batch_size}x{tc.grad_accum}x{world}")
    total = tc.steps if tc.steps is not None else max(1, round((tc.epochs or 1) * steps_per_epoch))
    model_path = _resolve_model(cfg, out, accelerator)

    out.mkdir(parents=True, exist_ok=True)
    if main:
        (out / RUN_CONFIG).write_text(json.dumps({**dataclasses.asdict(cfg), PROCESSES: world}, indent=2))

    # A full fine-tune resumes from the policy weights at the checkpoint's root (stored once);
    # LoRA keeps the base model frozen and resumes its adapters from training_state.
    full_weights = resume_from if resume_from is not None and not tc.lora_rank else None
    # Straight onto this rank's device, in float32 (the master weights mixed precision keeps): no
    # full copy per rank in host RAM on the way.
    model = VLA0Model.from_pretrained(str(full_weights or model_path), pc, dtype=torch.float32,
                                      device=accelerator.device)  # fmt: skip
    if tc.gradient_checkpointing:
        # newer transformers call it activation_checkpointing_enable (the old name warns)
        enable = getattr(model.vlm, "activation_checkpointing_enable", None)
        if enable is not None:
            enable(activation_checkpointing_kwargs={"use_reentrant": False})
        else:
            model.vlm.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
    if tc.lora_rank:
        model.vlm = add_lora(model.vlm, tc.lora_rank)
        model.loss_module.vlm = model.vlm
        if resume_from is not None:
            load_adapters(model.loss_module, resume_from / STATE_DIR / ADAPTERS)

    lr = tc.lr * (world if tc.scale_lr_by_world else 1)
    # The optimizer is built on the prepared module's parameters (FSDP shards them in prepare).
    module, optimizer = prepare_for_training(accelerator, model.loss_module, lambda params: torch.optim.AdamW(
        params, lr=lr, betas=tuple(tc.betas), weight_decay=tc.weight_decay))  # fmt: skip
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, _lr_lambda(tc, total))
    # The scheduler stays out of accelerator.prepare: Accelerate would step it once per process at
    # every optimizer step (it assumes a prepared loader whose length shrank by the world size).
    accelerator.register_for_checkpointing(scheduler)
    keep_weights_out_of_state(accelerator)  # the checkpoint's root holds them

    step = 0
    if resume_from is not None:
        load_training_state(accelerator, resume_from / STATE_DIR)  # FSDP: not the weights again
        step = json.loads((resume_from / STATE_DIR / TRAINER_STATE).read_text())["step"]
        if main:
            print(f"resumed from {resume_from} at step {step}")
    if main:
        truncate_metrics(out / "metrics.jsonl", step)  # the killed run's steps past the checkpoint go
    if tc.record_samples:  # rows are written before the step completes: those of step `step` are redone
        truncate_metrics(out / f"samples_rank{rank}.jsonl", step - 1)
    if step >= total:
        if main:
            print(f"already trained for {step} of {total} steps")
        return resume_from

    train_ds = FrameDataset(open_frames(info, pc.action.horizon, cfg.data.video_backend), info, model.encoder,
                            train=True, seed=tc.seed)  # fmt: skip
    sampler = ShardedBatchSampler(frames, tc.batch_size, rank, world, tc.seed, start=step * tc.grad_accum)
    loader = torch.utils.data.DataLoader(train_ds, batch_sampler=sampler, collate_fn=_Collate(model.encoder),
                                         num_workers=cfg.data.num_workers)  # fmt: skip
    logger = MetricsLogger(out, cfg, main)
    from tqdm.auto import tqdm

    bar = tqdm(total=total, initial=step, disable=not main, desc="train", dynamic_ncols=True)
    try:
        module.train()
        it = iter(loader)
        t_last, samples_since = time.perf_counter(), 0
        data_time = compute_time = 0.0
        while step < total:
            losses = []
            for _ in range(tc.grad_accum):
                t0 = time.perf_counter()
                batch, indices = next(it)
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
                data_time += t1 - t0
                compute_time += time.perf_counter() - t1
                samples_since += len(indices) * world
                if tc.record_samples:
                    with open(out / f"samples_rank{rank}.jsonl", "a") as f:
                        f.write(json.dumps({"step": step, "indices": indices}) + "\n")
            step += 1
            step_loss = accelerator.reduce(torch.stack(losses).mean(), reduction="mean").item()
            if not math.isfinite(step_loss):  # every rank sees the reduced loss: all stop, before it is logged or saved
                raise UserError(non_finite_loss(step_loss, step, out))
            bar.update(1)
            if step % tc.log_every == 0 or step == total:
                now = time.perf_counter()
                rate = samples_since / (now - t_last)
                logger.log(step, {"loss": step_loss, "lr": scheduler.get_last_lr()[0], "samples_per_s": rate,
                                  "data_s": data_time, "compute_s": compute_time})  # fmt: skip
                bar.set_postfix(loss=f"{step_loss:.4f}", sps=f"{rate:.1f}")
                t_last, samples_since, data_time, compute_time = now, 0, 0.0, 0.0
            do_val = len(val_frames) and ((tc.val_every and step % tc.val_every == 0) or step == total)
            if do_val:
                metrics = _validate(accelerator, module, model, model_path, tc, train_ds.ds, info, val_frames)
                if main:
                    logger.log(step, metrics)
                accelerator.wait_for_everyone()
                module.train()
            if step % tc.save_every == 0 or step == total:
                save_checkpoint(accelerator, module, model, out, step, tc.keep_last, lora=bool(tc.lora_rank))
                if main:
                    tqdm.write(f"saved {checkpoint_dir(out) / f'step_{step:06d}'}")  # one line per checkpoint
    finally:
        bar.close()
        logger.close()
    return last_checkpoint(out)


def non_finite_loss(loss: float, step: int, out: Path) -> str:
    """The line that stops a run whose loss became NaN or infinite (its weights are then too): nothing of
    that step is logged or saved, and the last checkpoint, if any, is the one to go back to."""
    last = last_checkpoint(out)
    kept = f"the last checkpoint {last} is from before it" if last is not None else "no checkpoint was saved"
    return (f"the training loss is {loss} at step {step}: training stopped and nothing of that step was saved "
            f"({kept}); lower --train.lr, clip gradients (--train.max-grad-norm) or check the data")


def _validate(accelerator, module, model, model_path: str, tc: TrainConfig, val_ds, info, frames) -> dict:
    """Held-out metrics on the main process (other ranks return {}).

    Under FSDP the parameters are sharded, so ``generate`` cannot run on one rank's module:
    every rank takes part in gathering the full state dict, and the main process validates a
    fresh copy of the model holding it.
    """
    from accelerate.utils import DistributedType

    if accelerator.distributed_type != DistributedType.FSDP:
        if not accelerator.is_main_process:
            return {}
        return validate(model, val_ds, info, frames, tc.val_samples, tc.batch_size)
    from vla0.model.vlm import VLA0Model

    state = accelerator.get_state_dict(module)  # all ranks; the full weights land on the main process
    if not accelerator.is_main_process:
        return {}
    # On this rank's device in the dtype training computes in: not a float32 copy on the CPU, which
    # is slow enough at 3B to outlast the other ranks' wait in the next collective.
    dtype = precision_dtype(accelerator.mixed_precision)
    copy = VLA0Model.from_pretrained(model_path, model.config, dtype=dtype, device=accelerator.device)
    if tc.lora_rank:
        copy.vlm = add_lora(copy.vlm, tc.lora_rank)
        copy.loss_module.vlm = copy.vlm
    copy.loss_module.load_state_dict(state)
    return validate(copy, val_ds, info, frames, tc.val_samples, tc.batch_size)
