"""The built-in quickstart: the whole VLA-0 recipe on Meta-World, on a CPU, in minutes.

1. build a tiny random-weight Qwen2.5-VL (or take ``--model``),
2. record scripted-expert demonstrations (LeRobot dataset),
3. train with the VLA-0 recipe (integer action text, masked augmentation),
4. evaluate closed loop on held-out seeds: the trained policy, the same model untrained,
   a goal-blind replay of a training demo, and the scripted expert,
5. print one table per task and save results, rollout videos and a PNG plot
   (``vla0.experiments.quickstart_report``).

Everything lands in ``out``; a finished step is not redone when the command is run again.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

from vla0.config import ActionConfig, MaskingConfig, PolicyConfig, check_bins
from vla0.errors import UserError, check_choice, check_flags
from vla0.experiments.quickstart_report import plot, tables, validation_metrics
from vla0.recipe.ensemble import EnsembleConfig, check_execute_steps
from vla0.recipe.images import ImageConfig
from vla0.sim.demos import end_with_parent
from vla0.storage.folders import claim

TINY = {
    "vocab_size": 512,
    "hidden_size": 128,
    "num_layers": 3,
    "num_heads": 4,
    "num_kv_heads": 2,
    "intermediate_size": 256,
    "vision_hidden_size": 96,
    "vision_depth": 2,
    "vision_heads": 4,
    "vision_intermediate_size": 192,
}


@dataclass
class QuickstartConfig:
    out: str = "quickstart"
    model: str = ""  # "" = a tiny model built here; or a hub id / folder (e.g. Qwen/Qwen2.5-VL-3B-Instruct)
    tasks: list[str] = field(default_factory=lambda: ["button-press-topdown-v3", "drawer-open-v3"])
    demos: int = 40  # expert demonstrations per task
    demos_dataset: str = ""  # an existing `vla0 demos metaworld` dataset to use instead of recording new demos
    episodes: int = 20  # evaluation episodes per task and policy (held-out seeds)
    untrained_episodes: int = 5  # the untrained model runs every episode to max_steps: the slowest row
    cameras: list[str] = field(default_factory=lambda: ["corner", "topview"])
    image_size: int = 112  # 84 px trains 1.3x faster but left seed 0 of button-press-topdown at 15/20 (docs/benchmarks.md)
    crop_scale: float = 1.0  # no crop: at 112 px the paper's 0.875 random crop hurt (docs/benchmarks.md)
    jitter: bool = True  # colour jitter in training
    tile: bool = True  # the cameras tiled into one image; false: separate images (did better in docs/ablations.md, worse here: docs/benchmarks.md)
    horizon: int = 4
    bins: int = 1000  # the paper's B; B = 100 left button-press-topdown at 65-85% over seeds (docs/benchmarks.md)
    steps: int = 1000  # 1,500: button-press 20/20/17 over seeds 0-2 (95%, vs 92%) but 40 min on an AVX2 CPU (docs/benchmarks.md)
    batch_size: int = 32
    lr: float = 1e-3
    warmup_steps: int = 100
    num_workers: int = 1  # data loading beside the model on a 2-core machine
    ensemble: str = "v1"
    execute_steps: int = 2  # actions executed per model call (was action_horizon)
    max_steps: int = 150  # per evaluation episode (the experts need 40-120 steps)
    videos: int = 2  # rollout videos of the trained policy per task: its first episodes, recorded as it plays them
    decode: str = "speculative"  # evaluation: token for token greedy's actions, in fewer forwards (docs/decoding.md)
    num_envs: int = 2  # simulator processes recording demos and per evaluation: the same results, both cores busy
    baselines_beside_training: bool = True  # play the untrained, goal-blind and expert rows in a low-priority process during training (speed only; the built-in tiny model only)
    use_state: bool = False  # proprioception as text in the prompt (off in the paper)
    threads: int = 1
    seed: int = 0  # training seed (data order, augmentation, masking); the tiny model's weights stay seed 0

    def __post_init__(self):
        if self.demos < 2:
            raise UserError("--demos must be at least 2 (one is held out for validation)")
        check_flags(self, at_least={1: ("episodes", "steps", "num_envs", "batch_size", "horizon", "bins", "execute_steps",
                                        "max_steps", "image_size", "threads"),
                                    0: ("untrained_episodes", "videos", "warmup_steps", "num_workers")},
                    positive=("lr",))  # checked before anything is recorded or trained
        check_execute_steps(self.execute_steps, self.horizon, ("--execute-steps", "--horizon"))
        check_bins(self.bins, "--bins")
        from vla0.model.decode import DECODES

        check_choice("--decode", self.decode, DECODES)


def log(msg: str) -> None:
    print(f"[quickstart {time.strftime('%H:%M:%S')}] {msg}", flush=True)


def build_model(cfg: QuickstartConfig, out: Path) -> str:
    if cfg.model:
        return cfg.model
    from vla0.testing.tiny import TinyModelConfig, count_parameters, make_tiny_model

    folder = out / "base-model"
    if not (folder / "model.safetensors").is_file():
        make_tiny_model(folder, TinyModelConfig(**TINY))
    log(f"tiny Qwen2.5-VL: {count_parameters(folder) / 1e6:.2f}M parameters ({folder})")
    return str(folder)


def make_demos(cfg: QuickstartConfig, out: Path) -> Path:
    from vla0.sim import metaworld as mw
    from vla0.sim.metaworld_demos import generate_demos

    if cfg.demos_dataset:
        return check_demos_dataset(cfg)
    folder = out / "demos"
    if (folder / mw.DEMOS_META_FILE).is_file() and "settings" not in mw.load_demos_meta(folder):
        return folder  # recorded by an older vla0, which kept no settings to compare: reused as it did
    if not (folder / mw.DEMOS_META_FILE).is_file():
        log(f"recording {cfg.demos} expert demonstrations per task: {', '.join(cfg.tasks)}")
    # a finished dataset of these settings is reused, an unfinished one restarted, other settings refused
    generate_demos(cfg.tasks, cfg.demos, folder, image_size=cfg.image_size, cameras=cfg.cameras,
                   num_envs=cfg.num_envs)
    return folder


def check_demos_dataset(cfg: QuickstartConfig) -> Path:
    """``--demos-dataset``: it must hold every task, at the image size and cameras evaluated."""
    from vla0.sim import metaworld as mw

    folder = Path(cfg.demos_dataset)
    meta = mw.load_demos_meta(folder)
    missing = [t for t in cfg.tasks if t not in meta["tasks"]]
    if missing:
        raise UserError(
            f"--demos-dataset {folder} has no demos of {', '.join(missing)} (it holds {', '.join(meta['tasks'])})"
        )
    if meta["image_size"] != cfg.image_size:
        raise UserError(
            f"--demos-dataset {folder} was rendered at {meta['image_size']} px but --image-size is "
            f"{cfg.image_size}: evaluation renders at --image-size, so give the same"
        )
    cams = [c for c in cfg.cameras if c not in meta["cameras"]]
    if cams:
        raise UserError(f"--demos-dataset {folder} has no camera {', '.join(cams)} (it has {', '.join(meta['cameras'])})")
    log(f"using the demonstrations in {folder}")
    return folder


def train_settings(cfg, run_dir: Path):
    """Both quickstarts' training: ``cfg``'s budget and seed, a cosine schedule, four checkpoints (the last kept)."""
    from vla0.train.config import TrainConfig

    return TrainConfig(
        out=str(run_dir),
        steps=cfg.steps,
        batch_size=cfg.batch_size,
        lr=cfg.lr,
        schedule="cosine",
        warmup_steps=cfg.warmup_steps,
        save_every=max(1, cfg.steps // 4),
        keep_last=1,
        log_every=max(1, min(25, cfg.steps // 10)),
        val_samples=32,
        threads=cfg.threads,
        seed=cfg.seed,
    )


def run_config(cfg: QuickstartConfig, model: str, demos: Path, out: Path):
    """The `vla0 train` configuration of the quickstart's training (OUT/train)."""
    from vla0.train.config import RunConfig
    from vla0.train.dataset import DataConfig

    run_dir = out / "train"
    policy = PolicyConfig(
        model=model,
        action=ActionConfig(horizon=cfg.horizon, bins=cfg.bins),
        images=ImageConfig(
            cameras=[f"observation.images.{c}" for c in cfg.cameras],
            size=cfg.image_size,
            crop_scale=cfg.crop_scale,
            jitter=cfg.jitter,
            tile=cfg.tile,
        ),
        masking=MaskingConfig(),
        ensemble=EnsembleConfig(mode=cfg.ensemble, execute_steps=cfg.execute_steps),
    )
    policy.prompt.use_state = cfg.use_state
    return RunConfig(
        policy=policy,
        # Some experts never move a dimension (button-press keeps the gripper closed).
        data=DataConfig(
            dataset=str(demos), val_episodes=len(cfg.tasks), num_workers=cfg.num_workers, allow_constant_dims=True
        ),
        train=train_settings(cfg, run_dir),
    )


