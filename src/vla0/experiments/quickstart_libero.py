"""``vla0 quickstart --sim libero``: the whole VLA-0 recipe on LIBERO, on a CPU.

1. build a tiny random-weight Qwen2.5-VL (or take ``--model``),
2. record the scripted expert's demonstrations of two tasks (``vla0 demos libero``: placements
   drawn from the tasks' BDDL regions, never the benchmark's init states),
3. train with the VLA-0 recipe on them (the ``lerobot/libero`` keys, as for LeRobot's LIBERO data),
4. evaluate closed loop under vla0's LIBERO protocol on the benchmark's init states 0..N-1 of those
   tasks: the trained policy, the same model untrained, a goal-blind replay of a training demo and
   the scripted expert,
5. play the trained policy on LIBERO-PRO's perturbations of the same tasks (the robustness table),
6. write results.md, a plot and rollout videos.

Every finished step is reused when the command is run again on the same ``--out``.
"""

from __future__ import annotations

import functools
import hashlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

from vla0.config import ActionConfig, MaskingConfig, PolicyConfig, check_bins
from vla0.errors import UserError, check_flags
from vla0.experiments.quickstart import (
    build_model,
    claim_folder,
    finished_training,
    log,
    quiet_child,
    train_settings,
    validation_metrics,
)
from vla0.experiments.quickstart import train_policy as train_run
from vla0.recipe.ensemble import EnsembleConfig, check_execute_steps
from vla0.recipe.images import ImageConfig

CAMERAS = ["observation.images.image", "observation.images.image2"]  # agentview, wrist: lerobot/libero's keys
PERTURBATIONS = ["swap", "object", "lan", "task"]  # LIBERO-PRO's, as the installed package ships them


@dataclass
class LiberoQuickstartConfig:
    out: str = "quickstart-libero"
    model: str = ""  # "" = a tiny model built here; or a hub id / folder (e.g. Qwen/Qwen2.5-VL-3B-Instruct)
    suite: str = "libero_goal"
    tasks: list[str] = field(default_factory=lambda: ["6", "9"])  # task indices (or names) of the suite
    demos: int = 30  # expert demonstrations per task
    noise: float = 0.3  # the demos' pushes off the expert's path (`vla0 demos libero --noise`): recoveries to learn
    episodes: int = 20  # evaluation episodes per task and policy: the benchmark's init states 0..N-1
    untrained_episodes: int = 5  # the untrained model plays every episode to the step limit: the slowest row
    image_size: int = 112  # each camera as the model sees it (and as the demos store it)
    crop_scale: float = 1.0
    jitter: bool = True
    tile: bool = True
    horizon: int = 4
    bins: int = 1000
    steps: int = 2000
    batch_size: int = 32
    lr: float = 1e-3
    warmup_steps: int = 100
    num_workers: int = 1
    ensemble: str = "v1"
    execute_steps: int = 2
    max_steps: int = 0  # policy steps per episode; 0 = the suite's limit (LIBERO's protocol)
    videos: int = 2  # rollout videos of the trained policy per task
    decode: str = "speculative"
    num_envs: int = 2  # simulator processes recording demos and per evaluation
    fast_render: bool = True  # no MSAA, shadows or reflections, in the demos and every evaluation alike
    baselines_beside_training: bool = True  # untrained, goal-blind and expert rows in a low-priority process during training
    use_state: bool = False
    perturbations: list[str] = field(default_factory=lambda: list(PERTURBATIONS))  # LIBERO-PRO's; none = no robustness table
    robustness_episodes: int = 5  # init states per task in each column of the robustness table
    threads: int = 1
    seed: int = 0

    def __post_init__(self):
        if self.demos < 2:
            raise UserError("--demos must be at least 2 (one is held out for validation)")
        check_flags(
            self,
            at_least={
                1: (
                    "episodes",
                    "steps",
                    "num_envs",
                    "batch_size",
                    "horizon",
                    "bins",
                    "execute_steps",
                    "image_size",
                    "threads",
                ),
                0: ("untrained_episodes", "videos", "warmup_steps", "num_workers", "max_steps", "robustness_episodes"),
            },
            positive=("lr",),
        )
        if not 0 <= self.noise <= 1:
            raise UserError(f"--noise must be in 0..1 (a fraction of the action's range), got {self.noise}")
        check_execute_steps(self.execute_steps, self.horizon, ("--execute-steps", "--horizon"))
        check_bins(self.bins, "--bins")
        from vla0.model.decode import DECODES, check_choice

        check_choice("--decode", self.decode, DECODES)
        if [p.lower() for p in self.perturbations] == ["none"]:
            self.perturbations = []
        unknown = [p for p in self.perturbations if p not in PERTURBATIONS]
        if unknown:
            raise UserError(f"--perturbations: unknown {unknown}; LIBERO-PRO's are {', '.join(PERTURBATIONS)}")
        if not self.tasks:
            raise UserError("--tasks: give at least one task index or name")
        if self.episodes > 50 or self.robustness_episodes > 50:
            raise UserError("--episodes and --robustness-episodes must be <= 50 (LIBERO's init states per task)")


