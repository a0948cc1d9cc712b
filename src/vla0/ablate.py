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
"""

from __future__ import annotations

import dataclasses
import json
import os
import shlex
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vla0 import folders
from vla0.config import check_bins
from vla0.ensemble import check_execute_steps
from vla0.errors import UserError, check_flags

SETTINGS_FILE = "ablate.json"


@dataclass(frozen=True)
class Variant:
    name: str
    what: str  # the one setting that differs from full, in words
    train: tuple[str, ...] = ()  # flags appended to `vla0 train`
    eval: tuple[str, ...] = ()  # flags appended to `vla0 eval`
    paper: float | None = None  # the paper's LIBERO average (Table 2), for reference

    @property
    def training(self) -> str:
        """The name of the trained model it evaluates (variants with equal train flags share one)."""
        return "full" if not self.train else self.name

    @property
    def flags(self) -> str:
        parts = [f"train: {shlex.join(self.train)}"] if self.train else []
        parts += [f"eval: {shlex.join(self.eval)}"] if self.eval else []
        return "; ".join(parts) or "-"


VARIANTS = {v.name: v for v in (
    Variant("full", "the whole recipe", paper=94.7),
    Variant("no-ensemble", "no temporal ensembling at evaluation (the full model)", eval=("--ensemble", "none"),
            paper=92.0),
    Variant("no-masking", "no masked action augmentation in training", train=("--policy.masking.enabled", "false"),
            paper=93.5),
    Variant("bins-250", "B = 250 action bins", train=("--policy.action.bins", "250"), paper=93.2),
    Variant("bins-4000", "B = 4000 action bins", train=("--policy.action.bins", "4000"), paper=94.2),
    Variant("untiled", "cameras as separate images, not tiled into one", train=("--policy.images.tile", "false"),
            paper=94.5),
)}  # fmt: skip
PAPER_FULL = 94.7
# Meta-World's baseline: replays training demo 0 of the task open-loop, blind to where the goal is
GOAL_BLIND = Variant("goal-blind", "replays a training demo open-loop (`vla0 eval metaworld --policy blind`)")


def parse_variants(text: str | list[str]) -> list[Variant]:
    names = [n.strip() for n in (text.split(",") if isinstance(text, str) else text) if n.strip()]
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        raise UserError(f"unknown variant {', '.join(unknown)}: choose from {', '.join(VARIANTS)}")
    if not names:
        raise UserError("--variants is empty")
    if len(set(names)) != len(names):
        raise UserError(f"--variants names a variant twice: {text}")
    return [VARIANTS[n] for n in names]


# -- statistics ----------------------------------------------------------------------
def seed_rates(counts: np.ndarray) -> np.ndarray:
    """``counts [S, T, 2]`` (successes, episodes per seed and task) -> success rates ``[S, T]``."""
    counts = np.asarray(counts, dtype=np.float64)
    return counts[..., 0] / counts[..., 1]


def interval(counts, level: float = 0.95, resamples: int = 10_000, seed: int = 0) -> tuple[float, float, float]:
    """Mean success (over seeds, then tasks) and its ``level`` interval, over training seeds and episodes.

    A two-level (hierarchical) percentile bootstrap: resample the training seeds with
    replacement, then each chosen seed's episodes of every task (a binomial draw at that
    seed's observed rate); the statistic is the mean over seeds and tasks. Both sources of
    noise widen it: seeds that disagree and few episodes per seed. With one seed it is the
    episode bootstrap alone. Deterministic for a given ``seed``.
    """
    counts = np.asarray(counts, dtype=np.int64)
    if counts.ndim == 2:  # [S, 2]: one task
        counts = counts[:, None, :]
    if counts.ndim != 3 or counts.shape[-1] != 2 or counts.shape[0] < 1 or (counts[..., 1] < 1).any():
        raise ValueError(f"counts must be [seeds, tasks, (successes, episodes)] with episodes >= 1, got {counts.shape}")
    if (counts[..., 0] < 0).any() or (counts[..., 0] > counts[..., 1]).any():
        raise ValueError("successes must lie in 0..episodes")
    rates = seed_rates(counts)
    mean = float(rates.mean())
    rng = np.random.default_rng(seed)
    s = counts.shape[0]
    pick = rng.integers(0, s, size=(resamples, s))  # [R, S] chosen seeds
    n = counts[..., 1][pick]  # [R, S, T]
    draws = rng.binomial(n, rates[pick]) / n
    stats = draws.mean(axis=(1, 2))
    alpha = (1 - level) / 2
    lo, hi = np.quantile(stats, [alpha, 1 - alpha])
    return mean, float(lo), float(hi)


# -- the driver ------------------------------------------------------------------------
@dataclass
class Job:
    """One training (or none) and the evaluations of the variants that use it, for one seed."""

    training: str
    seed: int | None  # None: a baseline, evaluated once
    train_cmd: list[str] | None
    run_dir: Path | None
    steps: int
    evals: list[tuple[Variant, list[str], Path]] = field(default_factory=list)


def vla0_command(args: list[str]) -> list[str]:
    return [sys.executable, "-m", "vla0.cli", *args]


def claim(out: Path, settings: dict, create: bool = True) -> None:
    """``out`` belongs to these settings: a folder made with others is refused, naming the field.
    ``create=False``: the folder must already hold an ablation (for ``--report-only``)."""

    def refuse(old: dict, changed: list[str]) -> str:
        key = sorted(changed)[0]
        return f"{out} holds an ablation with other settings: {key} {old.get(key)!r} -> {settings.get(key)!r}; use another --out"

    missing = None if create else f"{out} holds no ablation ({SETTINGS_FILE} is missing); run it without --report-only first"
    folders.claim(out, settings, SETTINGS_FILE, refuse=refuse, missing=missing)


def trained_to(run_dir: Path, steps: int | None) -> str:
    """'done', 'partial' (a checkpoint to resume from) or 'new'. Without a known step count
    (an epoch budget) a run with a checkpoint is 'partial': `vla0 train --resume` then
    says "already trained" and returns at once when it had finished."""
    from vla0.run_folder import last_checkpoint

    last = last_checkpoint(run_dir)
    if last is None:
        return "new"
    return "done" if steps is not None and last.name == f"step_{steps:06d}" else "partial"


def evaluated(eval_dir: Path, episodes: int | None) -> bool:
    """The evaluation wrote its results for every episode asked. Without a known count the
    runner is started again; it skips the episodes in its log."""
    path = eval_dir / "results.json"
    if episodes is None or not path.is_file():
        return False
    return json.loads(path.read_text())["summary"]["episodes"] == episodes


_LOG_LOCK = threading.Lock()


def _log(msg: str) -> None:
    # whole lines: the runs that --jobs starts in threads log at the same moments
    with _LOG_LOCK:
        sys.stdout.write(f"[ablate {time.strftime('%H:%M:%S')}] {msg}\n")
        sys.stdout.flush()


def run_command(cmd: list[str], log: Path, what: str) -> None:
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "ab") as f:
        f.write(f"\n$ {shlex.join(cmd)}\n".encode())
        f.flush()
        env = {**os.environ, "OMP_WAIT_POLICY": os.environ.get("OMP_WAIT_POLICY", "PASSIVE")}
        code = subprocess.call(cmd, stdout=f, stderr=subprocess.STDOUT, env=env)
    if code != 0:
        tail = log.read_text(errors="replace").strip().splitlines()[-1:] or [""]
        raise UserError(f"{what} failed (exit {code}): {tail[0][:200]} (full output: {log})")


def run_job(job: Job, out: Path, episodes_total: int) -> None:
    name = f"{job.training} seed {job.seed}"
    if job.evals and all(evaluated(d, episodes_total) for _, _, d in job.evals):
        job = dataclasses.replace(job, train_cmd=None)  # nothing left that needs the model
    if job.train_cmd is not None:
        state = trained_to(job.run_dir, job.steps)
        if state == "done":
            _log(f"{name}: trained ({job.run_dir}, reused)")
        else:
            cmd = job.train_cmd + (["--resume"] if state == "partial" else [])
            _log(f"{name}: {'resuming' if state == 'partial' else 'training'} -> {job.run_dir}")
            run_command(cmd, out / "logs" / f"train-{job.training}-seed{job.seed}.log", f"training {name}")
            _log(f"{name}: trained")
    for variant, cmd, eval_dir in job.evals:
        what = variant.name if job.seed is None else f"{variant.name} seed {job.seed}"
        if evaluated(eval_dir, episodes_total):
            _log(f"{what}: evaluated ({eval_dir}, reused)")
            continue
        _log(f"{what}: evaluating -> {eval_dir}")
        log = f"eval-{variant.name}.log" if job.seed is None else f"eval-{variant.name}-seed{job.seed}.log"
        run_command(cmd, out / "logs" / log, f"evaluating {what}")
        _log(f"{what}: evaluated")


def run_jobs(jobs: list[Job], out: Path, episodes_total: int, parallel: int) -> None:
    """Run every job (``parallel`` at once); a failed one does not stop the others, and is named."""
    commands = [shlex.join(c) for j in jobs for c in ([j.train_cmd] if j.train_cmd else []) + [e[1] for e in j.evals]]
    (out / "logs").mkdir(parents=True, exist_ok=True)
    (out / "logs" / "commands.txt").write_text("\n".join(commands) + "\n")
    failures = []
    with ThreadPoolExecutor(max_workers=max(1, parallel)) as pool:
        futures = [pool.submit(run_job, j, out, episodes_total) for j in jobs]
        for f in futures:
            try:
                f.result()
            except UserError as e:
                failures.append(str(e))
                _log(str(e))
    if failures:
        raise UserError(f"{len(failures)} of {len(jobs)} runs failed; finished ones are kept, run the same command "
                        f"again to resume. First: {failures[0]}")  # fmt: skip


def plan(variants: list[Variant], seeds: list[int], out: Path, steps: int, train_cmd, eval_cmd) -> list[Job]:
    """One job per (training, seed): ``train_cmd(variant, seed, run_dir)`` and ``eval_cmd(variant, ckpt, eval_dir)``."""
    by_training: dict[str, list[Variant]] = {}
    for v in variants:
        by_training.setdefault(v.training, []).append(v)
    jobs = []
    for seed in seeds:
        for training, vs in by_training.items():
            run_dir = out / "runs" / f"{training}-seed{seed}"
            trainer = VARIANTS[training]
            job = Job(training, seed, train_cmd(trainer, seed, run_dir), run_dir, steps)
            ckpt = run_dir / "checkpoints" / "last"
            for v in vs:
                eval_dir = out / "evals" / f"{v.name}-seed{seed}"
                job.evals.append((v, eval_cmd(v, ckpt, eval_dir), eval_dir))
            jobs.append(job)
    return jobs


# -- results ---------------------------------------------------------------------------
def _eval_rows(eval_dir: Path) -> dict:
    summary = json.loads((eval_dir / "results.json").read_text())["summary"]
    return {(suite, task): t for suite, s in summary["suites"].items() for task, t in s["tasks"].items()}


def _counts(per_seed: list[dict]) -> dict:
    keys = sorted(per_seed[0])
    return {"keys": keys, "counts": np.array([[[r[k]["successes"], r[k]["episodes"]] for k in keys] for r in per_seed])}


def collect(variants: list[Variant], seeds: list[int], out: Path, baselines: tuple[Variant, ...] = (),
            finished_only: bool = False, episodes: int | None = None) -> dict:  # fmt: skip
    """Per variant (and baseline, evaluated once): ``counts [S, T, 2]`` from the evaluation folders,
    the tasks, and the seeds counted. ``finished_only``: the seeds whose evaluation has finished
    (``episodes`` of them, or written results when unknown); variants with none are left out."""

    def done(d: Path) -> bool:
        return evaluated(d, episodes) if episodes is not None else (d / "results.json").is_file()

    table = {}
    for v in variants:
        counted = [s for s in seeds if not finished_only or done(out / "evals" / f"{v.name}-seed{s}")]
        if counted:
            table[v.name] = {**_counts([_eval_rows(out / "evals" / f"{v.name}-seed{s}") for s in counted]),
                             "seeds": counted}  # fmt: skip
    for b in baselines:
        if not finished_only or done(out / "evals" / b.name):
            table[b.name] = {**_counts([_eval_rows(out / "evals" / b.name)]), "seeds": []}
    return table


def report(variants: list[Variant], seeds: list[int], table: dict, title: str, command: str,
           group_by_suite: bool = False, baselines: tuple[Variant, ...] = ()) -> tuple[str, dict]:  # fmt: skip
    """The markdown table (the paper's layout) and the JSON record; baselines (evaluated once,
    no training) are rows below the variants, and decide whether the benchmark can show anything.
    A table that lacks some variant x seed (``collect(finished_only=True)``) is marked partial,
    and each row names the training seeds it counts."""
    if not any(v.name in table for v in variants):
        raise UserError("no variant has a finished evaluation yet")
    counted = {v.name: table[v.name].get("seeds", seeds) for v in variants if v.name in table}
    missing = {v.name: [s for s in seeds if s not in counted.get(v.name, [])] for v in variants}
    missing = {name: m for name, m in missing.items() if m}
    partial = bool(missing)
    variants = [v for v in variants if v.name in table]
    baselines = tuple(b for b in baselines if b.name in table)
    first = table[variants[0].name]["keys"]
    columns = first
    header = [k[1] if not group_by_suite else f"{k[0]}/{k[1]}" for k in columns]
    n_episodes = int(table[variants[0].name]["counts"][0, 0, 1])
    over = (f"mean over the training seeds named in each row, of {len(seeds)}: PARTIAL, only the evaluations that "
            "have finished; vs full: against full on the same seeds" if partial else
            f"mean over {len(seeds)} training seed(s): {', '.join(map(str, seeds))}")  # fmt: skip
    lines = [f"# {title}", "", f"`{command}`", "",
             f"Success % per task ({over}; {n_episodes} episodes per task and seed), the mean over tasks with "
             "its 95% interval over training seeds and episodes (hierarchical bootstrap), and the paper's LIBERO "
             "average (Table 2) for reference.", "",
             "| variant | differs from full by (flags) | " + " | ".join(header) + " | mean [95% interval] | "
             "vs full | paper (LIBERO avg) | paper vs full |",
             "|---|---|" + "---|" * len(header) + "---|---|---|---|"]  # fmt: skip
    record = {"title": title, "command": command, "seeds": seeds, "partial": partial, "variants": {}}
    full_mean = None
    for v, baseline in [(v, False) for v in variants] + [(b, True) for b in baselines]:
        counts = table[v.name]["counts"]
        if table[v.name]["keys"] != first:
            raise UserError(f"{v.name} was evaluated on other tasks than {variants[0].name}")
        mean, lo, hi = interval(counts)
        per_task = seed_rates(counts).mean(axis=0)
        if v.name == "full":
            full_mean = mean
        # against full on the same training seeds (a finished table: all of them; a baseline: full's mean)
        ref = None if full_mean is None or v.name == "full" else full_mean if baseline else _full_on(table, v.name)
        delta = "" if ref is None else f"{100 * (mean - ref):+.1f}"
        cells = " | ".join(f"{100 * r:.1f}" for r in per_task)
        entry = {"what": v.what, "mean": mean, "interval95": [lo, hi],
                 "tasks": {"/".join(k): float(r) for k, r in zip(first, per_task)},
                 "counts": {"/".join(k): counts[:, i].tolist() for i, k in enumerate(first)}}  # fmt: skip
        if baseline:
            lines.append(f"| *{v.name}* (baseline) | {v.what} | {cells} | {100 * mean:.1f} [{100 * lo:.1f}, "
                         f"{100 * hi:.1f}] | {delta} | | |")  # fmt: skip
            record.setdefault("baselines", {})[v.name] = entry
            continue
        paper_delta = "" if v.paper is None or v.name == "full" else f"{v.paper - PAPER_FULL:+.1f}"
        entry["seeds"] = counted[v.name]
        name = v.name if not partial else f"{v.name} ({_seed_list(counted[v.name])})"
        lines.append(f"| {name} | {v.flags} | {cells} | **{100 * mean:.1f}** [{100 * lo:.1f}, {100 * hi:.1f}] | "
                     f"{delta} | {v.paper if v.paper is not None else ''} | {paper_delta} |")  # fmt: skip
        record["variants"][v.name] = {"train_flags": list(v.train), "eval_flags": list(v.eval), "paper": v.paper,
                                      **entry}  # fmt: skip
    lines += ["", "Rows differ from `full` in exactly one setting; `no-ensemble` evaluates the `full` models."]
    if partial:
        lines += ["", "Not finished yet: " + "; ".join(f"{name} ({_seed_list(m)})" for name, m in missing.items()) + "."]
        record["missing"] = missing
    if full_mean is not None and baselines:
        verdict = headroom(record)
        record["headroom"] = verdict
        lines += ["", verdict]
    return "\n".join(lines) + "\n", record


def _seed_list(seeds: list[int]) -> str:
    return f"seed{'s' * (len(seeds) > 1)} {', '.join(map(str, seeds))}"


def _full_on(table: dict, name: str) -> float | None:
    """full's mean over the training seeds that ``name`` counts; None if full lacks one of them."""
    full_seeds = table["full"].get("seeds")
    seeds = table[name].get("seeds", full_seeds)
    if full_seeds is None or seeds == full_seeds:
        return float(seed_rates(table["full"]["counts"]).mean())
    if not set(seeds) <= set(full_seeds):
        return None
    return float(seed_rates(table["full"]["counts"])[[full_seeds.index(s) for s in seeds]].mean())