def finished_training(cfg, out: Path) -> Path | None:
    """The final checkpoint of OUT/train if its training is complete."""
    from vla0.train.loop import last_checkpoint

    done = last_checkpoint(out / "train")
    return done if done is not None and done.name == f"step_{cfg.steps:06d}" else None


def train_policy(cfg, model: str, demos: Path, out: Path, make_run_config=None) -> Path:
    """Train OUT/train to ``cfg.steps`` (or resume it); ``make_run_config`` (default ``run_config``)
    gives the run's configuration: the LIBERO quickstart passes its own."""
    from vla0.train.loop import last_checkpoint, train

    done = finished_training(cfg, out)
    if done is not None:
        return done
    run = (make_run_config or run_config)(cfg, model, demos, out)
    log(f"training {cfg.steps} steps at batch {cfg.batch_size} (lr {cfg.lr}, H={cfg.horizon}, B={cfg.bins})")
    return train(run, resume=last_checkpoint(out / "train") is not None)


def baselines(cfg: QuickstartConfig, model: str, demos: Path, policy_config: PolicyConfig) -> dict[str, tuple]:
    """The rows that need no training: name -> (policy, identity of its evaluation folder)."""
    from vla0.model.vlm import VLA0Model
    from vla0.policy.local import Policy
    from vla0.sim import metaworld as mw
    from vla0.sim.identity import checkpoint_identity

    rows = {}
    if cfg.untrained_episodes:  # --untrained-episodes 0: no untrained row (and no model loaded for it)
        untrained = Policy(VLA0Model.from_pretrained(model, policy_config), decode=cfg.decode)
        digest = hashlib.sha256(json.dumps(policy_config.to_dict(), sort_keys=True).encode()).hexdigest()[:16]
        rows["untrained"] = (untrained, {**checkpoint_identity(model), "weights": "untrained", "config_digest": digest})
    # a partial, not a lambda: --num-envs sends it to the simulator processes
    rows["goal-blind"] = (functools.partial(mw.goal_blind_policy, demos), {"policy": "blind", "demos": str(demos.resolve())})
    rows["expert"] = (mw.ExpertPolicy, {"policy": "expert"})
    return rows


