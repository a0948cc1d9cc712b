"""What only a GPU shows, in one command: a table of checks and figures, and the same as JSON.

    python benchmarks/gpu_check.py                          # CUDA: random-weight Qwen2.5-VL-3B shapes (< 8 min, one H100)
    python benchmarks/gpu_check.py --checks syncs,memory_train   # some of the checks (they run in the order below)
    python benchmarks/gpu_check.py --device cpu             # the tiny model: every check that runs without CUDA (CI runs this)

The checks, cheap ones first, and what each should take on one H100 (an estimate: no GPU figures
are recorded yet; decoding at ~25 ms per forward of the 36-layer model, ~280 tokens per chunk):

  decoding         ~60 s  chunk latency of greedy, speculative (drafted from the previous chunk) and
                          one-step decoding through ``vla0.policy.local.Policy``: median ms, forwards
                          and generated tokens per chunk (a warm-up chunk and ``--chunks`` timed ones).
  syncs            ~45 s  host-device syncs per forward of each decoding (``torch.cuda.set_sync_debug_mode``):
                          a prefill's own syncs subtracted, the rest divided by the other forwards. CUDA only.
  validation       ~15 s  one pass of `vla0 train`'s validation (``vla0.train.loop.validate``) over a batch
                          of a held-out episode, timed.
  memory_bf16      ~10 s  peak memory of loss + backward on the bf16 weights decoding uses, gradient
                          checkpointing off / on: not what `vla0 train` holds (see memory_train).
  memory_train     ~15 s  one step of what `vla0 train` runs on one GPU: float32 weights, the loss under
                          bf16 autocast, backward, AdamW's step; peak ``torch.cuda.max_memory_allocated``
                          with gradient checkpointing off (the default) / on, beside ``vla0.train.memory``'s
                          plan of each (without checkpointing it plans more than an 80 GB card holds: an
                          out-of-memory there is a figure, not a failure).
  torchrun_resume ~115 s  torchrun --nproc-per-node 1: `vla0 train` for 2 steps (bf16 on CUDA) with a
                          checkpoint, then `--resume` for 2 more: NCCL on CUDA, gloo on the CPU. Both runs
                          exit 0, the resume starts at the checkpoint's step, every logged loss is finite.
  fsdp             ~60 s  FSDP on one process (torchrun, `--train.fsdp true`) on one repeated batch (no
                          augmentation, no masking) for 10 steps: the loss falls by 20%. CUDA only: vla0
                          refuses FSDP on the CPU, where the command line is only parsed.

With the start (~10 s) and building the in-process model (~15 s): ~6 min. On CUDA the in-process
checks use the published 36 text layers (``--layers``), built once and dropped before the torchrun
runs; those use ``--train-layers`` (1), since a checkpoint holds float32 weights and their AdamW state
(~12.7 GB at 1 layer, most of it the vision tower and the embedding; two on disk during the resume).
Each run folder is removed when its check ends. Everything else is as published (vision tower,
vocabulary), with LIBERO's shapes (two 256 px cameras tiled at 224, H 8, D 7, B 1000, batch 8). Only
the public entry points are called: ``vla0 train`` through torchrun, ``vla0.policy.local.Policy``,
``VLA0Model.loss`` / ``decode_ids``, ``vla0.train.loop.validate``.

``OUT/gpu_check.json`` (``--out``, default ./gpu_check/; the torchrun logs go there too) is rewritten
after every check, atomically, with each check's wall seconds and the checks still pending: a run
killed at its time limit leaves everything that finished. The exit status is 1 when a check failed,
2 for an unknown check name.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import gc
import io
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
import traceback
import warnings
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch: busy-waiting OpenMP threads starve neighbours
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SOURCES = [str(ROOT / "src"), str(ROOT / "packages" / "lerobot_policy_vla0" / "src")]  # this checkout's code, here
sys.path[:0] = [*SOURCES, str(ROOT / "tests")]  # and in torchrun's workers; tests/: lerobot_utils.make_dataset

from vla0.errors import UserError, check_choice  # noqa: E402
from vla0.moved import REMOVED_IN  # noqa: E402
from vla0.storage.records import write_atomic  # noqa: E402

GIB = 1024**3
CAMERAS = ("observation.images.image", "observation.images.wrist_image")
INSTRUCTION = "put the black bowl on the plate"
DIMS = 7


@dataclass
class Setup:
    """What a device runs: the policy shapes, the training budget, the base model of the training runs."""

    device: str
    layers: int
    train_layers: int
    size: int  # model image side (the cameras are tiled)
    side: int  # dataset camera side
    horizon: int
    bins: int
    batch: int
    lr: float
    mixed_precision: str
    steps: int  # per training run; the checkpoint is at steps, the resume goes to 2 x steps
    fsdp_steps: int
    chunks: int  # timed chunks per decoding
    work: Path = Path(".")  # models, data, run folders
    out: Path = Path(".")  # the JSON and the torchrun logs


def setup_for(args) -> Setup:
    if args.device == "cuda":
        return Setup("cuda", args.layers, args.train_layers, size=224, side=256, horizon=8, bins=1000, batch=8,
                     lr=1e-4, mixed_precision="bf16", steps=args.steps or 2, fsdp_steps=10, chunks=args.chunks or 3)  # fmt: skip
    return Setup("cpu", 0, 0, size=56, side=32, horizon=4, bins=100, batch=4, lr=1e-3, mixed_precision="no",
                 steps=args.steps or 2, fsdp_steps=0, chunks=args.chunks or 3)  # fmt: skip


# -- models and data -----------------------------------------------------------------------
def train_base(s: Setup) -> Path:
    """The saved model + processor `vla0 train` starts from, built once: the 3B shapes with ``train_layers``
    text layers (CUDA) or the tiny model."""
    folder = s.work / "base-train"
    if (folder / "config.json").is_file():
        return folder
    if s.device == "cpu":
        from vla0.testing.tiny import TinyModelConfig, make_tiny_model

        return make_tiny_model(folder, TinyModelConfig(vocab_size=512))
    vlm, processor = real_shapes(s.train_layers, "cuda")
    vlm.save_pretrained(folder)
    processor.save_pretrained(folder)
    del vlm
    torch.cuda.empty_cache()
    return folder


def real_shapes(layers: int, device: str):
    from vla0.testing.shapes import build_qwen25_vl_3b, build_qwen25_vl_3b_processor

    with torch.device(device):  # initialised where it runs: seconds on a GPU, minutes on the CPU
        vlm = build_qwen25_vl_3b(layers, dtype=torch.bfloat16)
    return vlm, build_qwen25_vl_3b_processor()


def policy_config(s: Setup, model: str):
    from vla0.config import ActionConfig, PolicyConfig
    from vla0.recipe.ensemble import EnsembleConfig
    from vla0.recipe.images import ImageConfig

    return PolicyConfig(model=model, action=ActionConfig(s.horizon, s.bins, [-1.0] * DIMS, [1.0] * DIMS),
                        images=ImageConfig(cameras=list(CAMERAS), size=s.size, crop_scale=0.875, tile=True),
                        ensemble=EnsembleConfig(mode="none", execute_steps=1))  # fmt: skip


def in_process_model(s: Setup):
    """The model of the in-process checks: the 3B shapes with ``layers`` text layers in bf16 on the GPU, or the
    tiny model."""
    from vla0.model.vlm import VLA0Model

    if s.device == "cuda":
        vlm, processor = real_shapes(s.layers, "cuda")
        return VLA0Model(vlm, processor, policy_config(s, "qwen2.5-vl-3b-shapes"))
    folder = train_base(s)
    return VLA0Model.from_pretrained(str(folder), policy_config(s, str(folder)))


def observation(rng: np.random.Generator, side: int) -> dict:
    return {"images": {c: rng.integers(0, 256, (side, side, 3), dtype=np.uint8) for c in CAMERAS},
            "instruction": INSTRUCTION}  # fmt: skip


def dataset(folder: Path, s: Setup, episodes: int, length: int) -> Path:
    from lerobot_utils import make_dataset

    return make_dataset(folder, episodes=episodes, length=length, cameras=CAMERAS, dims=DIMS, side=s.side)


def free_memory(s: Setup) -> None:
    gc.collect()
    if s.device == "cuda":
        torch.cuda.empty_cache()


# -- in-process checks: decoding ------------------------------------------------------------
DECODINGS = (("greedy", "greedy", None), ("speculative", "speculative", None), ("one-step", "greedy", 1))


def decode_stream(policy, observations: list[dict], steps: int | None, sync) -> list[float]:
    """One episode: a chunk per observation (each drafted from the last), ms per chunk."""
    policy.reset()
    times = []
    for obs in observations:
        sync()
        start = time.perf_counter()
        policy.predict_chunk(obs, steps=steps)
        sync()
        times.append(1000 * (time.perf_counter() - start))
    return times


def check_decoding(s: Setup, model) -> dict:
    from vla0.policy.local import Policy

    rng = np.random.default_rng(1)
    stream = [observation(rng, s.side) for _ in range(s.chunks + 1)]
    sync = torch.cuda.synchronize if s.device == "cuda" else (lambda: None)
    out, ok = {}, True
    for name, decode, steps in DECODINGS:
        policy = Policy(model, decode=decode)
        times = decode_stream(policy, stream, steps, sync)[1:]  # the first chunk warms up (and has no draft)
        n = policy.chunks
        out[name] = {"ms_per_chunk": round(float(np.median(times)), 1),
                     "forwards_per_chunk": round(policy.forward_passes / n, 1),
                     "generated_tokens_per_chunk": round(policy.generated_tokens / n, 1)}  # fmt: skip
        ok &= all(map(math.isfinite, times))
    return {"ok": ok, "why": "" if ok else "a chunk took no finite time", **out}


def count_syncs(fn, *args, **kwargs) -> int:
    """Host-device syncs while ``fn(*args, **kwargs)`` runs: torch warns once per synchronising CUDA call in
    "warn" mode."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        torch.cuda.set_sync_debug_mode("warn")
        try:
            fn(*args, **kwargs)
        finally:
            torch.cuda.set_sync_debug_mode("default")
    return sum("synchroniz" in str(w.message) for w in caught)


