"""The run folder's checkpoints: write one (weights once, atomically, a full disk reported),
find the last complete one, prune old ones, and drop metrics past a resumed step.

A checkpoint ``checkpoints/step_NNNNNN`` is a complete policy (weights, processor,
``vla0_config.json``) plus ``training_state/``: optimizer, scheduler, RNG states and step,
and for LoRA the adapter weights (the root holds merged weights, which cannot be resumed).
It knows nothing of datasets or of the training loop.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import torch

from vla0.errors import UserError

STATE_DIR = "training_state"
TRAINER_STATE = "trainer_state.json"
ADAPTERS = "adapters.safetensors"  # LoRA runs: the trainable adapter weights, for resume


def checkpoint_dir(out: Path) -> Path:
    return out / "checkpoints"


def last_checkpoint(out: Path) -> Path | None:
    """The newest complete checkpoint: the highest ``step_N`` holding its trainer state. Not the
    ``last`` link alone: a kill between renaming a checkpoint into place and repointing ``last``
    leaves the link one checkpoint behind (or missing) while the new one is whole."""
    ckpts = checkpoint_dir(out)
    if not ckpts.is_dir():
        return None
    done = [(int(p.name[5:]), p) for p in ckpts.glob("step_*")
            if p.name[5:].isdigit() and (p / STATE_DIR / TRAINER_STATE).is_file()]  # fmt: skip
    return max(done)[1].resolve() if done else None


def _publish(tmp: Path, final: Path) -> None:
    """Rename a fully written checkpoint into place, then repoint ``last`` atomically."""
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    link = final.parent / "last"
    tmp_link = final.parent / ".last.tmp"
    if tmp_link.is_symlink() or tmp_link.exists():
        tmp_link.unlink()
    tmp_link.symlink_to(final.name)
    os.replace(tmp_link, link)


def _prune(out: Path, keep: int) -> None:
    if keep <= 0:
        return
    steps = sorted(p for p in checkpoint_dir(out).glob("step_*") if p.is_dir())
    current = last_checkpoint(out)
    for p in steps[:-keep]:
        if current is None or p.resolve() != current:
            shutil.rmtree(p, ignore_errors=True)


def save_checkpoint(accelerator, module, model, out: Path, step: int, keep_last: int, lora: bool) -> None:
    """Write checkpoints/step_NNNNNN: the policy at its root, training_state/ beside it.

    Each weight is stored once: the root holds the policy's weights (merged, for LoRA), which a
    full fine-tune resumes from; training_state holds the optimizer, scheduler, RNG and data
    position (and, for LoRA, the adapters). A failed write (a full disk) removes the partial
    folder and leaves ``last`` on the previous checkpoint.
    """
    ckpts = checkpoint_dir(out)
    final = ckpts / f"step_{step:06d}"
    tmp = ckpts / f".tmp-step_{step:06d}"
    main = accelerator.is_main_process
    error = None
    try:
        if main:
            if tmp.exists():
                shutil.rmtree(tmp)
            tmp.mkdir(parents=True)
    except OSError as e:
        error = e
    accelerator.wait_for_everyone()
    state_dict = accelerator.get_state_dict(module)  # the prepared module: FSDP gathers the full weights
    if error is None:
        try:
            accelerator.save_state(str(tmp / STATE_DIR))  # optimizer, scheduler, RNG states (all ranks)
            if main:
                _write_policy(accelerator, module, model, state_dict, tmp, lora)
                (tmp / STATE_DIR / TRAINER_STATE).write_text(json.dumps({"step": step}))
        except OSError as e:
            error = e
    failed = accelerator.reduce(torch.tensor([0 if error is None else 1]), reduction="sum").item()
    if failed:
        if main:
            shutil.rmtree(tmp, ignore_errors=True)
        kept = last_checkpoint(out)
        intact = f"the last checkpoint {kept} is intact" if kept else "no earlier checkpoint exists"
        why = (error.strerror or str(error)) if error is not None else "another process failed to write its part"
        raise UserError(f"cannot write the checkpoint {tmp}: {why}; {intact} (free space, then --resume)")
    if main:
        _publish(tmp, final)
        _prune(out, keep_last)
    accelerator.wait_for_everyone()


def _write_policy(accelerator, module, model, state_dict: dict, folder: Path, lora: bool) -> None:
    from safetensors.torch import save_file

    vlm = accelerator.unwrap_model(module).vlm
    prefix = "vlm."
    weights = {k[len(prefix) :]: v for k, v in state_dict.items() if k.startswith(prefix)}
    if lora:  # the policy holds merged weights; the adapters (what resume needs) go to training_state
        import copy

        trainable = {n for n, p in accelerator.unwrap_model(module).named_parameters() if p.requires_grad}
        adapters = {k: v.detach().cpu().contiguous() for k, v in state_dict.items() if k in trainable}
        save_file(adapters, str(folder / STATE_DIR / ADAPTERS))
        vlm = copy.deepcopy(vlm).merge_and_unload()
        weights = None
    vlm.save_pretrained(folder, state_dict=weights)
    model.processor.save_pretrained(folder)
    model.config.save(folder)


def load_adapters(loss_module, path: Path) -> None:
    from safetensors.torch import load_file

    if not path.is_file():
        raise UserError(f"{path} is missing: this checkpoint cannot resume LoRA training (was it a LoRA run?)")
    state = load_file(str(path))
    wanted = {n for n, p in loss_module.named_parameters() if p.requires_grad}
    if set(state) != wanted:
        raise UserError(f"the adapters in {path} do not match this model's LoRA layers (--train.lora-rank changed?)")
    loss_module.load_state_dict(state, strict=False)


def truncate_metrics(path: Path, step: int) -> None:
    """Drop the rows past ``step`` (and a line cut short by a kill) so no step is logged twice."""
    if not path.is_file():
        return
    keep = []
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except ValueError:
            continue
        if row.get("step", 0) <= step:
            keep.append(line + "\n")
    tmp = path.with_suffix(".tmp")
    tmp.write_text("".join(keep))
    os.replace(tmp, path)
