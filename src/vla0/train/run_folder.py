"""The run folder itself: ``--out`` must be a folder, ``run_config.json`` (the saved configuration
and process count), ``resume_point`` (the checkpoint a run continues from, after the checks that
keep a resume exact), the metrics dropped past a resumed step, and ``check_shared_folder``, which
refuses at start a rank that does not see rank 0's run folder (or finds another last checkpoint).

The checkpoints inside it (``checkpoints/step_NNNNNN``: writing, finding, pruning, the training
state, FSDP and LoRA): ``vla0.train.checkpoints``, whose names are importable from here too. It
knows nothing of datasets or of the training loop.
"""

from __future__ import annotations

import json
import secrets
from pathlib import Path

import torch

from vla0.errors import UserError
from vla0.storage.folders import not_a_folder
from vla0.storage.records import read_record, write_atomic
from vla0.train.checkpoints import (  # noqa: F401  (re-exported: the names of the checkpoints' module)
    ADAPTERS,
    STATE_DIR,
    TRAINER_STATE,
    checkpoint_dir,
    keep_weights_out_of_state,
    last_checkpoint,
    load_adapters,
    load_training_state,
    merged_on_cpu,
    save_checkpoint,
    save_training_state,
)

SHARED_PROBE = ".vla0.shared"  # written by rank 0 at start, read back by every rank
RUN_CONFIG = "run_config.json"
PROCESSES = "processes"  # run_config.json's record of the process count beside the configuration


def check_out_folder(out: Path) -> None:
    """``out`` can hold a run: neither it nor a folder above it is a file (one line, before anything loads)."""
    where = not_a_folder(out)
    if where is not None:
        raise UserError(
            f"--out {out} {where}, not a folder: give a folder for the run (a new one, or a run's to --resume it)"
        )


def read_run_config(out: Path) -> tuple[dict, int | None]:
    """(the configuration saved in ``out/run_config.json``, the process count it recorded: None where it
    records none)."""
    saved = read_record(Path(out) / RUN_CONFIG, fix="the run folder is damaged")
    if saved is None:
        raise UserError(f"{Path(out) / RUN_CONFIG} does not exist: {out} holds no run")
    return saved, saved.pop(PROCESSES, None)


def check_run_folder(out: Path, resume: bool, config_needed: bool = False) -> None:
    """What ``out`` must be before anything loads or the lock creates it: not a file, and, to
    ``resume``, holding a run (a ``run_config.json`` or a checkpoint: a mistyped ``--out`` is an error;
    with ``config_needed``, as ``vla0 train --resume`` continues the run's own configuration, the
    ``run_config.json``)."""
    check_out_folder(out)
    if not resume or (out / RUN_CONFIG).is_file():
        return
    if config_needed:
        why = f"{out / RUN_CONFIG} does not exist"
    elif last_checkpoint(out) is None:
        why = f"no {RUN_CONFIG}, no checkpoint"
    else:
        return
    raise UserError(
        f"--resume: {out} holds no run to continue ({why}); check --out, or drop --resume to start a new run there"
    )


def resume_point(out: Path, resume: bool, processes: int) -> Path | None:
    """The checkpoint a run in ``out`` continues from (None: it starts at step 0), after the checks
    that keep a resume exact: ``resume`` needs a run there, and the run's process count.

    The process count is part of the run: the global batch, the sampler's epoch positions, the step
    count of ``--epochs`` and a ``scale_lr_by_world`` lr all depend on it, so a checkpoint is only
    continued by as many processes as wrote it.
    """
    check_run_folder(out, resume)
    last = last_checkpoint(out)
    has_config = (out / RUN_CONFIG).is_file()
    if not resume:
        if has_config and last is not None:
            raise UserError(f"{out} already holds a run; pass --resume to continue it, or choose another --out")
        return None
    recorded = read_run_config(out)[1] if has_config else None
    if last is not None and recorded is not None and recorded != processes:
        raise UserError(
            f"--resume: the run in {out} trained on {recorded} process(es), this launch has {processes}; "
            f"the data order, the global batch and the --epochs step count depend on it: resume it with "
            f"{recorded} process(es), or start a new run"
        )
    return last


def check_shared_folder(accelerator, out: Path) -> None:
    """Refuse, on every rank, a run whose ranks do not all see rank 0's run folder and its last checkpoint.

    Rank 0 writes a random number into ``out``; after a barrier every rank reads it back. A rank on
    a node whose ``out`` is a local folder would write its RNG states into an orphan of its own and,
    on resume, could find another last checkpoint than rank 0 (and the job would hang).
    """
    if accelerator.num_processes == 1:
        return
    probe = out / SHARED_PROBE
    if accelerator.is_main_process:
        out.mkdir(parents=True, exist_ok=True)
        probe.write_text(str(secrets.randbits(62)))
    accelerator.wait_for_everyone()
    try:
        seen = int(probe.read_text())
    except (OSError, ValueError):
        seen = -1
    last = last_checkpoint(out)
    step = int(last.name[5:]) if last is not None else -1
    views = accelerator.gather(torch.tensor([[seen, step]], device=accelerator.device)).cpu().tolist()  # [world, 2]
    if accelerator.is_main_process:
        probe.unlink(missing_ok=True)  # every rank has read it: the gather above waited for them all
    blind = [rank for rank, (s, _) in enumerate(views) if s != views[0][0]]
    if blind:
        raise UserError(
            f"process(es) {blind} do not see the run folder {out} that rank 0 writes: put --train.out "
            "on a filesystem that every node mounts at the same path"
        )
    steps = sorted({s for _, s in views})
    if len(steps) > 1:
        found = ", ".join(f"step {s}" if s >= 0 else "none" for s in steps)
        raise UserError(
            f"the processes find different last checkpoints in {checkpoint_dir(out)} ({found}): the "
            "filesystem shows them different files; wait for it to settle, then resume"
        )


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
    write_atomic(path, "".join(keep))