def predict_each(policy, observations: list[dict], steps: int | None) -> None:
    for obs in observations:
        policy.predict_chunk(obs, steps=steps)


def check_syncs(s: Setup, model) -> dict:
    """Syncs per forward: a chunk's syncs less a prefill's (one ``decode_ids`` call with one new token:
    encoding, the copy to the GPU, the prefill), over the chunk's forwards after the prefill."""
    from vla0.policy.local import Policy

    if s.device != "cuda":
        return {"skipped": "needs CUDA (torch.cuda.set_sync_debug_mode)"}
    rng = np.random.default_rng(2)
    stream = [observation(rng, s.side) for _ in range(3)]  # a warm-up chunk, then two counted
    prompt = model.collate([model.encode({**stream[0], "actions": None})], padding_side="left")
    model.decode_ids(prompt, max_new_tokens=1)  # warm: lazy initialisations sync once
    prefill = count_syncs(model.decode_ids, prompt, max_new_tokens=1)
    out, ok = {"prefill_syncs": prefill}, True
    for name, decode, steps in DECODINGS:
        policy = Policy(model, decode=decode)
        policy.predict_chunk(stream[0], steps=steps)  # warm, and the draft of the next chunk
        forwards, n = policy.forward_passes, len(stream) - 1
        syncs = count_syncs(predict_each, policy, stream[1:], steps)
        after_prefill = policy.forward_passes - forwards - n
        ok &= after_prefill > 0
        out[name] = {"syncs_per_forward": round((syncs - n * prefill) / max(after_prefill, 1), 2),
                     "forwards_per_chunk": round((after_prefill + n) / n, 1)}  # fmt: skip
    return {"ok": ok, "why": "" if ok else "a decoding took no forward after its prefill", **out}