SPEED_ONLY = ("out", "num_workers", "num_envs", "baselines_beside_training", "videos")


def chosen_tasks(cfg: LiberoQuickstartConfig):
    from vla0.sim.libero import resolve_tasks

    return resolve_tasks([cfg.suite], cfg.tasks)


def make_demos(cfg: LiberoQuickstartConfig, out: Path) -> Path:
    from vla0.sim.libero_demos import generate_demos

    folder = out / "demos"
    if not (folder / "meta" / "info.json").is_file():
        log(f"recording {cfg.demos} expert demonstrations per task of {cfg.suite}: {', '.join(cfg.tasks)}")
    generate_demos(
        cfg.suite,
        [t.index for t in chosen_tasks(cfg)],
        cfg.demos,
        folder,
        image_size=cfg.image_size,
        fast_render=cfg.fast_render,
        num_envs=cfg.num_envs,
        noise=cfg.noise,
    )
    return folder


def run_config(cfg: LiberoQuickstartConfig, model: str, demos: Path, out: Path):
    """The `vla0 train` configuration of the quickstart's training (OUT/train)."""
    from vla0.train.config import RunConfig
    from vla0.train.dataset import DataConfig

    policy = PolicyConfig(
        model=model,
        action=ActionConfig(horizon=cfg.horizon, bins=cfg.bins),
        images=ImageConfig(
            cameras=list(CAMERAS), size=cfg.image_size, crop_scale=cfg.crop_scale, jitter=cfg.jitter, tile=cfg.tile
        ),
        masking=MaskingConfig(),
        ensemble=EnsembleConfig(mode=cfg.ensemble, execute_steps=cfg.execute_steps),
    )
    policy.prompt.use_state = cfg.use_state
    return RunConfig(
        policy=policy,
        data=DataConfig(
            dataset=str(demos),
            keys="lerobot/libero",
            val_episodes=len(cfg.tasks),
            num_workers=cfg.num_workers,
            allow_constant_dims=True,
        ),
        train=train_settings(cfg, out / "train"),
    )


def train_policy(cfg: LiberoQuickstartConfig, model: str, demos: Path, out: Path) -> Path:
    return train_run(cfg, model, demos, out, make_run_config=run_config)


def baselines(cfg: LiberoQuickstartConfig, model: str, demos: Path, policy_config: PolicyConfig) -> dict[str, tuple]:
    """The rows that need no training: name -> (policy, identity of its evaluation folder)."""
    from vla0.model.vlm import VLA0Model
    from vla0.policy.local import Policy
    from vla0.sim.identity import checkpoint_identity
    from vla0.sim.libero_policies import ExpertPolicy, goal_blind_policy

    rows = {}
    if cfg.untrained_episodes:
        untrained = Policy(VLA0Model.from_pretrained(model, policy_config), decode=cfg.decode)
        digest = hashlib.sha256(json.dumps(policy_config.to_dict(), sort_keys=True).encode()).hexdigest()[:16]
        rows["untrained"] = (untrained, {**checkpoint_identity(model), "weights": "untrained", "config_digest": digest})
    rows["goal-blind"] = (functools.partial(goal_blind_policy, str(demos)), {"policy": "blind", "demos": str(demos.resolve())})
    rows["expert"] = (ExpertPolicy, {"policy": "expert"})
    return rows


