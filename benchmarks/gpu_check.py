"""What only a GPU shows, in one command: a table of checks and figures, and the same as JSON.

    python benchmarks/gpu_check.py                  # CUDA: random-weight Qwen2.5-VL-3B shapes in bf16 (< 8 min, one H100)
    python benchmarks/gpu_check.py --device cpu     # the tiny model: every check that runs without CUDA (CI runs this)

  1. torchrun --nproc-per-node 1: `vla0 train` for a few steps (bf16 on CUDA) with a checkpoint,
     then `--resume` for a few more: NCCL on CUDA, gloo on the CPU. Both runs exit 0, the resume
     starts at the checkpoint's step, and every logged loss is finite.
  2. FSDP on one process (torchrun, `--train.fsdp true`) on one repeated batch (no augmentation,
     no masking): the loss falls. CUDA only: vla0 refuses FSDP on the CPU, where the command line
     is only parsed.
  3. Peak memory of one training step (loss + backward, bf16 weights) with and without gradient
     checkpointing (``torch.cuda.max_memory_allocated``), and what `vla0 train` adds to it (float32
     weights and gradients under bf16 autocast, AdamW's two moments). On the CPU both steps run
     and nothing is measured.
  4. Chunk latency of greedy, speculative (drafted from the previous chunk) and one-step decoding
     through ``vla0.policy.local.Policy``: median ms, forwards and generated tokens per chunk.
  5. Host-device syncs per chunk of each decoding, counted with ``torch.cuda.set_sync_debug_mode``.
     CUDA only.

On CUDA, checks 3-5 use the published 36 text layers (``--layers``); the training runs of 1-2
use ``--train-layers`` (4), since a checkpoint holds float32 weights and their AdamW state (~15 GB
at 4 layers, two of them on disk during the resume: a 64 GB disk holds that). Everything else is
as published (vision tower, vocabulary), with LIBERO's shapes (two 256 px cameras tiled at 224,
H 8, D 7, B 1000, batch 8). Only the public entry points are called: ``vla0 train`` through
torchrun, ``vla0.policy.local.Policy``, ``VLA0Model.loss``. The exit status is 1 when a check failed.
"""

from __future__ import annotations

import argparse
import contextlib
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
    work: Path = Path(".")


def setup_for(args) -> Setup:
    if args.device == "cuda":
        return Setup("cuda", args.layers, args.train_layers, size=224, side=256, horizon=8, bins=1000, batch=8,
                     lr=1e-4, mixed_precision="bf16", steps=args.steps or 3, fsdp_steps=10, chunks=args.chunks or 5)  # fmt: skip
    return Setup("cpu", 0, 0, size=56, side=32, horizon=4, bins=100, batch=4, lr=1e-3, mixed_precision="no",
                 steps=args.steps or 2, fsdp_steps=0, chunks=args.chunks or 3)  # fmt: skip


# -- models and data -----------------------------------------------------------------------
def base_model(s: Setup, folder: Path, layers: int) -> Path:
    """A saved model + processor for `vla0 train`: the 3B shapes with ``layers`` text layers (CUDA) or the tiny model."""
    if s.device == "cpu":
        from vla0.testing.tiny import TinyModelConfig, make_tiny_model

        return make_tiny_model(folder, TinyModelConfig(vocab_size=512))
    vlm, processor = real_shapes(layers, "cuda")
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
    """The model of checks 3-5: the 3B shapes with ``layers`` text layers on the GPU, or the tiny model."""
    from vla0.model.vlm import VLA0Model

    if s.device == "cuda":
        vlm, processor = real_shapes(s.layers, "cuda")
        return VLA0Model(vlm, processor, policy_config(s, "qwen2.5-vl-3b-shapes"))
    folder = s.work / "base-train"  # the tiny model check 1 trained from, if it got that far
    if not (folder / "config.json").is_file():
        folder = base_model(s, folder, 0)
    return VLA0Model.from_pretrained(str(folder), policy_config(s, str(folder)))


def observation(rng: np.random.Generator, side: int) -> dict:
    return {"images": {c: rng.integers(0, 256, (side, side, 3), dtype=np.uint8) for c in CAMERAS},
            "instruction": INSTRUCTION}  # fmt: skip