# -- in-process checks: validation and memory -------------------------------------------------
def check_validation(s: Setup, model) -> dict:
    """`vla0 train`'s validation (``vla0.train.loop.validate``) over one batch of a held-out episode."""
    from vla0.train.dataset import DataConfig, frames_of, open_dataset, open_frames
    from vla0.train.loop import validate

    folder = dataset(s.work / "held-out", s, episodes=2, length=2 * s.batch)
    try:
        ds, info = open_dataset(DataConfig(dataset=str(folder), val_episodes=1), cameras=list(CAMERAS),
                                horizon=s.horizon)  # fmt: skip
        frames = frames_of(ds, info.val_episodes)
        start = time.perf_counter()
        metrics = validate(model, open_frames(info, s.horizon), info, frames, s.batch, s.batch)
        seconds = time.perf_counter() - start
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    ok = metrics["val/samples"] == s.batch and all(map(math.isfinite, metrics.values()))
    return {"ok": ok, "why": "" if ok else f"validation gave {metrics}", "validate_s": round(seconds, 1),
            **{k.removeprefix("val/"): round(v, 4) for k, v in metrics.items()}}  # fmt: skip


def training_batch(s: Setup, model) -> dict:
    rng = np.random.default_rng(0)
    samples = [{**observation(rng, s.side), "actions": rng.uniform(-1, 1, (s.horizon, DIMS))} for _ in range(s.batch)]
    return model.collate([model.encode(x, train=True, rng=rng) for x in samples])


