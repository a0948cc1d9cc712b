"""The paper's ablation table (Table 2) in one command: every variant x training seed,
trained and evaluated by the existing ``vla0 train`` and ``vla0 eval`` commands.

A variant is a set of flags, never a code path: ``train`` flags are appended to the base
``vla0 train`` command line of the benchmark, ``eval`` flags to its ``vla0 eval`` one.
Variants with the same training flags share one trained model per seed (``no-ensemble``
is the ``full`` model evaluated without ensembling, as in the paper).

Layout of ``--out DIR``::

    ablate.json            the settings that made the folder (another setting is refused)
    base-model/  demos/    the tiny base model and the demonstrations, made once (Meta-World)
    runs/<training>-seed<k>/    one `vla0 train --out` folder per training and seed
    evals/<variant>-seed<k>/    one `vla0 eval --out` folder per variant and seed
    logs/                  the output of every command; commands.txt lists them
    ablations.md / .json / .png

A killed driver started again re-runs nothing that finished: a training that reached its
last step is reused, a half-trained one resumes from its checkpoint (``vla0 train
--resume``), an evaluation resumes from its episode log.

The variants live in ``vla0.experiments.ablate_variants``, the jobs that run the commands in
``vla0.experiments.ablate_jobs``, the statistics in ``vla0.experiments.ablate_stats`` and the table in
``vla0.experiments.ablate_report``.
"""

from __future__ import annotations

import dataclasses
import shlex
import time
from dataclasses import dataclass, field
from pathlib import Path

from vla0.config import check_bins
from vla0.errors import UserError, check_choice, check_flags
from vla0.experiments.ablate_jobs import Job, log_line, plan, run_command, run_jobs, vla0_command
from vla0.experiments.ablate_report import write_report
from vla0.experiments.ablate_variants import GOAL_BLIND, VARIANTS, Variant, parse_variants
from vla0.recipe.ensemble import check_execute_steps
from vla0.storage import folders

SETTINGS_FILE = "ablate.json"


def claim(out: Path, settings: dict, create: bool = True) -> None:
    """``out`` belongs to these settings: a folder made with others is refused, naming the field.
    ``create=False``: the folder must already hold an ablation (for ``--report-only``)."""

    def refuse(old: dict, changed: list[str]) -> str:
        key = sorted(changed)[0]
        return f"{out} holds an ablation with other settings: {key} {old.get(key)!r} -> {settings.get(key)!r}; use another --out"

    missing = None if create else f"{out} holds no ablation ({SETTINGS_FILE} is missing); run it without --report-only first"
    folders.claim(out, settings, SETTINGS_FILE, refuse=refuse, missing=missing)


def settings_of(cfg) -> dict:
    """What changes results; the variant and seed lists may grow between runs of one folder."""
    d = dataclasses.asdict(cfg)
    for k in ("out", "variants", "seeds", "jobs", "workers", "num_envs", "report_only"):  # speed / reporting only
        d.pop(k, None)
    return d


# -- the two benchmarks ------------------------------------------------------------------
DEFAULT_VARIANTS = ",".join(VARIANTS)


