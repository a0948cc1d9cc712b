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
run's own configuration (``vla0.train.resume``: what a resume may change): on the CPU a run
killed and resumed logs the same losses as one that was never interrupted.

A run goes: the resume point (``_resume_from``), the dataset's checks and the step count
(``_plan``), ``run_config.json``, the model and its optimizer (``_setup_model``), the training
state (``_restore``), then the steps (``_run_steps``: ``vla0.train.steps.optimizer_step``, the
logging, validation and ``_checkpoint``).
"""

from __future__ import annotations

import dataclasses
import json
import math
from datetime import timedelta
from pathlib import Path

import numpy as np
import torch

from vla0.errors import UserError
from vla0.model.devices import auto_precision, precision_dtype
from vla0.storage.lock import FolderLock
from vla0.storage.records import write_atomic
from vla0.train.config import RunConfig, TrainConfig, fill_from_dataset
from vla0.train.dataset import (
    DatasetInfo,
    FrameDataset,
    ShardedBatchSampler,
    frames_of,
    open_dataset,
    open_frames,
    to_sample,
)
from vla0.train.fsdp import fsdp_plugin, is_fsdp, prepare_for_training
from vla0.train.log import MetricsLogger
from vla0.train.lora import add_lora
from vla0.train.memory import check_launch
from vla0.train.resume import resume_config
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
from vla0.train.steps import Meter, Trainee, log_step, optimizer_step


# -- the loop ------------------------------------------------------------------------
class _Collate:
    def __init__(self, encoder):
        self.encoder = encoder

    def __call__(self, feats):
        return self.encoder.collate(feats, "right"), [f["index"] for f in feats]


def make_loader(dataset, sampler, collate, num_workers: int | None, device: torch.device):
    """The training batches in ``sampler``'s order whatever the workers: ``num_workers`` processes (None:
    ``GPU_WORKERS`` on a GPU, none on the CPU, whose cores train), and pinned memory on a GPU."""
    gpu = device.type == "cuda"
    workers = (GPU_WORKERS if gpu else 0) if num_workers is None else num_workers
    return torch.utils.data.DataLoader(dataset, batch_sampler=sampler, collate_fn=collate, num_workers=workers,
                                       pin_memory=gpu, persistent_workers=workers > 0)  # fmt: skip


GPU_WORKERS = 4  # decoding and augmenting a batch of LIBERO frames keeps a GPU's step fed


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
    from accelerate.utils import (
        DistributedDataParallelKwargs,
        GradientAccumulationPlugin,
        InitProcessGroupKwargs,
        set_seed,
    )

    mp = auto_precision() if cfg.mixed_precision == "auto" else cfg.mixed_precision
    kwargs = {}
    if cfg.fsdp and not torch.cuda.is_available():
        # Accelerate keeps a CPU run at plain DDP (it drops the FSDP plugin): say so instead of
        # training unsharded.
        raise UserError("--train.fsdp true needs GPUs (FSDP does not run on the CPU); leave it off here")
    if cfg.fsdp:
        kwargs["fsdp_plugin"] = fsdp_plugin(mp)
    cpu = not torch.cuda.is_available()  # torchrun on CPUs: accelerate only goes distributed (gloo) with cpu=True
    ddp = DistributedDataParallelKwargs(gradient_as_bucket_view=True)  # the buckets are the gradients: no second copy
    # Under FSDP every micro-batch reduce-scatters its gradients: FSDP's no_sync would keep whole unsharded
    # gradients on every rank until the last one.
    accumulation = GradientAccumulationPlugin(num_steps=cfg.grad_accum, sync_each_batch=cfg.fsdp)
    acc = Accelerator(gradient_accumulation_plugin=accumulation, mixed_precision=mp, cpu=cpu,
                      kwargs_handlers=[InitProcessGroupKwargs(timeout=PROCESS_GROUP_TIMEOUT), ddp], **kwargs)  # fmt: skip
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

    A resume trains with the run's own configuration (its ``run_config.json``) and the budget and
    cadence of ``cfg``: a ``cfg`` that changes anything else is refused in one line naming the fields,
    the line ``vla0 train --resume`` gives (``vla0.train.resume``). The main process holds
    ``FolderLock(out)`` for the whole run: a second writer into the same run folder is refused with the
    holder's pid and command line. With several processes, every rank must see rank 0's run folder
    (checked first); the process group is destroyed at the end, whether the run finished or failed.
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
        return _train(resume_config(cfg) if resume else cfg, resume, accelerator, out)
    finally:
        if lock is not None:
            lock.release()
        accelerator.end_training()  # destroys the process group (NCCL warns at exit otherwise)


# -- one run: resume point, setup, the steps, the checkpoints ---------------------------
@dataclasses.dataclass
class _Plan:
    """What the dataset settles before the model loads: the frames each split uses, the step count and
    the base model."""

    info: DatasetInfo
    frames: np.ndarray  # training frames (indices into the whole dataset)
    val_frames: np.ndarray  # held-out frames (empty: no validation)
    total: int  # optimizer steps of the whole run
    model_path: str


def _train(cfg: RunConfig, resume: bool, accelerator, out: Path) -> Path:
    resume_from = _resume_from(out, resume, accelerator)
    plan = _plan(cfg, accelerator, out, resumed=resume_from is not None)  # checked before the model loads
    _write_run_config(cfg, accelerator, out)
    parts = _setup_model(cfg, accelerator, plan, resume_from)
    step = _restore(cfg.train, accelerator, out, resume_from)
    if step >= plan.total:
        if accelerator.is_main_process:
            print(f"already trained for {step} of {plan.total} steps")
        return resume_from
    return _run_steps(cfg, accelerator, out, plan, parts, step)


def _resume_from(out: Path, resume: bool, accelerator) -> Path | None:
    """The checkpoint this run continues from (None: step 0), after ``resume_point``'s checks."""
    resume_from = resume_point(out, resume, accelerator.num_processes)
    if resume and resume_from is None and accelerator.is_main_process:
        print(f"{out} has no checkpoint yet (the run stopped before its first); starting it from step 0")
    return resume_from