def set_checkpointing(vlm, on: bool) -> None:
    """Gradient checkpointing as `vla0 train` turns it on (newer transformers name it activation_checkpointing)."""
    if not on:
        (getattr(vlm, "activation_checkpointing_disable", None) or vlm.gradient_checkpointing_disable)()
    elif (enable := getattr(vlm, "activation_checkpointing_enable", None)) is not None:
        enable(activation_checkpointing_kwargs={"use_reentrant": False})
    else:
        vlm.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})


def start_peak(s: Setup) -> int:
    """Reset the peak (CUDA) -> the bytes allocated now."""
    if s.device != "cuda":
        return 0
    torch.cuda.synchronize()
    torch.cuda.reset_peak_memory_stats()
    return torch.cuda.memory_allocated()


def check_memory_bf16(s: Setup, model) -> dict:
    """One loss + backward at the training batch on the weights decoding uses (bf16 on CUDA), gradient
    checkpointing off then on. `vla0 train` holds more: float32 weights and AdamW (memory_train)."""
    batch = training_batch(s, model)
    vlm = model.vlm
    vlm.train()
    out = {"weights": str(next(vlm.parameters()).dtype).removeprefix("torch."), "batch": s.batch,
           "tokens_per_sample": int(batch["input_ids"].shape[1])}  # fmt: skip
    losses = []
    for checkpointing in (False, True):
        set_checkpointing(vlm, checkpointing)
        before = start_peak(s)
        loss = model.loss(batch)
        loss.backward()
        losses.append(loss.item())
        if s.device == "cuda":
            key = "with_checkpointing" if checkpointing else "without_checkpointing"
            out[f"peak_gib_{key}"] = round(torch.cuda.max_memory_allocated() / GIB, 2)
            out[f"step_gib_{key}"] = round((torch.cuda.max_memory_allocated() - before) / GIB, 2)
        vlm.zero_grad(set_to_none=True)
    set_checkpointing(vlm, False)
    vlm.eval()
    same = math.isclose(losses[0], losses[1], rel_tol=1e-2)  # checkpointing recomputes, it changes no number
    out.update(ok=same and all(map(math.isfinite, losses)), losses=[round(v, 4) for v in losses])
    out["why"] = "" if out["ok"] else f"the loss with and without checkpointing differs: {losses}"
    if s.device != "cuda":
        out["skipped_figures"] = "peak memory needs CUDA (torch.cuda.max_memory_allocated); both steps ran"
    return out