def evaluate(cfg: LiberoQuickstartConfig, name: str, policy, identity: dict, out: Path, *, num_envs: int,
             progress: bool = True, suites=None, episodes: int | None = None, folder: Path | None = None) -> dict:
    """One row: ``policy`` on the init states 0..N-1 of every task, in OUT/eval/<name> (resumed)."""
    from vla0.policy.local import Policy
    from vla0.sim import libero

    n = episodes or (min(cfg.episodes, cfg.untrained_episodes) if name == "untrained" else cfg.episodes)
    log(f"evaluating {name} on {n} init states per task")
    model = isinstance(policy, Policy)
    videos = name == "trained" and cfg.videos > 0 and suites is None
    return libero.run(
        policy,
        suites or [cfg.suite],
        tasks=[t.index for t in chosen_tasks(cfg)],
        episodes=n,
        out_dir=folder or out / "eval" / name,
        fast_render=cfg.fast_render,
        max_steps=cfg.max_steps or None,
        meta=identity,
        num_envs=num_envs,
        progress=progress,
        video=videos,
        video_dir=out / "videos",
        video_episodes=cfg.videos,
        cameras=model,
        policy_per_env=model and not cfg.model,
    )


def play_baselines(
    cfg: LiberoQuickstartConfig, model: str, demos: Path, out: Path, policy_config: dict, log_file: Path
) -> None:
    """The baseline rows in a process of their own beside the training, at the lowest priority."""
    import torch

    quiet_child(log_file)
    torch.set_num_threads(cfg.threads)
    for name, (policy, identity) in baselines(cfg, model, demos, PolicyConfig.from_dict(policy_config)).items():
        evaluate(cfg, name, policy, identity, out, num_envs=1, progress=False)


def start_baselines(cfg: LiberoQuickstartConfig, model: str, demos: Path, out: Path):
    import multiprocessing

    from vla0.train.config import policy_from_dataset

    if not cfg.baselines_beside_training or cfg.model or finished_training(cfg, out) is not None:
        return None
    policy_config = policy_from_dataset(run_config(cfg, model, demos, out)).to_dict()
    log_file = out / "eval" / "baselines.log"
    log_file.parent.mkdir(parents=True, exist_ok=True)
    log(f"evaluating the baselines beside the training; their output: {log_file}")
    process = multiprocessing.get_context("spawn").Process(
        target=play_baselines, args=(cfg, model, demos, out, policy_config, log_file), daemon=True)
    process.start()
    return process


def evaluate_all(
    cfg: LiberoQuickstartConfig, ckpt: Path, model: str, demos: Path, out: Path, helper=None
) -> dict[str, dict]:
    from vla0.policy.local import Policy
    from vla0.sim.identity import checkpoint_identity

    trained = Policy.from_pretrained(ckpt, device="cpu", decode=cfg.decode)
    # the trained row first, at full priority, while the helper (lowest priority) finishes the baselines
    summaries = {"trained": evaluate(cfg, "trained", trained, checkpoint_identity(ckpt), out, num_envs=cfg.num_envs)}
    if helper is not None:
        if helper.is_alive():
            log("waiting for the baselines' process to finish")
        helper.join()
    for name, (policy, identity) in baselines(cfg, model, demos, PolicyConfig.from_dict(trained.config.to_dict())).items():
        summaries[name] = evaluate(cfg, name, policy, identity, out, num_envs=cfg.num_envs)
    return summaries


def evaluate_robustness(cfg: LiberoQuickstartConfig, ckpt: Path, out: Path) -> dict:
    """The trained policy on the base suite and its LIBERO-PRO perturbations, the first
    ``robustness_episodes`` init states of each task (OUT/eval/robustness): the drops of one run."""
    from vla0.policy.local import Policy
    from vla0.sim.identity import checkpoint_identity

    trained = Policy.from_pretrained(ckpt, device="cpu", decode=cfg.decode)
    suites = [cfg.suite] + [f"{cfg.suite}_{p}" for p in cfg.perturbations]
    log(f"the trained policy under LIBERO-PRO's {', '.join(cfg.perturbations)} ({cfg.robustness_episodes} per task each)")
    return evaluate(
        cfg,
        "trained",
        trained,
        checkpoint_identity(ckpt),
        out,
        num_envs=cfg.num_envs,
        suites=suites,
        episodes=cfg.robustness_episodes,
        folder=out / "eval" / "robustness",
    )


