"""A run's checkpoints: write one (weights once, atomically, a full disk reported), find the
last complete one, prune old ones; the training state beside the weights (``save_training_state``
/ ``load_training_state``, the FSDP weights kept out of it) and, for LoRA, the adapters.

A checkpoint ``checkpoints/step_NNNNNN`` is a complete policy (weights, processor,
``vla0_config.json``) plus ``training_state/``: optimizer, scheduler, RNG states and step,
and for LoRA the adapter weights (the root holds merged weights, which cannot be resumed).
With several processes (nodes), every rank writes its RNG state into rank 0's folder, and
every collective here carries a tensor on ``accelerator.device`` (NCCL has no CPU tensors).
The run folder around them (its configuration, the cross-rank checks, the resume point):
``vla0.train.run_folder``. It knows nothing of datasets or of the training loop.
"""

from __future__ import annotations

import contextlib
import dis
import errno
import inspect
import json
import os
import shutil
import sys
from pathlib import Path

import torch

from vla0.errors import UserError, one_line
from vla0.train.fsdp import is_fsdp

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
    done = [
        (int(p.name[5:]), p)
        for p in ckpts.glob("step_*")
        if p.name[5:].isdigit() and (p / STATE_DIR / TRAINER_STATE).is_file()
    ]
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


def save_checkpoint(accelerator, module, model, out: Path, step: int, keep_last: int, lora: bool,
                    base_model: str | None = None) -> None:  # fmt: skip
    """Write checkpoints/step_NNNNNN: the policy at its root, training_state/ beside it.

    Each weight is stored once: the root holds the policy's weights (merged, for LoRA, onto a CPU
    copy of ``base_model``, the model the run started from), which a full fine-tune resumes from;
    training_state holds the optimizer, scheduler, RNG and data position (and, for LoRA, the
    adapters). Every rank first agrees, in one collective, that the folder can be written, before
    any of the collectives FSDP's optimizer state needs (a rank that skipped them would hang the
    others). Any failure (a full disk, a folder a rank cannot see, an exception while writing)
    removes the partial folder, leaves ``last`` on the previous checkpoint and ends every rank
    with one line naming the process that failed and why.
    """
    if lora and base_model is None:
        raise ValueError("save_checkpoint(lora=True) needs base_model: the folder or hub id the run started from")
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
    if error is None and not tmp.is_dir():  # save_state would make a local orphan of its own there
        error = OSError(errno.ENOENT, "cannot see the folder rank 0 made (is --out on a filesystem every node mounts?)")
    _refuse_if_any(accelerator, error, tmp, out)  # before any collective of the writing itself
    try:
        state_dict = accelerator.get_state_dict(module)  # the prepared module: FSDP gathers the full weights
        save_training_state(accelerator, tmp / STATE_DIR)  # optimizer, scheduler, RNG states (all ranks)
        if main:
            _write_policy(model, state_dict, tmp, lora, base_model)
            (tmp / STATE_DIR / TRAINER_STATE).write_text(json.dumps({"step": step}))
    except Exception as e:  # noqa: BLE001  (whatever it is, every rank must hear of it: none may die alone)
        error = e
    _refuse_if_any(accelerator, error, tmp, out)
    if main:
        _publish(tmp, final)
        _prune(out, keep_last)
    accelerator.wait_for_everyone()


def _refuse_if_any(accelerator, error: BaseException | None, tmp: Path, out: Path) -> None:
    """Every rank learns, in one collective, which ranks failed; if any did, each raises one line: its
    own cause where it failed, the failed processes' numbers where it did not."""
    failed = _failed_ranks(accelerator, error is not None)
    if not failed:
        return
    if accelerator.is_main_process:
        shutil.rmtree(tmp, ignore_errors=True)
    kept = last_checkpoint(out)
    intact = f"the last checkpoint {kept} is intact" if kept else "no earlier checkpoint exists"
    if error is None:
        why = f"process(es) {failed} failed to write their part (their own line says why)"
        fix = "then --resume"
    elif isinstance(error, OSError):
        why = f"process {accelerator.process_index}: {error.strerror or error}"
        fix = "free space or fix the folder, then --resume"
    else:
        why = f"process {accelerator.process_index}: {type(error).__name__}: {one_line(error)}"
        fix = "then --resume; please report this line"
    raise UserError(f"cannot write the checkpoint {tmp}: {why}; {intact} ({fix})") from error