def train_step(s: Setup, model, batch: dict, fused: bool) -> tuple[float, bool]:
    """The loss under autocast (bf16 where `vla0 train` uses it), backward, one AdamW step (its moments are
    allocated there) -> (the loss, whether the weights moved). The optimizer goes with the return."""
    vlm = model.vlm
    optimizer = torch.optim.AdamW(vlm.parameters(), lr=s.lr, weight_decay=0.0, fused=fused)
    probe = next(vlm.parameters())
    before = probe.detach().flatten()[:64].clone()
    with torch.autocast(s.device, dtype=torch.bfloat16, enabled=s.mixed_precision == "bf16"):
        loss = model.loss(batch)
    loss.backward()
    optimizer.step()
    return loss.item(), not torch.equal(before, probe.detach().flatten()[:64])


def check_memory_train(s: Setup, model) -> dict:
    """One step of what `vla0 train` runs on one GPU (AdamW fused on CUDA, as ``vla0.train.memory`` plans
    it), gradient checkpointing off (the default) then on: the peak allocated memory beside that plan's
    (``planned_gib_*``: its peak less its CUDA runtime allowance, which ``max_memory_allocated`` leaves out).
    The weights become float32 for good, so this is the last in-process check."""
    from vla0.train import memory

    facts = memory.model_facts(copy.deepcopy(model.vlm.config))  # building from it may set fields
    sample = memory.sample_of(model.config, facts)
    fused = s.device == "cuda"
    batch = training_batch(s, model)
    vlm = model.vlm.float().train()
    free_memory(s)
    out = {"weights": "float32", "autocast": s.mixed_precision if s.mixed_precision != "no" else "none",
           "optimizer": f"AdamW ({'fused' if fused else 'foreach'})", "batch": s.batch}  # fmt: skip
    if s.device == "cuda":
        out["weights_gib"] = round(torch.cuda.memory_allocated() / GIB, 2)
    losses, moved = [], True
    for checkpointing in (False, True):
        set_checkpointing(vlm, checkpointing)
        key = "with_checkpointing" if checkpointing else "without_checkpointing"
        planned = memory.plan(facts, sample, memory.Setup(batch_size=s.batch, gradient_checkpointing=checkpointing,
                              compute_bytes=2 if s.mixed_precision == "bf16" else 4, fused=fused))  # fmt: skip
        out[f"planned_gib_{key}"] = round((planned.peak - planned.runtime) / GIB, 2)
        start_peak(s)
        try:
            loss, step_moved = train_step(s, model, batch, fused)
            losses.append(loss)
            moved &= step_moved
        except torch.cuda.OutOfMemoryError:  # a figure too: this card cannot hold that step
            out[f"out_of_memory_{key}"] = True
        vlm.zero_grad(set_to_none=True)
        free_memory(s)
        if s.device == "cuda":
            out[f"peak_gib_{key}"] = round(torch.cuda.max_memory_allocated() / GIB, 2)
    set_checkpointing(vlm, False)
    vlm.eval()
    ok = bool(losses) and moved and all(map(math.isfinite, losses))
    why = "" if ok else f"losses {losses} (a step must run, give a finite loss and move the weights: {moved})"
    out.update(ok=ok, why=why, losses=[round(v, 4) for v in losses])
    if s.device != "cuda":
        out["skipped_figures"] = "peak memory needs CUDA (torch.cuda.max_memory_allocated); both steps ran"
    return out


# -- training through torchrun -------------------------------------------------------------
def torchrun_train(flags: list[str], log: Path) -> tuple[int, float, str]:
    """``torchrun --standalone --nproc-per-node 1 -m vla0.cli train FLAGS`` -> (exit status, seconds, output)."""
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "1",
           "-m", "vla0.cli", "train", *flags]  # fmt: skip
    start = time.perf_counter()
    path = os.pathsep.join(SOURCES + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p])
    env = {**os.environ, "PYTHONPATH": path, "TQDM_DISABLE": "1"}
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    seconds = time.perf_counter() - start
    output = proc.stdout + proc.stderr
    log.write_text(" ".join(cmd) + "\n\n" + output)
    return proc.returncode, seconds, output