def tables(cfg: LiberoQuickstartConfig, summaries: dict[str, dict], val: dict, out: Path) -> str:
    from vla0.sim.libero_pro import robustness, robustness_table

    lines = []
    for task in chosen_tasks(cfg):
        lines += [
            f"\n### {cfg.suite} task {task.index}: {task.instruction}\n",
            "| policy | success | mean steps | repaired outputs |",
            "|---|---|---|---|",
        ]
        for name, s in summaries.items():
            if name == "robustness":
                continue
            t = s["suites"][cfg.suite]["tasks"][task.name]
            repaired = "-"
            if name in ("trained", "untrained"):
                eps = [json.loads(x) for x in (out / "eval" / name / "episodes.jsonl").read_text().splitlines()]
                calls = sum(e["extra"].get("calls", 0) for e in eps if e["task"] == task.name)
                rep = sum(e["extra"].get("repaired_calls", 0) for e in eps if e["task"] == task.name)
                repaired = f"{100 * rep / max(1, calls):.1f}% of {calls}"
            lines.append(
                f"| {name} | {t['successes']}/{t['episodes']} ({100 * t['success_rate']:.0f}%) | "
                f"{t['mean_steps']:.0f} | {repaired} |"
            )
    if val:
        lines.append(f"\nHeld-out demo frames ({val['val/samples']}): action L1 {val['val/l1']:.4f} "
                     f"({val['val/l1_bins']:.2f} bins), repaired outputs {100 * val['val/repair_rate']:.1f}%.")
    if "robustness" in summaries:
        from vla0.sim.libero_env import SUITES

        table = robustness_table(robustness(summaries["robustness"]), {s: v[0] for s, v in SUITES.items()})
        lines += [
            f"\n### Robustness: the trained policy under LIBERO-PRO's perturbations "
            f"({cfg.robustness_episodes} init states per task and column)\n",
            table,
        ]
    return "\n".join(lines) + "\n"


def plot(cfg: LiberoQuickstartConfig, summaries: dict[str, dict], run_dir: Path, path: Path) -> None:
    from vla0.experiments.quickstart_report import loss_and_success_plot

    tasks = chosen_tasks(cfg)
    rates = {
        name: [100 * summary["suites"][cfg.suite]["tasks"][t.name]["success_rate"] for t in tasks]
        for name, summary in summaries.items()
        if name != "robustness"
    }
    title = f"{cfg.suite}, init states 0-{cfg.episodes - 1}"
    loss_and_success_plot(run_dir, [f"task {t.index}" for t in tasks], rates, title, path)


def quickstart(cfg: LiberoQuickstartConfig) -> str:
    import torch

    torch.set_num_threads(cfg.threads)
    chosen_tasks(cfg)  # bad suites and tasks: one line, before anything is made
    out = Path(cfg.out)
    claim_folder(cfg, out, SPEED_ONLY)
    t0 = time.time()
    model = build_model(cfg, out)
    demos = make_demos(cfg, out)
    t_demo = time.time()
    helper = start_baselines(cfg, model, demos, out)
    try:
        ckpt = train_policy(cfg, model, demos, out)
        t_train = time.time()
        summaries = evaluate_all(cfg, ckpt, model, demos, out, helper)
    finally:
        if helper is not None and helper.is_alive():
            helper.terminate()
    t_eval = time.time()
    if cfg.perturbations:
        summaries["robustness"] = evaluate_robustness(cfg, ckpt, out)
    t_pro = time.time()
    text = tables(cfg, summaries, validation_metrics(out / "train"), out)
    text += (
        f"\nTimes: setup + demos {t_demo - t0:.0f} s, training {t_train - t_demo:.0f} s, "
        f"evaluation {t_eval - t_train:.0f} s, total {t_eval - t0:.0f} s; the robustness table "
        f"{t_pro - t_eval:.0f} s more. Checkpoint: {ckpt}\n"
    )
    (out / "results.md").write_text("# vla0 quickstart on LIBERO\n" + text)
    plot(cfg, summaries, out / "train", out / "quickstart.png")
    return text