def _failed_ranks(accelerator, flag: bool) -> list[int]:
    """The processes that raised ``flag``: one gather of a tensor on the accelerator's device (NCCL has
    no CPU tensors)."""
    flags = accelerator.gather(torch.tensor([int(flag)], device=accelerator.device))
    return [rank for rank, f in enumerate(flags.reshape(-1).tolist()) if f]


def keep_weights_out_of_state(accelerator) -> None:
    """``accelerator.save_state`` / ``load_state`` leave the model weights out: the checkpoint's root
    holds them, and a full fine-tune resumes from there. Hooks drop them for DDP and one process;
    under FSDP ``save_training_state`` / ``load_training_state`` skip them as well (checked here, at
    the start of a run: ``check_fsdp_skip``)."""
    if is_fsdp(accelerator):
        check_fsdp_skip()
    accelerator.register_save_state_pre_hook(lambda models, weights, folder: weights.clear())
    accelerator.register_load_state_pre_hook(lambda models, folder: models.clear())


def save_training_state(accelerator, folder: Path) -> None:
    """``accelerator.save_state`` without the model's weights (the checkpoint's root holds them)."""
    with _without_fsdp_weights(accelerator):
        accelerator.save_state(str(folder))


def load_training_state(accelerator, folder: Path) -> None:
    """``accelerator.load_state`` of a ``save_training_state`` folder (the weights are loaded already)."""
    with _without_fsdp_weights(accelerator):
        accelerator.load_state(str(folder))


# Under FSDP, Accelerate's save_state writes the full weights to ``pytorch_model_fsdp.bin`` whatever
# the pre-save hooks leave in their list (FSDP models never enter it), and load_state reads them
# back: a third copy of the model in every checkpoint. Accelerate has no documented way to leave
# them out (no flag, no hook: save_state calls ``save_fsdp_model`` for every prepared model), so
# for the call vla0 replaces the two functions in the module save_state and load_state read them
# from. That is checked against the releases in ACCELERATE_RANGE (pyproject.toml pins it), and
# ``check_fsdp_skip`` refuses, in one line, an Accelerate where it would no longer take effect.
ACCELERATE_RANGE = ">=1.6,<1.17"
FSDP_SKIPPED = (("save_state", "save_fsdp_model"), ("load_state", "load_fsdp_model"))


def check_fsdp_skip(accelerate_module=None) -> None:
    """Refuse (a ``UserError``) an Accelerate whose ``Accelerator.save_state`` / ``load_state`` no longer
    call ``save_fsdp_model`` / ``load_fsdp_model`` as globals of ``accelerate.accelerator`` (the module
    ``_without_fsdp_weights`` replaces them in): the weights would go into ``training_state/`` again."""
    if accelerate_module is None:
        from accelerate import accelerator as accelerate_module
    moved = []
    for method, name in FSDP_SKIPPED:
        function = inspect.unwrap(getattr(accelerate_module.Accelerator, method))
        calls = any(i.opname == "LOAD_GLOBAL" and i.argval == name for i in dis.get_instructions(function))
        if not (hasattr(accelerate_module, name) and calls and function.__globals__ is vars(accelerate_module)):
            moved.append(f"Accelerator.{method} no longer calls {accelerate_module.__name__}.{name}")
    if moved:
        version = getattr(sys.modules.get("accelerate"), "__version__", "?")
        raise UserError(
            f"accelerate {version}: {'; '.join(moved)}, which vla0 replaces under FSDP to keep the weights out of "
            f"training_state/; install a tested release (pip install 'accelerate{ACCELERATE_RANGE}') or adapt "
            "vla0.train.checkpoints to it"
        )