def _plan(cfg: RunConfig, accelerator, out: Path, resumed: bool) -> _Plan:
    """Everything the user could have got wrong in the data, checked before the model is loaded: the
    dataset (``cfg.policy`` is completed from it), a step's worth of frames, and the base model."""
    tc, pc = cfg.train, cfg.policy
    ds, info = open_dataset(cfg.data, cameras=pc.images.cameras or None, horizon=pc.action.horizon,
                                 with_state=pc.prompt.use_state)  # fmt: skip
    fill_from_dataset(pc, info, resumed=resumed)
    frames = frames_of(ds, info.train_episodes)
    val_frames = frames_of(ds, info.val_episodes) if info.val_episodes else np.empty(0, int)
    del ds
    world = accelerator.num_processes
    steps_per_epoch = len(frames) // (tc.batch_size * world * tc.grad_accum)
    if steps_per_epoch == 0:
        raise UserError(f"{len(frames)} frames cannot fill one step of {tc.batch_size}x{tc.grad_accum}x{world}")
    total = tc.steps if tc.steps is not None else max(1, round((tc.epochs or 1) * steps_per_epoch))
    return _Plan(info, frames, val_frames, total, _resolve_model(cfg, out, accelerator))


def _write_run_config(cfg: RunConfig, accelerator, out: Path) -> None:
    """``run_config.json``: the resolved configuration and the process count (what a resume continues)."""
    out.mkdir(parents=True, exist_ok=True)
    if accelerator.is_main_process:
        (out / RUN_CONFIG).write_text(json.dumps({**dataclasses.asdict(cfg), PROCESSES: accelerator.num_processes},
                                                 indent=2))  # fmt: skip