def headroom(record: dict) -> str:
    """Whether ``full`` leaves room for an ablation to show anything: its interval clear of the
    baselines' and of 100%."""
    full = record["variants"]["full"]
    lo, hi = full["interval95"]
    parts = []
    for name, b in record.get("baselines", {}).items():
        clear = lo > b["interval95"][1]
        parts.append(f"{'clearly above' if clear else 'NOT clearly above'} {name} ({100 * b['mean']:.1f}%, "
                     f"intervals {'apart' if clear else 'overlap'})")  # fmt: skip
    top = hi < 1.0
    parts.append("below 100%" if top else "NOT below 100% (its interval reaches 100%)")
    ok = top and all(lo > b["interval95"][1] for b in record.get("baselines", {}).values())
    return (f"Headroom: full ({100 * full['mean']:.1f}%) is " + ", ".join(parts) + ": "
            + ("an ablation can show a difference here." if ok else "this benchmark cannot rank the variants well."))


def plot(record: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(record["variants"])
    means = [100 * record["variants"][n]["mean"] for n in names]
    lo = [m - 100 * record["variants"][n]["interval95"][0] for n, m in zip(names, means)]
    hi = [100 * record["variants"][n]["interval95"][1] - m for n, m in zip(names, means)]
    fig, ax = plt.subplots(figsize=(1.3 * len(names) + 2, 4))
    ax.bar(names, means, yerr=[lo, hi], capsize=4, color="tab:blue", label="this run (95% interval)")
    paper = [record["variants"][n]["paper"] for n in names]
    ax.scatter(names, paper, color="tab:red", marker="_", s=400, zorder=3, label="paper, LIBERO avg")
    ax.set(ylabel="success %", ylim=(0, 105), title=record["title"])
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def write_report(out: Path, variants: list[Variant], seeds: list[int], title: str, command: str,
                 group_by_suite: bool = False, baselines: tuple[Variant, ...] = (), finished_only: bool = False,
                 episodes: int | None = None) -> str:  # fmt: skip
    table = collect(variants, seeds, out, baselines, finished_only, episodes)
    text, record = report(variants, seeds, table, title, command, group_by_suite, baselines)
    (out / "ablations.md").write_text(text)
    (out / "ablations.json").write_text(json.dumps(record, indent=2))
    plot(record, out / "ablations.png")
    return text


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
        from vla0.decode import DECODES, check_choice

        check_choice("decode", self.decode, DECODES)


def _base_model(out: Path, model: str) -> str:
    if model:
        return model
    from vla0.quickstart import TINY
    from vla0.tiny import TinyModelConfig, make_tiny_model

    folder = out / "base-model"
    if not (folder / "model.safetensors").is_file():
        make_tiny_model(folder, TinyModelConfig(**TINY))
    return str(folder.resolve())


def _metaworld_demos(cfg: MetaWorldAblation, out: Path) -> Path:
    from vla0.quickstart import QuickstartConfig, check_demos_dataset

    if cfg.demos_dataset:
        qs = QuickstartConfig(tasks=cfg.tasks, demos_dataset=cfg.demos_dataset, image_size=cfg.image_size,
                              cameras=cfg.cameras)  # fmt: skip
        return check_demos_dataset(qs).resolve()
    folder = (out / "demos").resolve()
    from vla0.sim import metaworld as mw

    meta = folder / mw.DEMOS_META_FILE
    if meta.is_file() and mw.load_demos_meta(folder).get("complete", True):
        _log(f"demonstrations: {folder} (reused)")
        return folder
    _log(f"recording {cfg.demos} expert demonstrations per task -> {folder}")
    run_command(vla0_command(["demos", "metaworld", "--tasks", ",".join(cfg.tasks), "--episodes", str(cfg.demos),
                              "--out", str(folder), "--image-size", str(cfg.image_size),
                              "--cameras", ",".join(cfg.cameras), "--max-steps", str(cfg.max_steps),
                              "--num-envs", str(cfg.jobs * cfg.num_envs)]),  # the cores the sweep may use
                out / "logs" / "demos.log", "recording the demonstrations")  # fmt: skip
    return folder


def metaworld_train_args(cfg: MetaWorldAblation, demos, model: str, run_dir, seed: int, v: Variant) -> list[str]:
    """`vla0 train` for one variant and seed: the quickstart's recipe as flags, then the variant's."""
    cams = ",".join(f"observation.images.{c}" for c in cfg.cameras)
    return [
        "train", "--preset", "debug", "--dataset", str(demos), "--model", model, "--out", str(run_dir),
        "--steps", str(cfg.steps), "--batch-size", str(cfg.batch_size),
        "--policy.images.size", str(cfg.image_size), "--policy.images.crop-scale", "1.0",
        "--policy.images.cameras", cams, "--policy.action.horizon", str(cfg.horizon),
        "--policy.action.bins", str(cfg.bins), "--policy.ensemble.mode", "v1",
        "--policy.ensemble.execute-steps", str(cfg.execute_steps), "--policy.ensemble.max-chunks", str(cfg.max_chunks),
        "--train.lr", str(cfg.lr), "--train.schedule", "cosine", "--train.warmup-steps", str(cfg.warmup_steps),
        "--train.threads", "1", "--train.save-every", str(max(1, cfg.steps // 4)), "--train.keep-last", "1",
        "--train.log-every", str(max(1, min(25, cfg.steps // 10))), "--train.val-samples", "32",
        "--train.seed", str(seed), "--data.allow-constant-dims", "true", "--data.num-workers", str(cfg.workers),
        "--data.val-episodes", str(len(cfg.tasks)), *v.train,
    ]  # fmt: skip


def metaworld_eval_args(cfg: MetaWorldAblation, tasks, demos, ckpt, eval_dir, v: Variant) -> list[str]:
    return ["eval", "metaworld", "--policy", str(ckpt), "--tasks", ",".join(tasks), "--episodes", str(cfg.episodes),
            "--out", str(eval_dir), "--demos", str(demos), "--max-steps", str(cfg.max_steps),
            "--decode", cfg.decode, "--num-envs", str(cfg.num_envs),
            "--shard", "0/1", *v.eval]  # every episode here, even under torchrun or a SLURM array  # fmt: skip


def ablate_metaworld(cfg: MetaWorldAblation, command: str = "vla0 ablate metaworld") -> str:
    from vla0.lock import FolderLock
    from vla0.sim import metaworld as mw

    tasks = mw.check_tasks(cfg.tasks)
    mw.camera_names(cfg.cameras)
    variants = parse_variants(cfg.variants)
    seeds = list(range(cfg.seeds))
    out = Path(cfg.out)
    title = f"VLA-0 ablations on Meta-World ({', '.join(tasks)}), tiny Qwen2.5-VL, CPU"
    if cfg.report_only:  # no lock: it only reads finished evaluations, beside a running driver
        claim(out, {"benchmark": "metaworld", **settings_of(cfg)}, create=False)
        return write_report(out, variants, seeds, title, command, baselines=(GOAL_BLIND,), finished_only=True,
                            episodes=cfg.episodes * len(tasks))  # fmt: skip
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
        _log(f"done in {time.time() - t0:.0f} s: {out / 'ablations.md'}")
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
    from vla0.lock import FolderLock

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
            args = ["train", "--preset", "libero", "--dataset", cfg.dataset, "--out", str(run_dir),
                    *(["--model", cfg.model] if cfg.model else []), *(["--steps", str(cfg.steps)] if cfg.steps else []),
                    "--train.seed", str(seed), *extra, *v.train]  # fmt: skip
            return [*launcher, "-m", "vla0.cli", *args] if launcher else vla0_command(args)

        def eval_cmd(v: Variant, ckpt: Path, eval_dir: Path) -> list[str]:
            return vla0_command(["eval", "libero", "--policy", str(ckpt), "--out", str(eval_dir), "--shard", "0/1",
                                 "--suites", cfg.suites,
                                 "--episodes", str(cfg.episodes), *(["--tasks", cfg.tasks] if cfg.tasks else []),
                                 *(["--max-steps", str(cfg.max_steps)] if cfg.max_steps else []),
                                 *(["--fast-render"] if cfg.fast_render else []),
                                 *(["--device", cfg.device] if cfg.device else []), *v.eval])  # fmt: skip

        jobs = plan(variants, seeds, out, cfg.steps or None, train_cmd, eval_cmd)
        run_jobs(jobs, out, None, cfg.jobs)
        text = write_report(out, variants, seeds, title, command, group_by_suite=True)
        _log(f"done in {time.time() - t0:.0f} s: {out / 'ablations.md'}")
        return text