def evaluate(cfg: QuickstartConfig, name: str, policy, identity: dict, demos: Path, out: Path, *,
             num_envs: int, progress: bool = True) -> dict:
    """One row: ``policy`` on the held-out seeds of every task, in OUT/eval/<name> (resumed). The
    built-in tiny model decodes in each simulator process (``policy_per_env``: the same episodes
    as one batched call, measured in docs/benchmarks.md, in half the time on 2 cores)."""
    from vla0.policy.local import Policy
    from vla0.sim import metaworld as mw

    n = min(cfg.episodes, cfg.untrained_episodes) if name == "untrained" else cfg.episodes
    log(f"evaluating {name} on {n} held-out seeds per task")
    cams = cfg.cameras if isinstance(policy, Policy) else ()  # the baselines need no images
    videos = name == "trained" and cfg.videos > 0  # of its first episodes, recorded as they are played
    return mw.run(
        policy,
        tasks=cfg.tasks,
        episodes=n,
        max_steps=cfg.max_steps,
        image_size=cfg.image_size,
        cameras=cams,
        demos=demos,
        out_dir=out / "eval" / name,
        meta=identity,
        num_envs=num_envs,
        progress=progress,
        video=videos,
        video_dir=out / "videos",
        video_episodes=cfg.videos,
        policy_per_env=not cfg.model,
    )


def play_baselines(
    cfg: QuickstartConfig, model: str, demos: Path, out: Path, policy_config: dict, log_file: Path
) -> None:
    """The baseline rows, in a process of their own beside the training (``start_baselines``):
    lowest CPU priority, so that training keeps its core and they take what it leaves idle
    (one thread, one simulator; the same episodes as --num-envs N). Output goes to ``log``."""
    import torch

    quiet_child(log_file)
    torch.set_num_threads(cfg.threads)
    for name, (policy, identity) in baselines(cfg, model, demos, PolicyConfig.from_dict(policy_config)).items():
        evaluate(cfg, name, policy, identity, demos, out, num_envs=1, progress=False)