def train_flags(s: Setup, model: Path, data: Path, out: Path, steps: int, **extra) -> list[str]:
    flags = {"policy.model": model, "data.dataset": data, "train.out": out, "train.steps": steps,
             "train.batch-size": s.batch, "train.lr": s.lr, "train.save-every": s.steps, "train.keep-last": 1,
             "train.log-every": 1, "train.mixed-precision": s.mixed_precision, "train.tensorboard": "false",
             "policy.images.size": s.size, "policy.action.horizon": s.horizon, "policy.action.bins": s.bins,
             "train.threads": 1 if s.device == "cpu" else 0, **extra}  # fmt: skip
    return ["--preset", "debug"] + [a for k, v in flags.items() for a in (f"--{k}", str(v))]


def logged_losses(run: Path) -> dict[int, float]:
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]
    return {r["step"]: r["loss"] for r in rows if "loss" in r}


def failed_run(what: str, rc: int, output: str, log: Path) -> str:
    tail = [line for line in output.strip().splitlines() if line.strip()][-1:] or ["(no output)"]
    return f"{what} exited {rc}: {tail[0][:300]} (full output: {log})"


def check_torchrun_resume(s: Setup) -> dict:
    model = train_base(s)
    data = dataset(s.work / "data", s, episodes=2, length=s.batch * 2)
    run = s.work / "run-resume"
    try:  # the run folder goes whatever happens: checkpoints with AdamW state are GBs
        return resume_run(s, model, data, run)
    finally:
        shutil.rmtree(run, ignore_errors=True)


def resume_run(s: Setup, model: Path, data: Path, run: Path) -> dict:
    log1, log2 = s.out / "train-1.log", s.out / "train-2.log"
    rc, first_s, output = torchrun_train(train_flags(s, model, data, run, s.steps), log1)
    if rc:
        return {"ok": False, "why": failed_run("the first run", rc, output, log1)}
    checkpoint = run / "checkpoints" / f"step_{s.steps:06d}"
    if not checkpoint.is_dir():
        return {"ok": False, "why": f"no checkpoint {checkpoint} after {s.steps} steps"}
    rc, second_s, output = torchrun_train(["--resume", "--out", str(run), "--steps", str(2 * s.steps)], log2)
    if rc:
        return {"ok": False, "why": failed_run("the resume", rc, output, log2)}
    losses = logged_losses(run)
    resumed = f"at step {s.steps}" in output
    finite = sorted(losses) == list(range(1, 2 * s.steps + 1)) and all(math.isfinite(v) for v in losses.values())
    ok = resumed and finite and (run / "checkpoints" / f"step_{2 * s.steps:06d}").is_dir()
    why = "" if ok else (f"resumed at step {s.steps}: {resumed}; losses of steps 1..{2 * s.steps} all logged and "
                         f"finite: {finite} ({losses})")  # fmt: skip
    return {"ok": ok, "why": why, "first_run_s": round(first_s, 1), "resume_run_s": round(second_s, 1),
            "losses": [round(losses[k], 4) for k in sorted(losses)]}  # fmt: skip