@dataclass
class MetaWorldAblation:
    out: str = "ablations"
    tasks: list[str] = field(default_factory=lambda: ["button-press-topdown-v3", "window-open-v3"])
    seeds: int = 3  # training seeds 0..N-1 of every trained variant
    variants: str = DEFAULT_VARIANTS
    demos: int = 40  # expert demonstrations per task
    demos_dataset: str = ""  # an existing `vla0 demos metaworld` dataset instead of recording one
    episodes: int = 20  # evaluation episodes per task, variant and seed (the same held-out seeds for all)
    model: str = ""  # "" = the quickstart's tiny model, built once in OUT/base-model
    image_size: int = 112
    cameras: list[str] = field(default_factory=lambda: ["corner", "topview"])
    horizon: int = 4
    bins: int = 1000  # the paper's B for full: bins-250 / bins-4000 sit below and above it, as in Table 2
    steps: int = 1000  # the quickstart's budget: full 90% against the goal-blind 35% (600 steps: 50%; docs/ablations.md)
    batch_size: int = 32
    lr: float = 1e-3
    warmup_steps: int = 100
    execute_steps: int = 2
    max_chunks: int = 8
    max_steps: int = 150
    decode: str = "speculative"  # at evaluation: token for token the same actions as greedy, fewer forwards
    jobs: int = 2  # runs at once: on 2 cores two one-process runs train 1.35x the samples/s of one run with a worker
    workers: int = 0  # data-loading processes per training (speed only: the same batches); 1 with --jobs 1
    num_envs: int = 1  # simulator processes per evaluation (speed only: the same episodes); 2 with --jobs 1
    report_only: bool = False  # run nothing: the table of the evaluations finished so far (while a run goes on)

    def __post_init__(self):
        check_flags(self, at_least={1: ("seeds", "demos", "episodes", "steps", "jobs", "num_envs", "batch_size", "horizon",
                                        "bins", "execute_steps", "max_chunks", "max_steps", "image_size"),
                                    0: ("workers", "warmup_steps")},
                    positive=("lr",))  # checked before the demos are recorded or anything trains
        check_execute_steps(self.execute_steps, self.horizon, ("--execute-steps", "--horizon"))
        check_bins(self.bins, "--bins")
        from vla0.model.decode import DECODES

        check_choice("decode", self.decode, DECODES)


def _base_model(out: Path, model: str) -> str:
    if model:
        return model
    from vla0.experiments.quickstart import TINY
    from vla0.testing.tiny import TinyModelConfig, make_tiny_model

    folder = out / "base-model"
    if not (folder / "model.safetensors").is_file():
        make_tiny_model(folder, TinyModelConfig(**TINY))
    return str(folder.resolve())


def _words(flags: dict) -> list[str]:
    """A command line's flags from ``{"--flag": value}``, written one flag a line: ``["--flag", "value", ...]``;
    a value None leaves its flag out, True gives it bare."""
    words = []
    for flag, value in flags.items():
        if value is not None:
            words += [flag] if value is True else [flag, str(value)]
    return words


def _metaworld_demos(cfg: MetaWorldAblation, out: Path) -> Path:
    from vla0.experiments.quickstart import QuickstartConfig, check_demos_dataset

    if cfg.demos_dataset:
        qs = QuickstartConfig(
            tasks=cfg.tasks, demos_dataset=cfg.demos_dataset, image_size=cfg.image_size, cameras=cfg.cameras
        )
        return check_demos_dataset(qs).resolve()
    folder = (out / "demos").resolve()
    from vla0.sim import metaworld as mw

    meta = folder / mw.DEMOS_META_FILE
    if meta.is_file() and mw.load_demos_meta(folder).get("complete", True):
        log_line(f"demonstrations: {folder} (reused)")
        return folder
    log_line(f"recording {cfg.demos} expert demonstrations per task -> {folder}")
    demos = {
        "--tasks": ",".join(cfg.tasks),
        "--episodes": cfg.demos,
        "--out": folder,
        "--image-size": cfg.image_size,
        "--cameras": ",".join(cfg.cameras),
        "--max-steps": cfg.max_steps,
        "--num-envs": cfg.jobs * cfg.num_envs,  # the cores the sweep may use
    }
    run_command(
        vla0_command(["demos", "metaworld", *_words(demos)]), out / "logs" / "demos.log", "recording the demonstrations"
    )
    return folder


