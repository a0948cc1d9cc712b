"""The ablation driver's jobs: one training per (training, seed) and the evaluations that use it,
run as ``vla0 train`` / ``vla0 eval`` subprocesses, each skipped or resumed from what its folder holds."""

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

from vla0.errors import UserError
from vla0.experiments.ablate_variants import VARIANTS, Variant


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


def trained_to(run_dir: Path, steps: int | None) -> str:
    """'done', 'partial' (a checkpoint to resume from) or 'new'. Without a known step count
    (an epoch budget) a run with a checkpoint is 'partial': `vla0 train --resume` then
    says "already trained" and returns at once when it had finished."""
    from vla0.train.run_folder import last_checkpoint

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


LOG_LOCK = threading.Lock()


def log_line(msg: str) -> None:
    # whole lines: the runs that --jobs starts in threads log at the same moments
    with LOG_LOCK:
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
            log_line(f"{name}: trained ({job.run_dir}, reused)")
        else:
            cmd = job.train_cmd + (["--resume"] if state == "partial" else [])
            log_line(f"{name}: {'resuming' if state == 'partial' else 'training'} -> {job.run_dir}")
            run_command(cmd, out / "logs" / f"train-{job.training}-seed{job.seed}.log", f"training {name}")
            log_line(f"{name}: trained")
    for variant, cmd, eval_dir in job.evals:
        what = variant.name if job.seed is None else f"{variant.name} seed {job.seed}"
        if evaluated(eval_dir, episodes_total):
            log_line(f"{what}: evaluated ({eval_dir}, reused)")
            continue
        log_line(f"{what}: evaluating -> {eval_dir}")
        log = f"eval-{variant.name}.log" if job.seed is None else f"eval-{variant.name}-seed{job.seed}.log"
        run_command(cmd, out / "logs" / log, f"evaluating {what}")
        log_line(f"{what}: evaluated")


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
                log_line(str(e))
    if failures:
        raise UserError(
            f"{len(failures)} of {len(jobs)} runs failed; finished ones are kept, run the same command "
            f"again to resume. First: {failures[0]}"
        )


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