def check_fsdp(s: Setup) -> dict:
    model = train_base(s)
    data = dataset(s.work / "one-batch", s, episodes=1, length=s.batch)  # every step: the same frames
    run = s.work / "run-fsdp"
    steps = s.fsdp_steps or 2
    flags = train_flags(s, model, data, run, steps, **{"train.fsdp": "true", "train.save-every": steps,
                        "policy.masking.enabled": "false", "policy.images.jitter": "false",
                        "policy.images.crop-scale": 1.0})  # fmt: skip
    if s.device != "cuda":  # the command is still parsed here, so that it cannot rot
        from vla0.cli import main

        with contextlib.redirect_stdout(io.StringIO()) as printed:
            rc = main(["train", *flags, "--print-config"])
        parsed = rc == 0 and json.loads(printed.getvalue())["train"]["fsdp"] is True
        return {"skipped": "needs CUDA: vla0 refuses --train.fsdp true on the CPU (torch's FSDP needs a GPU); "
                           f"its command line parsed: {parsed}", "ok": parsed}  # fmt: skip
    log = s.out / "train-fsdp.log"
    try:
        rc, seconds, output = torchrun_train(flags, log)
        losses = [v for _, v in sorted(logged_losses(run).items())] if rc == 0 else []
    finally:
        shutil.rmtree(run, ignore_errors=True)
    if rc:
        return {"ok": False, "why": failed_run("the FSDP run", rc, output, log)}
    ok = len(losses) == steps and all(map(math.isfinite, losses)) and np.mean(losses[-2:]) < 0.8 * losses[0]
    return {"ok": bool(ok), "why": "" if ok else f"the loss did not fall by 20%: {losses}", "run_s": round(seconds, 1),
            "losses": [round(v, 4) for v in losses]}  # fmt: skip


# -- the run -------------------------------------------------------------------------------
CHECKS = (  # (name, title), cheap ones first; the first five run in process, on one model
    ("decoding", "decoding latency"),
    ("syncs", "host-device syncs per forward"),
    ("validation", "one validation pass"),
    ("memory_bf16", "peak memory, the bf16 weights decoding uses: loss + backward, checkpointing off / on"),
    ("memory_train", "peak memory of a vla0 train step: float32, bf16 autocast, AdamW"),
    ("torchrun_resume", "torchrun training, checkpoint, resume"),
    ("fsdp", "FSDP on one process"),
)
NAMES = tuple(name for name, _ in CHECKS)
IN_PROCESS = NAMES[:5]


def run_check(fn, *args) -> dict:
    try:
        return fn(*args)
    except Exception as e:  # one check failing must not hide the others' figures
        return {"ok": False, "why": f"{type(e).__name__}: {' '.join(str(e).split())[:300]}",
                "traceback": traceback.format_exc()}  # fmt: skip


def status(result: dict) -> str:
    if not result.get("ok", "skipped" in result):
        return "FAILED"
    return "skipped" if "skipped" in result else "passed"


def figures(result: dict) -> str:
    hidden = {"ok", "why", "skipped", "traceback", "skipped_figures", "seconds"}
    parts = []
    for k, v in result.items():
        if k in hidden:
            continue
        parts.append(f"{k} {', '.join(f'{a} {b}' for a, b in v.items())}" if isinstance(v, dict) else f"{k} {v}")
    for k in ("why", "skipped", "skipped_figures"):
        if result.get(k):
            parts.append(f"{'not measured' if k == 'skipped_figures' else k}: {result[k]}")
    return "; ".join(parts)


def machine(device: str) -> str:
    if device == "cuda":
        p = torch.cuda.get_device_properties(0)
        return f"{p.name} ({p.total_memory / GIB:.0f} GiB), CUDA {torch.version.cuda}, torch {torch.__version__}"
    return f"CPU ({platform.processor() or platform.machine()}, {os.cpu_count()} cores), torch {torch.__version__}"


