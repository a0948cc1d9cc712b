"""What a resumed run may change, for ``train(cfg, resume=True)`` and ``vla0 train --resume`` alike.

A resume continues the run in ``cfg.train.out`` with its own configuration (its ``run_config.json``):
the configuration given may change only the budget and the cadence (``RESUME_MAY_CHANGE``: how long
it trains and how often it logs, saves and validates), never what it learns from or how (the data,
the policy, the optimisation). ``resume_config`` refuses any other change in one line naming the
fields, and returns the run's configuration with the new budget and cadence. The process count is
checked later, once the launch is known (``vla0.train.run_folder.resume_point``).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from vla0.config import from_dict
from vla0.errors import UserError
from vla0.train.config import RunConfig
from vla0.train.run_folder import RUN_CONFIG, read_run_config

RESUME_MAY_CHANGE = {
    "train.out", "train.steps", "train.epochs", "train.log_every", "train.save_every", "train.keep_last",
    "train.val_every", "train.val_samples", "train.threads", "train.tensorboard", "train.wandb",
    "train.record_samples", "train.gradient_checkpointing", "data.num_workers",
}  # fmt: skip
# gradient_checkpointing recomputes the same activations (memory, not results): a resumed run may turn it
# on to fit, and a run made before the libero preset turned it on resumes under the preset.
# Left empty by the presets and filled in by `train` (from the dataset or the built base model): an
# empty value there is not a change, unless it was given (`given`: a flag typed on the command line).
RESOLVED_BY_TRAIN = {
    "policy.model", "policy.images.cameras", "policy.images.camera_shape", "policy.action.low",
    "policy.action.high", "policy.prompt.state_low", "policy.prompt.state_high",
}  # fmt: skip


def flatten(d: dict, prefix: str = "") -> dict:
    """A nested dict as {dotted path: leaf value}."""
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def saved_config(out: Path) -> RunConfig | None:
    """The configuration the run in ``out`` was trained with (None: ``out`` has no ``run_config.json``)."""
    if not (Path(out) / RUN_CONFIG).is_file():
        return None
    return from_dict(RunConfig, read_run_config(Path(out))[0])


def changes(saved: RunConfig, cfg: RunConfig, given: set[str] | frozenset[str] = frozenset()) -> list[str]:
    """``path (old -> new)`` for each field ``cfg`` changes that a resume may not."""
    before, after = flatten(dataclasses.asdict(saved)), flatten(dataclasses.asdict(cfg))
    changed = []
    for path, old in before.items():
        new = after.get(path)
        if path in RESUME_MAY_CHANGE or new == old:
            continue
        if path in RESOLVED_BY_TRAIN and path not in given and new in (None, "", []):
            continue
        changed.append(f"{path} ({old!r} -> {new!r})")
    return changed


def check_unchanged(saved: RunConfig, cfg: RunConfig, out: Path, given: set[str] | frozenset[str] = frozenset(),
                    what: str = "the flags") -> None:  # fmt: skip
    """Refuse, in one line naming the fields, a ``cfg`` that changes more of the run in ``out`` than its
    budget and cadence (``what``: how the message names where ``cfg`` came from)."""
    changed = changes(saved, cfg, given)
    if changed:
        raise UserError(f"--resume continues {out} with its own configuration, but {what} change "
                        f"{'; '.join(changed)}; only the budget and cadence may change (steps/epochs, logging, "
                        "saving, validation, threads, keep_last): drop them, or start a new run")  # fmt: skip


def resume_config(cfg: RunConfig) -> RunConfig:
    """The configuration a resume of ``cfg.train.out`` trains with: the run's own, with the budget and
    cadence of ``cfg``; a change to anything else is refused (``check_unchanged``). A run folder without
    ``run_config.json`` (a run that only left checkpoints) resumes with ``cfg`` as it is."""
    out = Path(cfg.train.out)
    saved = saved_config(out)
    if saved is None:
        return cfg
    check_unchanged(saved, cfg, out)
    sections: dict[str, dict] = {}
    for path in sorted(RESUME_MAY_CHANGE):
        section, name = path.split(".")
        sections.setdefault(section, {})[name] = getattr(getattr(cfg, section), name)
    # replace() builds each section anew: its checks (__post_init__) see the new budget with the rest
    return dataclasses.replace(saved, **{s: dataclasses.replace(getattr(saved, s), **v) for s, v in sections.items()})