def _setup_model(cfg: RunConfig, accelerator, plan: _Plan, resume_from: Path | None) -> Trainee:
    """The model (the checkpoint's weights or adapters on resume), its optimizer and lr schedule."""
    from vla0.model.vlm import VLA0Model

    tc, pc = cfg.train, cfg.policy
    # A full fine-tune resumes from the policy weights at the checkpoint's root (stored once);
    # LoRA keeps the base model frozen and resumes its adapters from training_state.
    full_weights = resume_from if resume_from is not None and not tc.lora_rank else None
    on_gpu = accelerator.device.type == "cuda"
    if on_gpu:  # the memory plan printed, and a launch that cannot fit refused, before any weight is read
        check_launch(cfg, accelerator, plan.model_path, validates=len(plan.val_frames) > 0)
    # In float32 (the master weights mixed precision keeps), straight onto this rank's device: no full
    # copy per rank in host RAM on the way. Under FSDP onto the CPU instead: FSDP moves each block to
    # the GPU as it shards it, so no GPU ever holds the whole float32 model.
    where = torch.device("cpu") if is_fsdp(accelerator) else accelerator.device
    model = VLA0Model.from_pretrained(str(full_weights or plan.model_path), pc, dtype=torch.float32,
                                      device=where)  # fmt: skip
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

    lr = tc.lr * (accelerator.num_processes if tc.scale_lr_by_world else 1)
    # The optimizer is built on the prepared module's parameters (FSDP shards them in prepare). Fused on
    # CUDA: foreach AdamW's step makes one more parameter-sized temporary (vla0.train.memory).
    fused = True if on_gpu else None
    module, optimizer = prepare_for_training(accelerator, model.loss_module, lambda params: torch.optim.AdamW(
        params, lr=lr, betas=tuple(tc.betas), weight_decay=tc.weight_decay, fused=fused))  # fmt: skip
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, _lr_lambda(tc, plan.total))
    # The scheduler stays out of accelerator.prepare: Accelerate would step it once per process at
    # every optimizer step (it assumes a prepared loader whose length shrank by the world size).
    accelerator.register_for_checkpointing(scheduler)
    keep_weights_out_of_state(accelerator)  # the checkpoint's root holds them
    return Trainee(model, module, optimizer, scheduler)


def _restore(tc: TrainConfig, accelerator, out: Path, resume_from: Path | None) -> int:
    """The step the run continues at: the checkpoint's training state loaded (optimizer, scheduler,
    RNG), and the logged rows past it dropped."""
    main = accelerator.is_main_process
    step = 0
    if resume_from is not None:
        load_training_state(accelerator, resume_from / STATE_DIR)  # FSDP: not the weights again
        step = json.loads((resume_from / STATE_DIR / TRAINER_STATE).read_text())["step"]
        if main:
            print(f"resumed from {resume_from} at step {step}")
    if main:
        truncate_metrics(out / "metrics.jsonl", step)  # the killed run's steps past the checkpoint go
    if tc.record_samples:  # rows are written before the step completes: those of step `step` are redone
        truncate_metrics(out / f"samples_rank{accelerator.process_index}.jsonl", step - 1)
    return step


def _run_steps(cfg: RunConfig, accelerator, out: Path, plan: _Plan, parts: Trainee, step: int) -> Path:
    """Train from ``step`` to ``plan.total``: log, validate and checkpoint on the way; the last checkpoint."""
    from tqdm.auto import tqdm

    tc, main = cfg.train, accelerator.is_main_process
    world, rank = accelerator.num_processes, accelerator.process_index
    train_ds = FrameDataset(open_frames(plan.info, cfg.policy.action.horizon, cfg.data.video_backend), plan.info,
                            parts.model.encoder, train=True, seed=tc.seed)  # fmt: skip
    sampler = ShardedBatchSampler(plan.frames, tc.batch_size, rank, world, tc.seed, start=step * tc.grad_accum)
    loader = make_loader(train_ds, sampler, _Collate(parts.model.encoder), cfg.data.num_workers, accelerator.device)
    logger = MetricsLogger(out, cfg, main)
    record = out / f"samples_rank{rank}.jsonl" if tc.record_samples else None
    bar = tqdm(total=plan.total, initial=step, disable=not main, desc="train", dynamic_ncols=True)
    try:
        parts.module.train()
        batches = iter(loader)
        meter = Meter()
        while step < plan.total:
            step_loss = optimizer_step(accelerator, parts, tc, batches, meter, step, record)
            step += 1
            if not math.isfinite(step_loss):  # every rank sees the reduced loss: all stop, before it is logged or saved
                raise UserError(non_finite_loss(step_loss, step, out))
            bar.update(1)
            if step % tc.log_every == 0 or step == plan.total:
                log_step(logger, bar, meter, step, step_loss, parts.scheduler.get_last_lr()[0])
            if len(plan.val_frames) and ((tc.val_every and step % tc.val_every == 0) or step == plan.total):
                metrics = _validate(accelerator, parts.module, parts.model, plan.model_path, tc, train_ds.ds,
                                    plan.info, plan.val_frames, out)  # fmt: skip
                if main:
                    logger.log(step, metrics)
                accelerator.wait_for_everyone()
                parts.module.train()
            if step % tc.save_every == 0 or step == plan.total:
                _checkpoint(accelerator, parts, tc, out, step, plan.model_path)
    finally:
        bar.close()
        logger.close()
    return last_checkpoint(out)