@contextlib.contextmanager
def _without_fsdp_weights(accelerator):
    """Accelerate's FSDP model save and load skipped for the call (the comment above says why)."""
    if not is_fsdp(accelerator):
        yield
        return
    from accelerate import accelerator as accelerate_module

    check_fsdp_skip(accelerate_module)
    saved = accelerate_module.save_fsdp_model, accelerate_module.load_fsdp_model
    accelerate_module.save_fsdp_model = accelerate_module.load_fsdp_model = _skip
    try:
        yield
    finally:
        accelerate_module.save_fsdp_model, accelerate_module.load_fsdp_model = saved


def _skip(*args, **kwargs) -> None:
    return None


def _write_policy(model, state_dict: dict, folder: Path, lora: bool, base_model: str | None) -> None:
    """The policy at ``folder``'s root from the gathered full state dict (named as the loss module's own,
    whatever wraps it): never from the live module, whose inner blocks FSDP still wraps."""
    from safetensors.torch import save_file

    prefix = "vlm."
    weights = {k[len(prefix) :]: v for k, v in state_dict.items() if k.startswith(prefix)}
    if lora:  # the policy holds merged weights; the adapters (what resume needs) go to training_state
        adapters = {k: v.detach().cpu().contiguous() for k, v in state_dict.items() if ".lora_" in k}
        if not adapters:
            raise RuntimeError("the gathered state dict holds no LoRA weights (no '.lora_' key)")
        save_file(adapters, str(folder / STATE_DIR / ADAPTERS))
        vlm = merged_on_cpu(base_model, model.config, state_dict)
        weights = None
    else:
        vlm = model.vlm  # its config and save logic; the weights are the state dict's
        weights = stored_once(vlm, weights)
    vlm.save_pretrained(folder, state_dict=weights)
    model.processor.save_pretrained(folder)
    model.config.save(folder)


def stored_once(vlm, weights: dict) -> dict:
    """``weights`` without the names the model ties to another (Qwen's ``lm_head.weight`` is its input
    embedding): a gathered state dict holds a copy under each name, which transformers' save keeps
    apart (it dedupes by storage), so the 151,936 x 2,048 table would be stored twice. Loading ties
    them again."""
    tied = getattr(vlm, "get_expanded_tied_weights_keys", lambda: {})() or {}
    drop = {name for name, source in tied.items() if source in weights and name in weights}
    return {k: v for k, v in weights.items() if k not in drop}


def merged_on_cpu(base_model: str, config, state_dict: dict):
    """The LoRA policy merged on the CPU: ``base_model`` loaded there in float32, the adapters of the
    state dict's rank added (``add_lora``) and the state dict loaded, then merged. Never a second
    model on the GPU, where the small cards LoRA is for have no room for one."""
    from vla0.model.vlm import VLA0Model
    from vla0.train.lora import add_lora

    rank = next(v.shape[0] for k, v in state_dict.items() if ".lora_A." in k)
    copy = VLA0Model.from_pretrained(str(base_model), config, dtype=torch.float32, device="cpu")
    copy.vlm = copy.loss_module.vlm = add_lora(copy.vlm, rank)
    copy.loss_module.load_state_dict({k: v.detach().to("cpu") for k, v in state_dict.items()})
    return copy.vlm.merge_and_unload()


def load_adapters(loss_module, path: Path) -> None:
    from safetensors.torch import load_file

    if not path.is_file():
        raise UserError(f"{path} is missing: this checkpoint cannot resume LoRA training (was it a LoRA run?)")
    state = load_file(str(path))
    wanted = {n for n, p in loss_module.named_parameters() if p.requires_grad}
    if set(state) != wanted:
        raise UserError(f"the adapters in {path} do not match this model's LoRA layers (--train.lora-rank changed?)")
    loss_module.load_state_dict(state, strict=False)