def parse_args(argv: list[str] | None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", choices=["cuda", "cpu"], default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--checks", default=",".join(NAMES), help=f"comma-separated, run in this order: {','.join(NAMES)}")
    ap.add_argument("--layers", type=int, default=36, help="text layers of the in-process 3B model (published: 36)")
    ap.add_argument("--train-layers", type=int, default=1, help="text layers of the torchrun training runs' model")
    ap.add_argument("--steps", type=int, default=0, help="steps before the checkpoint (default: 2)")
    ap.add_argument("--chunks", type=int, default=0, help="timed chunks per decoding (default: 3)")
    ap.add_argument("--out", default="gpu_check", help="folder of gpu_check.json and the torchrun logs")
    ap.add_argument("--json", default=None, help=f"the JSON's path instead of OUT/gpu_check.json (until vla0 "
                                                 f"{REMOVED_IN}: use --out)")  # fmt: skip
    ap.add_argument("--work", default=None, help="folder for models, data and runs (default: a temporary one, removed)")
    return ap.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    names = [n.strip() for n in args.checks.split(",")]
    try:
        for name in names:
            check_choice("--checks: each check", name, NAMES)
    except UserError as e:
        print(f"gpu_check.py: {e}", file=sys.stderr)
        return 2
    if args.device == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda: torch sees no CUDA device here; run with --device cpu")
    if args.json:
        print(f"gpu_check.py: --json goes in vla0 {REMOVED_IN}; --out OUT writes OUT/gpu_check.json", file=sys.stderr)
    s = setup_for(args)
    if s.device == "cpu":
        torch.set_num_threads(1)
    s.out = Path(args.out)
    s.out.mkdir(parents=True, exist_ok=True)
    json_path = Path(args.json) if args.json else s.out / "gpu_check.json"
    tmp = None if args.work else tempfile.mkdtemp(prefix="vla0-gpu-check-")
    s.work = Path(args.work or tmp)
    s.work.mkdir(parents=True, exist_ok=True)
    chosen = [(name, title) for name, title in CHECKS if name in names]
    record = {"machine": machine(s.device), "device": s.device, "seconds": 0.0,
              "model": (f"Qwen2.5-VL-3B shapes, random weights: {s.layers} text layers in process (bf16; float32 "
                        f"in memory_train), {s.train_layers} in the training runs (bf16 autocast)"
                        if s.device == "cuda" else "vla0.testing.tiny (vocabulary 512), float32"),
              "policy": f"two {s.side}px cameras tiled at {s.size}, H {s.horizon}, D {DIMS}, B {s.bins}, batch {s.batch}",
              "checks": {}, "pending": [name for name, _ in chosen]}  # fmt: skip
    started = time.perf_counter()
    write_atomic(json_path, json.dumps(record, indent=2))
    model = None
    try:
        for name, title in chosen:
            if name in IN_PROCESS and model is None:
                print("building the in-process model ...", flush=True)
                start = time.perf_counter()
                model = run_check(in_process_model, s)  # the model, or the failure every in-process check reports
                record["model_build_s"] = round(time.perf_counter() - start, 1)
            if name not in IN_PROCESS and model is not None:
                model = None  # the torchrun runs need the GPU's memory
                free_memory(s)
            print(f"{name}: {title} ...", flush=True)
            start = time.perf_counter()
            if name not in IN_PROCESS:
                result = run_check(globals()[f"check_{name}"], s)
            elif isinstance(model, dict):
                result = {**model, "why": f"building the model: {model['why']}"}
            else:
                result = run_check(globals()[f"check_{name}"], s, model)
            record["checks"][name] = {**result, "seconds": round(time.perf_counter() - start, 1)}
            record["pending"].remove(name)
            record["seconds"] = round(time.perf_counter() - started, 1)
            write_atomic(json_path, json.dumps(record, indent=2))
    finally:
        if tmp:
            shutil.rmtree(tmp, ignore_errors=True)
    results = record["checks"]
    print(f"\n{record['machine']}; {record['model']}; {record['policy']}; {record['seconds']} s\n")
    print("| check | result | s | figures |\n|---|---|---|---|")
    for name, title in chosen:
        print(f"| {name}: {title} | {status(results[name])} | {results[name]['seconds']} | {figures(results[name])} |")
    print(f"\nwritten to {json_path}")
    for name, result in results.items():
        if status(result) == "FAILED" and "traceback" in result:
            print(f"\n{name}:\n{result['traceback']}", file=sys.stderr)
    return 1 if any(status(r) == "FAILED" for r in results.values()) else 0


if __name__ == "__main__":
    sys.exit(main())