def quiet_child(log_file: Path) -> None:
    """This process writes to ``log_file``, runs at the lowest priority, and ends with its parent."""
    import os
    import sys

    fd = os.open(log_file, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    for stream, target in ((sys.stdout, 1), (sys.stderr, 2)):
        stream.flush()
        os.dup2(fd, target)
    os.nice(19)
    end_with_parent()


def start_baselines(cfg: QuickstartConfig, model: str, demos: Path, out: Path):
    """A spawned process playing the baseline rows during training, or None when they run after it."""
    import multiprocessing

    from vla0.train.config import policy_from_dataset

    if not cfg.baselines_beside_training or cfg.model:  # a user's model: one copy in memory at a time
        return None
    if finished_training(cfg, out) is not None:
        return None  # no training to sit beside: they are played (or read back) after it, at full speed
    policy_config = policy_from_dataset(run_config(cfg, model, demos, out)).to_dict()
    log_file = out / "eval" / "baselines.log"
    log_file.parent.mkdir(parents=True, exist_ok=True)
    names = ("untrained, " if cfg.untrained_episodes else "") + "goal-blind, expert"
    log(f"evaluating the baselines ({names}) beside the training; their output: {log_file}")
    process = multiprocessing.get_context("spawn").Process(
        target=play_baselines, args=(cfg, model, demos, out, policy_config, log_file), daemon=True)
    process.start()
    return process


def evaluate_all(cfg: QuickstartConfig, ckpt: Path, model: str, demos: Path, out: Path,
                 helper=None) -> dict[str, dict]:
    """Every row; what ``helper`` (``start_baselines``) finished is read back, the rest played here."""
    from vla0.policy.local import Policy
    from vla0.sim.identity import checkpoint_identity

    trained = Policy.from_pretrained(ckpt, device="cpu", decode=cfg.decode)
    if helper is not None:
        if helper.is_alive():
            log("waiting for the baselines' process to finish")
        helper.join()
        if helper.exitcode != 0:
            log(
                f"the baselines' process exited with {helper.exitcode} (see {out / 'eval' / 'baselines.log'}); "
                "playing what it left here"
            )
    rows = {"trained": (trained, checkpoint_identity(ckpt))}
    rows.update(baselines(cfg, model, demos, PolicyConfig.from_dict(trained.config.to_dict())))
    return {
        name: evaluate(cfg, name, policy, identity, demos, out, num_envs=cfg.num_envs)
        for name, (policy, identity) in rows.items()
    }


SPEED_ONLY = ("out", "num_workers", "num_envs", "baselines_beside_training", "videos")  # change no number


def claim_folder(cfg, out: Path, speed_only: tuple[str, ...] = SPEED_ONLY) -> None:
    """Record OUT's settings in OUT/quickstart_config.json; refuse a rerun with other settings.

    A rerun reuses the finished demos, training and evaluations, so one with another setting
    (``--tile false`` on a tiled run) would report the old run under the new flags. A field newer
    than the record was at its default when the record was made; the speed-only ones may change.
    """
    mine = dataclasses.asdict(cfg)

    def refuse(saved: dict, changed: list[str]) -> str:
        diffs = ", ".join(f"--{k.replace('_', '-')} {saved[k]} -> {mine[k]}" for k in changed)
        return f"--out {out} holds a quickstart made with other settings ({diffs}): give another --out, or its settings to resume it"

    claim(
        out,
        mine,
        "quickstart_config.json",
        refuse=refuse,
        rewrite=True,
        ignore=speed_only,
        missing_ok=True,
        fix="give another --out",
    )


def quickstart(cfg: QuickstartConfig) -> str:
    import torch

    from vla0.sim import metaworld as mw

    torch.set_num_threads(cfg.threads)
    mw.check_tasks(cfg.tasks)
    out = Path(cfg.out)
    claim_folder(cfg, out)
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
        if helper is not None and helper.is_alive():  # an error or Ctrl-C: the helper's log resumes later
            helper.terminate()
    t_eval = time.time()
    text = tables(cfg, summaries, validation_metrics(out / "train"), out)
    text += (
        f"\nTimes: setup + demos {t_demo - t0:.0f} s, training {t_train - t_demo:.0f} s, "
        f"evaluation {t_eval - t_train:.0f} s, total {t_eval - t0:.0f} s. Checkpoint: {ckpt}\n"
    )
    (out / "results.md").write_text("# vla0 quickstart\n" + text)
    plot(cfg, summaries, out / "train", out / "quickstart.png")
    return text