def metaworld_train_args(cfg: MetaWorldAblation, demos, model: str, run_dir, seed: int, v: Variant) -> list[str]:
    """`vla0 train` for one variant and seed: the quickstart's recipe as flags, then the variant's."""
    cams = ",".join(f"observation.images.{c}" for c in cfg.cameras)
    flags = {
        "--preset": "debug",
        "--dataset": demos,
        "--model": model,
        "--out": run_dir,
        "--steps": cfg.steps,
        "--batch-size": cfg.batch_size,
        "--policy.images.size": cfg.image_size,
        "--policy.images.crop-scale": "1.0",
        "--policy.images.cameras": cams,
        "--policy.action.horizon": cfg.horizon,
        "--policy.action.bins": cfg.bins,
        "--policy.ensemble.mode": "v1",
        "--policy.ensemble.execute-steps": cfg.execute_steps,
        "--policy.ensemble.max-chunks": cfg.max_chunks,
        "--train.lr": cfg.lr,
        "--train.schedule": "cosine",
        "--train.warmup-steps": cfg.warmup_steps,
        "--train.threads": 1,
        "--train.save-every": max(1, cfg.steps // 4),
        "--train.keep-last": 1,
        "--train.log-every": max(1, min(25, cfg.steps // 10)),
        "--train.val-samples": 32,
        "--train.seed": seed,
        "--data.allow-constant-dims": "true",
        "--data.num-workers": cfg.workers,
        "--data.val-episodes": len(cfg.tasks),
    }
    return ["train", *_words(flags), *v.train]


def metaworld_eval_args(cfg: MetaWorldAblation, tasks, demos, ckpt, eval_dir, v: Variant) -> list[str]:
    flags = {
        "--policy": ckpt,
        "--tasks": ",".join(tasks),
        "--episodes": cfg.episodes,
        "--out": eval_dir,
        "--demos": demos,
        "--max-steps": cfg.max_steps,
        "--decode": cfg.decode,
        "--num-envs": cfg.num_envs,
        "--shard": "0/1",  # every episode here, even under torchrun or a SLURM array
    }
    return ["eval", "metaworld", *_words(flags), *v.eval]


def ablate_metaworld(cfg: MetaWorldAblation, command: str = "vla0 ablate metaworld") -> str:
    from vla0.sim import metaworld as mw
    from vla0.storage.lock import FolderLock

    tasks = mw.check_tasks(cfg.tasks)
    mw.camera_names(cfg.cameras)
    variants = parse_variants(cfg.variants)
    seeds = list(range(cfg.seeds))
    out = Path(cfg.out)
    title = f"VLA-0 ablations on Meta-World ({', '.join(tasks)}), tiny Qwen2.5-VL, CPU"
    if cfg.report_only:  # no lock: it only reads finished evaluations, beside a running driver
        claim(out, {"benchmark": "metaworld", **settings_of(cfg)}, create=False)
        return write_report(
            out,
            variants,
            seeds,
            title,
            command,
            baselines=(GOAL_BLIND,),
            finished_only=True,
            episodes=cfg.episodes * len(tasks),
        )
    with FolderLock(out, "vla0 ablate metaworld"):
        claim(out, {"benchmark": "metaworld", **settings_of(cfg)})
        t0 = time.time()
        model = _base_model(out, cfg.model)
        demos = _metaworld_demos(cfg, out)

        def train_cmd(v: Variant, seed: int, run_dir: Path) -> list[str]:
            return vla0_command(metaworld_train_args(cfg, demos, model, run_dir, seed, v))

        def eval_cmd(v: Variant, ckpt: Path, eval_dir: Path) -> list[str]:
            return vla0_command(metaworld_eval_args(cfg, tasks, demos, ckpt, eval_dir, v))

        # the goal-blind replay first (no model: a minute), on the same held-out seeds
        blind, blind_dir = Job("baselines", None, None, None, cfg.steps), out / "evals" / GOAL_BLIND.name
        blind.evals.append((GOAL_BLIND, eval_cmd(GOAL_BLIND, "blind", blind_dir), blind_dir))
        jobs = [blind, *plan(variants, seeds, out, cfg.steps, train_cmd, eval_cmd)]
        run_jobs(jobs, out, cfg.episodes * len(tasks), cfg.jobs)
        text = write_report(out, variants, seeds, title, command, baselines=(GOAL_BLIND,))
        log_line(f"done in {time.time() - t0:.0f} s: {out / 'ablations.md'}")
        return text


@dataclass
class LiberoAblation:
    dataset: str = ""  # LeRobot dataset (hub id or folder) with LIBERO's keys (lerobot/libero)
    out: str = "ablations-libero"
    seeds: int = 1
    variants: str = DEFAULT_VARIANTS
    model: str = ""  # "" = the libero preset's (Qwen/Qwen2.5-VL-3B-Instruct)
    steps: int = 0  # 0 = the preset's budget (24 epochs)
    train_flags: str = ""  # more `vla0 train` flags for every variant (e.g. a smaller batch), shell-quoted
    launcher: str = ""  # runs each training, e.g. "accelerate launch" or "torchrun --nproc-per-node 8" ("" = python)
    suites: str = "libero_spatial,libero_object,libero_goal,libero_10"
    tasks: str = ""  # task indices or names within the suites ("" = all)
    episodes: int = 50  # per task (the protocol's 50 initial states)
    max_steps: int = 0  # 0 = the protocol's per-suite limits
    fast_render: bool = False
    device: str = ""  # for evaluation ("" = cuda if available)
    jobs: int = 1
    report_only: bool = False  # run nothing: the table of the evaluations finished so far (while a run goes on)

    def __post_init__(self):
        for name in ("seeds", "episodes", "jobs"):
            if getattr(self, name) < 1:
                raise UserError(f"--{name} must be >= 1, got {getattr(self, name)}")


def ablate_libero(cfg: LiberoAblation, command: str = "vla0 ablate libero") -> str:
    from vla0.storage.lock import FolderLock

    if not cfg.dataset:
        raise UserError("--dataset is required (a LeRobot dataset with LIBERO's keys, e.g. lerobot/libero)")
    variants = parse_variants(cfg.variants)
    seeds = list(range(cfg.seeds))
    out = Path(cfg.out)
    title = "VLA-0 ablations on LIBERO"
    if cfg.report_only:
        claim(out, {"benchmark": "libero", **settings_of(cfg)}, create=False)
        return write_report(out, variants, seeds, title, command, group_by_suite=True, finished_only=True)
    try:
        extra, launcher = shlex.split(cfg.train_flags), shlex.split(cfg.launcher)
    except ValueError as e:
        raise UserError(f"--train-flags / --launcher: {e}") from None
    with FolderLock(out, "vla0 ablate libero"):
        claim(out, {"benchmark": "libero", **settings_of(cfg)})
        t0 = time.time()

        def train_cmd(v: Variant, seed: int, run_dir: Path) -> list[str]:
            flags = {
                "--preset": "libero",
                "--dataset": cfg.dataset,
                "--out": run_dir,
                "--model": cfg.model or None,
                "--steps": cfg.steps or None,
                "--train.seed": seed,
            }
            args = ["train", *_words(flags), *extra, *v.train]
            return [*launcher, "-m", "vla0.cli", *args] if launcher else vla0_command(args)

        def eval_cmd(v: Variant, ckpt: Path, eval_dir: Path) -> list[str]:
            flags = {
                "--policy": ckpt,
                "--out": eval_dir,
                "--shard": "0/1",
                "--suites": cfg.suites,
                "--episodes": cfg.episodes,
                "--tasks": cfg.tasks or None,
                "--max-steps": cfg.max_steps or None,
                "--fast-render": cfg.fast_render or None,
                "--device": cfg.device or None,
            }
            return vla0_command(["eval", "libero", *_words(flags), *v.eval])

        jobs = plan(variants, seeds, out, cfg.steps or None, train_cmd, eval_cmd)
        run_jobs(jobs, out, None, cfg.jobs)
        text = write_report(out, variants, seeds, title, command, group_by_suite=True)
        log_line(f"done in {time.time() - t0:.0f} s: {out / 'ablations.md'}")
        return text