def dataset(folder: Path, s: Setup, episodes: int, length: int) -> Path:
    from lerobot_utils import make_dataset

    return make_dataset(folder, episodes=episodes, length=length, cameras=CAMERAS, dims=DIMS, side=s.side)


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
    model = base_model(s, s.work / "base-train", s.train_layers)
    data = dataset(s.work / "data", s, episodes=2, length=s.batch * 2)
    run = s.work / "run-resume"
    rc, first_s, output = torchrun_train(train_flags(s, model, data, run, s.steps), s.work / "train-1.log")
    if rc:
        return {"ok": False, "why": failed_run("the first run", rc, output, s.work / "train-1.log")}
    checkpoint = run / "checkpoints" / f"step_{s.steps:06d}"
    if not checkpoint.is_dir():
        return {"ok": False, "why": f"no checkpoint {checkpoint} after {s.steps} steps"}
    rc, second_s, output = torchrun_train(["--resume", "--out", str(run), "--steps", str(2 * s.steps)],
                                          s.work / "train-2.log")  # fmt: skip
    if rc:
        return {"ok": False, "why": failed_run("the resume", rc, output, s.work / "train-2.log")}
    losses = logged_losses(run)
    resumed = f"at step {s.steps}" in output
    finite = sorted(losses) == list(range(1, 2 * s.steps + 1)) and all(math.isfinite(v) for v in losses.values())
    ok = resumed and finite and (run / "checkpoints" / f"step_{2 * s.steps:06d}").is_dir()
    why = "" if ok else (f"resumed at step {s.steps}: {resumed}; losses of steps 1..{2 * s.steps} all logged and "
                         f"finite: {finite} ({losses})")  # fmt: skip
    shutil.rmtree(run, ignore_errors=True)  # checkpoints with AdamW state: GBs
    return {"ok": ok, "why": why, "first_run_s": round(first_s, 1), "resume_run_s": round(second_s, 1),
            "losses": [round(losses[k], 4) for k in sorted(losses)]}  # fmt: skip


def check_fsdp(s: Setup) -> dict:
    model = s.work / "base-train"  # built by check 1
    if not (model / "config.json").is_file():
        model = base_model(s, model, s.train_layers)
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
    rc, seconds, output = torchrun_train(flags, s.work / "train-fsdp.log")
    if rc:
        return {"ok": False, "why": failed_run("the FSDP run", rc, output, s.work / "train-fsdp.log")}
    losses = [v for _, v in sorted(logged_losses(run).items())]
    ok = len(losses) == steps and all(map(math.isfinite, losses)) and np.mean(losses[-2:]) < 0.8 * losses[0]
    shutil.rmtree(run, ignore_errors=True)
    return {"ok": bool(ok), "why": "" if ok else f"the loss did not fall by 20%: {losses}", "run_s": round(seconds, 1),
            "losses": [round(v, 4) for v in losses]}  # fmt: skip


# -- in-process checks ---------------------------------------------------------------------
def check_memory(s: Setup, model) -> dict:
    """One loss + backward at the training batch, gradient checkpointing off then on."""
    rng = np.random.default_rng(0)
    samples = [{**observation(rng, s.side), "actions": rng.uniform(-1, 1, (s.horizon, DIMS))} for _ in range(s.batch)]
    batch = model.collate([model.encode(x, train=True, rng=rng) for x in samples])
    vlm = model.vlm
    vlm.train()
    out = {"batch": s.batch, "tokens_per_sample": int(batch["input_ids"].shape[1])}
    losses = []
    for checkpointing in (False, True):
        if checkpointing:  # as vla0 train turns it on (newer transformers name it activation_checkpointing)
            enable = getattr(vlm, "activation_checkpointing_enable", None)
            if enable is not None:
                enable(activation_checkpointing_kwargs={"use_reentrant": False})
            else:
                vlm.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
        if s.device == "cuda":
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
            before = torch.cuda.memory_allocated()
        loss = model.loss(batch)
        loss.backward()
        losses.append(loss.item())
        if s.device == "cuda":
            key = "with_checkpointing" if checkpointing else "without_checkpointing"
            out[f"peak_gib_{key}"] = round(torch.cuda.max_memory_allocated() / GIB, 2)
            out[f"step_gib_{key}"] = round((torch.cuda.max_memory_allocated() - before) / GIB, 2)
        vlm.zero_grad(set_to_none=True)
    (getattr(vlm, "activation_checkpointing_disable", None) or vlm.gradient_checkpointing_disable)()
    vlm.eval()
    same = math.isclose(losses[0], losses[1], rel_tol=1e-2)  # checkpointing recomputes, it changes no number
    out.update(ok=same and all(map(math.isfinite, losses)), losses=[round(v, 4) for v in losses])
    out["why"] = "" if out["ok"] else f"the loss with and without checkpointing differs: {losses}"
    if s.device == "cuda":  # what `vla0 train` adds: float32 weights with bf16 autocast, AdamW's two moments
        params = sum(p.numel() for p in vlm.parameters())
        out["vla0_train_adds_gib"] = round(params * (4 + 4 + 8 - 2 - 2) / GIB, 1)
    else:
        out["skipped_figures"] = "peak memory needs CUDA (torch.cuda.max_memory_allocated); both steps ran"
    return out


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
        row = {"ms_per_chunk": round(float(np.median(times)), 1), "forwards_per_chunk": round(policy.forward_passes / n, 1),
               "generated_tokens_per_chunk": round(policy.generated_tokens / n, 1)}  # fmt: skip
        if s.device == "cuda":
            row["syncs_per_chunk"] = count_syncs(policy, stream[:3], steps, sync)
        ok &= all(map(math.isfinite, times))
        out[name] = row
    if s.device != "cuda":
        out["skipped_figures"] = "syncs per chunk need CUDA (torch.cuda.set_sync_debug_mode)"
    return {"ok": ok, "why": "" if ok else "a chunk took no finite time", **out}