def _checkpoint(accelerator, parts: Trainee, tc: TrainConfig, out: Path, step: int, model_path: str) -> None:
    """checkpoints/step_NNNNNN (``save_checkpoint``; LoRA merges onto ``model_path``, the run's base), and
    one line naming it."""
    from tqdm.auto import tqdm

    save_checkpoint(accelerator, parts.module, parts.model, out, step, tc.keep_last, lora=bool(tc.lora_rank),
                    base_model=model_path)  # fmt: skip
    if accelerator.is_main_process:
        tqdm.write(f"saved {checkpoint_dir(out) / f'step_{step:06d}'}")  # one line per checkpoint


def non_finite_loss(loss: float, step: int, out: Path) -> str:
    """The line that stops a run whose loss became NaN or infinite (its weights are then too): nothing of
    that step is logged or saved, and the last checkpoint, if any, is the one to go back to."""
    last = last_checkpoint(out)
    kept = f"the last checkpoint {last} is from before it" if last is not None else "no checkpoint was saved"
    return (f"the training loss is {loss} at step {step}: training stopped and nothing of that step was saved "
            f"({kept}); lower --train.lr, clip gradients (--train.max-grad-norm) or check the data")


def _validate(accelerator, module, model, model_path: str, tc: TrainConfig, val_ds, info, frames, out: Path) -> dict:
    """Held-out metrics on the main process (other ranks return {}), with the same numerics under
    every launcher: the main process validates a fresh copy of the model holding the (gathered)
    full state dict, on its device, in ``validation_dtype`` (recorded in ``validation.json``).

    Under FSDP the parameters are sharded, so ``generate`` cannot run on one rank's module: every
    rank takes part in the gather. DDP and one process copy their own weights the same way, so a run
    validates alike on one GPU and on eight.
    """
    from vla0.model.vlm import VLA0Model

    state = accelerator.get_state_dict(module)  # all ranks; the full weights land on the main process
    if not accelerator.is_main_process:
        return {}
    # On this rank's device: not a float32 copy on the CPU, which is slow enough at 3B to outlast the
    # other ranks' wait in the next collective.
    dtype = validation_dtype(accelerator.mixed_precision)
    write_atomic(out / VALIDATION, json.dumps({"dtype": str(dtype).removeprefix("torch."),
                                               "device": accelerator.device.type, "weights": "copy"}) + "\n")  # fmt: skip
    copy = VLA0Model.from_pretrained(model_path, model.config, dtype=dtype, device=accelerator.device)
    if tc.lora_rank:
        copy.vlm = add_lora(copy.vlm, tc.lora_rank)
        copy.loss_module.vlm = copy.vlm
    copy.loss_module.load_state_dict(state)
    copy.vlm.eval()
    return validate(copy, val_ds, info, frames, tc.val_samples, tc.batch_size)


VALIDATION = "validation.json"  # the run folder's record of how it validates: dtype, device


def validation_dtype(mixed_precision: str) -> torch.dtype:
    """The dtype held-out validation decodes in under every launcher: the one training computes in
    (bf16 under bf16, float32 without mixed precision), except fp16, where it is float32, as for the
    policy itself on such a GPU (``vla0.model.devices.auto_dtype``): fp16 weights overflow in
    Qwen2.5-VL with no loss scaler to notice, and validation must not stop a run."""
    return torch.float32 if mixed_precision == "fp16" else precision_dtype(mixed_precision)