def count_syncs(policy, observations: list[dict], steps: int | None, sync) -> float:
    """Host-device syncs per chunk: torch warns once per synchronizing CUDA call in "warn" mode."""
    decode_stream(policy, observations[:1], steps, sync)  # warm: lazy initialisations sync once
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        torch.cuda.set_sync_debug_mode("warn")
        try:
            policy.reset()
            for obs in observations:
                policy.predict_chunk(obs, steps=steps)
        finally:
            torch.cuda.set_sync_debug_mode("default")
    syncs = [w for w in caught if "synchroniz" in str(w.message)]
    return round(len(syncs) / len(observations), 1)


# -- the run -------------------------------------------------------------------------------
CHECKS = (("1. torchrun training, checkpoint, resume", "torchrun_resume"), ("2. FSDP on one process", "fsdp"),
          ("3. peak memory, gradient checkpointing off / on", "memory"), ("4-5. decoding latency and syncs", "decoding"))  # fmt: skip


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
    hidden = {"ok", "why", "skipped", "traceback", "skipped_figures"}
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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", choices=["cuda", "cpu"], default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--layers", type=int, default=36, help="text layers of the in-process 3B model (published: 36)")
    ap.add_argument("--train-layers", type=int, default=4, help="text layers of the torchrun training runs' model")
    ap.add_argument("--steps", type=int, default=0, help="steps before the checkpoint (default: 3 on CUDA, 2 on CPU)")
    ap.add_argument("--chunks", type=int, default=0, help="timed chunks per decoding (default: 5 on CUDA, 3 on CPU)")
    ap.add_argument("--json", default="gpu_check.json", help="where the results go")
    ap.add_argument("--work", default=None, help="folder for models, data and runs (default: a temporary one, removed)")
    args = ap.parse_args(argv)
    if args.device == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda: torch sees no CUDA device here; run with --device cpu")
    s = setup_for(args)
    if s.device == "cpu":
        torch.set_num_threads(1)
    tmp = None if args.work else tempfile.mkdtemp(prefix="vla0-gpu-check-")
    s.work = Path(args.work or tmp)
    s.work.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    results = {}
    try:
        for title, key in CHECKS[:2]:
            print(f"{title} ...", flush=True)
            results[key] = run_check(globals()[f"check_{key}"], s)
        print("building the in-process model ...", flush=True)
        model = in_process_model(s)
        for title, key in CHECKS[2:]:
            print(f"{title} ...", flush=True)
            results[key] = run_check(globals()[f"check_{key}"], s, model)
    finally:
        if tmp:
            shutil.rmtree(tmp, ignore_errors=True)
    record = {"machine": machine(s.device), "device": s.device, "seconds": round(time.perf_counter() - started, 1),
              "model": ("Qwen2.5-VL-3B shapes, random weights, bf16: "
                        f"{s.layers} text layers in process, {s.train_layers} in the training runs"
                        if s.device == "cuda" else "vla0.testing.tiny (vocabulary 512), float32"),
              "policy": f"two {s.side}px cameras tiled at {s.size}, H {s.horizon}, D {DIMS}, B {s.bins}, batch {s.batch}",
              "checks": results}  # fmt: skip
    Path(args.json).write_text(json.dumps(record, indent=2))
    print(f"\n{record['machine']}; {record['model']}; {record['policy']}; {record['seconds']} s\n")
    print("| check | result | figures |\n|---|---|---|")
    for title, key in CHECKS:
        print(f"| {title} | {status(results[key])} | {figures(results[key])} |")
    print(f"\nwritten to {args.json}")
    for key, result in results.items():
        if status(result) == "FAILED" and "traceback" in result:
            print(f"\n{key}:\n{result['traceback']}", file=sys.stderr)
    return 1 if any(status(r) == "FAILED" for r in results.values()) else 0


if __name__ == "__main__":
    sys.exit(main())
