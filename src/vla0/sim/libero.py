"""The LIBERO evaluation protocol of the paper's table, as a runner.

    summary = run(policy, ["libero_spatial"], tasks=None, episodes=50, out_dir="runs/libero")

One environment per task (``OffScreenRenderEnv``, 256x256 cameras), seeded once with
``env.seed(7)`` when it is built, as the authors' evaluation does; then per episode:
``env.reset()``, ``env.set_init_state(init_states[i])`` (episode i uses the task's fixed
init state i), 10 settle steps of ``[0,0,0,0,0,0,-1]``, then at most 220 / 280 / 300 / 520
policy steps (spatial / object / goal / 10; libero_90: 400) until the environment reports
done. ``seed_every_episode=True`` (``--seed-every-episode``) calls ``env.seed(7)`` before
every episode instead, so that an episode does not depend on the ones before it in its
task's environment; the folder identity records which. Cameras are turned upright
(``img[::-1, ::-1]``); the policy sees ``obs["images"]`` with ``image`` (agentview) and
``wrist_image`` / ``image2`` (eye in hand). The gripper dimension is snapped to -1/+1 by
its sign before stepping.

This module knows LIBERO, not the method: the episode loop, the resumable log
(``episodes.jsonl``), the folder identity (``run.json``) and the lock are
``vla0.sim.runner``'s, which only calls ``policy.reset()`` and ``policy.act(obs)``, so the
policy may as well be a remote server's client. The same command started again after a
kill continues where it stopped, ``shard=(i, n)`` runs every n-th task from i with all its
episodes in order (so that each task's env plays the history it plays in one run; single
episodes with ``seed_every_episode``, see ``work_items``), and ``merge`` joins output folders
into a new one (``vla0.sim.merge``). LIBERO-PRO's perturbation suites (``libero_goal_lan``, ...;
``suites="pro"``: the four and their perturbations) run under the same protocol with their base
suite's step limit (``vla0.sim.libero_pro``: their names and the robustness table). The LIBERO
package itself (suites, tasks, init states, the environment) is ``vla0.sim.libero_env``'s.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np

from vla0.errors import UserError
from vla0.keys import IMAGES, INSTRUCTION, STATE, camera_key
from vla0.sim.counters import decode_rates
from vla0.sim.episode import WorkItem
from vla0.sim.identity import IDENTITY_FILE, policy_identity
from vla0.sim.libero_env import (
    EPISODES_PER_TASK,
    SUITES,
    LiberoTask,
    check_suite,
    fast_render,
    init_states,
    make_env,
    reset_env,
    step_limit,
    suite_tasks,
    valid_suites,
)
from vla0.sim.libero_pro import (
    PRO,
    PRO_BASES,
    pro_suites,
    robustness,
    robustness_table,
)
from vla0.sim.merge import merge_folders
from vla0.sim.results import EpisodeResult, markdown_table, summarize, write_results
from vla0.sim.runner import run_episodes
from vla0.sim.shards import check_shard, parse_shard  # noqa: F401  (parse_shard: re-exported)

PAPER_SUITES = list(PRO_BASES)  # libero_spatial, libero_object, libero_goal, libero_10
PAPER_ROW = {"Spatial": 97.0, "Object": 97.8, "Goal": 96.2, "Long": 87.6, "Avg": 94.7}  # VLA-0, paper
SEED = 7
SETTLE_STEPS = 10
NOOP = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]
ENV_HORIZON = 1000  # LIBERO's env refuses steps past this
ACTION_DIM = 7
CAMERAS = ("image", "wrist_image", "image2")  # keys of obs["images"]
SHARD_BY_TASK, SHARD_BY_EPISODE = "tasks", "episodes"  # run.json's shard_layout (``work_items``)
RUN_FILE = IDENTITY_FILE  # what made an output folder (vla0.sim.runner), checked on resume and merge
FPS = 20  # LIBERO's control rate, that of the videos


# ---------------------------------------------------------------- selection and checks


def resolve_tasks(suites, tasks=None) -> list[LiberoTask]:
    """``suites``: names (list or comma string; ``pro``: the paper's four suites and their LIBERO-PRO
    perturbations, ``expand_suites``). ``tasks``: None for all, else indices
    (applied in every suite) and/or task names or instructions (in the suite that has them)."""
    suites = expand_suites(suites)
    if not suites:
        raise UserError(f"no LIBERO suite given; valid: {', '.join(valid_suites())}, or {PRO}")
    for s in suites:
        check_suite(s)
    by_suite = {s: suite_tasks(s) for s in dict.fromkeys(suites)}
    if tasks is None:
        return [t for ts in by_suite.values() for t in ts]
    if isinstance(tasks, str):
        tasks = [t for t in tasks.split(",") if t]
    chosen: dict[tuple[str, int], LiberoTask] = {}
    for item in tasks:
        item = item.strip() if isinstance(item, str) else item
        if isinstance(item, int) or (isinstance(item, str) and item.isdigit()):
            i = int(item)
            for s, ts in by_suite.items():
                if not 0 <= i < len(ts):
                    raise UserError(f"task index {i} out of range for {s} (0-{len(ts) - 1})")
                chosen[(s, i)] = ts[i]
            continue
        hits = [t for ts in by_suite.values() for t in ts if item in (t.name, t.instruction)]
        if not hits:
            valid = "; ".join(f"{t.suite}[{t.index}] {t.name}" for ts in by_suite.values() for t in ts)
            top = max(len(ts) for ts in by_suite.values()) - 1
            raise UserError(f"unknown LIBERO task {item!r}; give indices 0-{top} or one of: {valid}")
        chosen.update({(t.suite, t.index): t for t in hits})
    order = {s: k for k, s in enumerate(by_suite)}
    return sorted(chosen.values(), key=lambda t: (order[t.suite], t.index))


def expand_suites(suites) -> list[str]:
    """Names (list or comma string) in order, ``pro`` replaced by ``vla0.sim.libero_pro.pro_suites()``,
    each once."""
    if isinstance(suites, str):
        suites = suites.split(",")
    names = [s.strip() for s in suites if s.strip()]
    return list(dict.fromkeys(x for s in names for x in (pro_suites() if s == PRO else [s])))


def work_items(
    tasks: list[LiberoTask], episodes: int, shard=(0, 1), whole_tasks: bool = True
) -> list[tuple[LiberoTask, int]]:
    """The (task, episode) list in a fixed order. Shard i of n takes every n-th task from i with
    all its episodes, in order (``whole_tasks``, the layout ``tasks``: with the env seeded once per
    task an episode follows the ones before it in that env, so a shard plays each task's history
    as one run does), or every n-th (task, episode) from i (the layout ``episodes``: for
    independent episodes, ``seed_every_episode``; long and short suites spread evenly)."""
    i, n = check_shard(shard)
    if not 1 <= episodes <= EPISODES_PER_TASK:
        raise UserError(
            f"episodes must be in 1..{EPISODES_PER_TASK} (LIBERO has {EPISODES_PER_TASK} init states per task)"
        )
    if whole_tasks:
        return [(t, e) for t in tasks[i::n] for e in range(episodes)]
    items = [(t, e) for t in tasks for e in range(episodes)]
    return items[i::n]


def shard_layout(seed_every_episode: bool) -> str:
    """How ``--shard`` deals the work (``work_items``), recorded in ``run.json``: merge joins only
    folders of one layout."""
    return SHARD_BY_EPISODE if seed_every_episode else SHARD_BY_TASK


def check_policy(policy) -> None:
    """A checkpoint must write 7-D actions and read only cameras LIBERO provides."""
    dim = getattr(policy, "action_dim", None)
    if dim is not None and dim != ACTION_DIM:
        raise UserError(f"this policy writes {dim}-D actions; LIBERO needs {ACTION_DIM} (delta EEF pose + gripper)")
    missing = [c for c in getattr(policy, "cameras", None) or [] if camera_key(c, CAMERAS) is None]
    if missing:
        raise UserError(f"this policy reads cameras {missing}; LIBERO provides {', '.join(CAMERAS)}")


# ---------------------------------------------------------------- one episode


def _axis_angle(quat: np.ndarray) -> np.ndarray:  # robosuite quaternion (x, y, z, w) -> [3]
    w = float(np.clip(quat[3], -1.0, 1.0))
    s = np.sqrt(1.0 - w * w)
    return np.zeros(3) if s < 1e-8 else quat[:3] * (2.0 * np.arccos(w) / s)


def observation(raw: dict, instruction: str) -> dict:
    """LIBERO's raw observation -> the policy's dict (images upright, 8-D state as in the
    LeRobot LIBERO data: eef position, eef axis-angle, two gripper joints)."""
    state = np.concatenate([raw["robot0_eef_pos"], _axis_angle(raw["robot0_eef_quat"]), raw["robot0_gripper_qpos"]])
    if "agentview_image" not in raw:  # an env without cameras (``make_env(task, cameras=False)``)
        return {IMAGES: {}, INSTRUCTION: instruction, STATE: state}
    agent = np.ascontiguousarray(raw["agentview_image"][::-1, ::-1])
    wrist = np.ascontiguousarray(raw["robot0_eye_in_hand_image"][::-1, ::-1])
    return {IMAGES: {"image": agent, "wrist_image": wrist, "image2": wrist}, INSTRUCTION: instruction, STATE: state}


def env_action(action) -> list[float]:
    a = np.asarray(action, dtype=np.float64).reshape(-1)
    if a.shape != (ACTION_DIM,):
        raise ValueError(f"the policy returned an action of shape {np.shape(action)}; LIBERO needs ({ACTION_DIM},)")
    return snap_gripper(a).tolist()


def snap_gripper(action: np.ndarray) -> np.ndarray:
    """A copy with the last dimension (the gripper: +1 close, -1 open) snapped to -1 / +1 by its sign."""
    a = np.array(action, dtype=np.float64)
    a[-1] = 1.0 if a[-1] > 0 else -1.0
    return a


def run_episode(env, policy, task: LiberoTask, state: np.ndarray, limit: int, fast=False, frames=None,
                seed_every_episode: bool = False, on_step=None):
    """One episode of the protocol; returns (success, policy steps). ``env.seed`` is the
    caller's (once, when the env is built) unless ``seed_every_episode``."""
    if seed_every_episode:
        env.seed(SEED)
    reset_env(env)  # a Ctrl-C in LIBERO's reset stops the run
    if fast:
        fast_render(env)
    raw = env.set_init_state(state)
    for _ in range(SETTLE_STEPS):
        raw, _, _, _ = env.step(NOOP)
    if hasattr(policy, "bind_env"):  # a policy that reads the simulator itself (the scripted expert)
        policy.bind_env(env)
    policy.reset()
    for step in range(1, limit + 1):
        obs = observation(raw, task.instruction)
        if frames is not None:
            frames.append(np.concatenate([obs[IMAGES]["image"], obs[IMAGES]["wrist_image"]], axis=1))
        raw, _, done, _ = env.step(env_action(policy.act(obs)))
        if on_step is not None:
            on_step()
        if done:
            return bool(env.check_success()), step
    return False, limit


# ---------------------------------------------------------------- the runner


class LiberoSim:
    """The ``vla0.sim.episode.Simulator`` of the protocol: one env per task, seeded once when
    it is built (the authors' evaluation), or before every episode."""

    fps = FPS

    def __init__(self, fast: bool, seed_every_episode: bool, env_factory=None, cameras: bool = True):
        self.fast, self.seed_every_episode = fast, seed_every_episode
        self.env_factory = env_factory or (make_env if cameras else functools.partial(make_env, cameras=False))
        self._states: dict[tuple[str, int], np.ndarray] = {}
        # seeded once per task, an episode follows from those before it in its env: a task's
        # episodes then stay in one worker, in order, under num_envs > 1
        self.independent_episodes = seed_every_episode

    def make_env(self, item: WorkItem):
        env = self.env_factory(item.payload)
        if not self.seed_every_episode:
            env.seed(SEED)
        return env

    def play(self, env, policy, item: WorkItem, on_step, frames):
        task: LiberoTask = item.payload
        if (task.suite, task.index) not in self._states:
            self._states = {(task.suite, task.index): init_states(task)}  # one task at a time
        state = self._states[(task.suite, task.index)][item.episode]
        success, steps = run_episode(
            env, policy, task, state, item.max_steps, self.fast, frames, self.seed_every_episode, on_step
        )
        return success, steps, {"task_index": task.index, "instruction": task.instruction, "max_steps": item.max_steps}

    def video_name(self, item: WorkItem, success: bool) -> str:
        task: LiberoTask = item.payload
        return f"{task.suite}/{task.index:02d}_{item.episode:02d}_{'ok' if success else 'fail'}.mp4"


def _settings(
    fast: bool, max_steps: int | None, seed_every_episode: bool, meta: dict | None, cameras: bool = True
) -> dict:
    """The folder identity: the policy (``meta``) first, then the protocol settings."""
    settings = {
        **(meta or {}),
        "seed": SEED,
        "seed_every_episode": seed_every_episode,
        "settle_steps": SETTLE_STEPS,
        "fast_render": fast,
        "max_steps": max_steps,
        "shard_layout": shard_layout(seed_every_episode),
    }
    if not cameras:  # recorded only when off: folders from before the option keep their identity
        settings["cameras"] = False
    return settings


def run(
    policy,
    suites,
    tasks=None,
    episodes: int = EPISODES_PER_TASK,
    out_dir: str | Path = "runs/libero",
    shard: tuple[int, int] = (0, 1),
    video: bool = False,
    fast_render: bool = False,
    max_steps: int | None = None,
    meta: dict | None = None,
    env_factory=None,
    seed_every_episode: bool = False,
    progress: bool = True,
    num_envs: int = 1,
    policy_per_env: bool = False,
    cameras: bool = True,
    video_dir: str | Path | None = None,
    video_episodes: int | None = None,
) -> dict:
    """Run (or continue) the protocol into ``out_dir``; return ``summarize`` of its log.
    ``max_steps`` replaces the per-suite step limit (not the protocol: for tests, timing).
    ``meta`` (policy path and digest, ensembling, ...) is recorded with the results and must
    match on resume. ``seed_every_episode`` calls ``env.seed(7)`` before every episode instead
    of once per task's env. ``env_factory(task)`` builds the environment (default ``make_env``;
    tests pass a fake). ``num_envs`` > 1 plays that many episodes at once in simulator processes
    (``vla0.sim.runner``; the same episode results): with the env seeded once per task, whole
    tasks go to the workers, with ``seed_every_episode`` single episodes. ``policy_per_env``: a
    model policy is copied into each simulator process and decodes there (``vla0.sim.runner``).
    ``cameras=False``: the simulation without a renderer, for a policy that reads no image (the
    scripted expert, a blind replay): the same episodes, faster, and no videos. Videos go to
    ``video_dir`` (default ``out_dir/videos``), of the first ``video_episodes`` episodes of each task
    (default all)."""
    check_policy(policy)
    if max_steps is not None and not 1 <= max_steps <= ENV_HORIZON - SETTLE_STEPS:
        raise UserError(f"max_steps must be in 1..{ENV_HORIZON - SETTLE_STEPS}, got {max_steps}")
    chosen = resolve_tasks(suites, tasks)
    pairs = work_items(chosen, episodes, shard, whole_tasks=not seed_every_episode)
    if not pairs:
        print(
            f"note: shard {shard[0]}/{shard[1]} has nothing to play: a shard plays whole tasks, and "
            f"there are {len(chosen)}",
            flush=True,
        )
    items = [
        WorkItem(t.suite, t.name, e, SEED, max_steps or step_limit(t.suite), (t.suite, t.index), t) for t, e in pairs
    ]
    if not cameras and (video or getattr(policy, "cameras", None)):
        raise UserError("this run needs the cameras (videos, or a policy that reads images): give cameras=True")
    settings = _settings(
        fast_render, max_steps, seed_every_episode, {**policy_identity(policy), **(meta or {})}, cameras
    )
    out = Path(out_dir)
    what = f"vla0 eval libero (shard {shard[0]}/{shard[1]})"
    sim = LiberoSim(fast_render, seed_every_episode, env_factory, cameras)
    return run_episodes(
        sim,
        policy,
        items,
        out,
        settings,
        what=what,
        video=video,
        progress=progress,
        write=lambda results: write_libero_results(out, results, settings),
        num_envs=num_envs,
        policy_per_env=policy_per_env,
        video_dir=video_dir,
        video_episodes=video_episodes,
    )


# ---------------------------------------------------------------- results


def paper_row(summary: dict) -> dict:
    """Success % per column of the paper's table; Avg only when all four suites are in."""
    suites = summary["suites"]
    row = {SUITES[s][0]: 100 * suites[s]["success_rate"] if s in suites else None for s in SUITES}
    four = [row[SUITES[s][0]] for s in PAPER_SUITES]
    row["Avg"] = sum(four) / 4 if None not in four else None
    return row


def libero_table(summary: dict, settings: dict) -> str:
    row = paper_row(summary)
    cols = ["Spatial", "Object", "Goal", "Long", "Avg"] + (["L-90"] if row["L-90"] is not None else [])
    fmt = lambda v: "-" if v is None else f"{v:.1f}"
    name = "/".join(Path(settings.get("policy", "ours")).parts[-2:])  # checkpoints are often .../NAME/last
    n = {SUITES[s][0]: summary["suites"][s]["episodes"] for s in summary["suites"] if s in SUITES}
    lines = [
        "| model | " + " | ".join(cols) + " |",
        "|---" * (len(cols) + 1) + "|",
        "| VLA-0 (paper) | " + " | ".join(fmt(PAPER_ROW.get(c)) for c in cols) + " |",
        f"| {name} | " + " | ".join(fmt(row[c]) for c in cols) + " |",
        "",
        "Episodes: " + ", ".join(f"{c} {n[c]}" for c in cols if c in n) + " (the full protocol: 500 per suite).",
    ]
    if settings.get("fast_render") or settings.get("max_steps"):
        lines.append(
            f"Not the faithful protocol: fast_render={settings.get('fast_render')}, max_steps={settings.get('max_steps')}."
        )
    pro = robustness_table(robustness(summary), {s: v[0] for s, v in SUITES.items()})
    if pro:
        lines += ["", "## Robustness (LIBERO-PRO perturbations)", "", pro]
    return "\n".join(lines) + "\n\n## Per task\n\n" + markdown_table(summary)


def write_libero_results(out_dir: str | Path, results: list[EpisodeResult], settings: dict) -> dict:
    """results.json (settings, summary, the paper-layout row, the robustness table of the LIBERO-PRO
    suites (``vla0.sim.libero_pro.robustness``), every episode) and results.md."""
    summary = summarize(results)
    meta = {
        "settings": settings,
        "table": paper_row(summary),
        "paper": PAPER_ROW,
        "robustness": robustness(summary),
        "decode": decode_rates(results),
    }
    summary = write_results(out_dir, results, meta)
    (Path(out_dir) / "results.md").write_text(libero_table(summary, settings))
    return summary


def merge(dirs: list[str | Path], out_dir: str | Path) -> dict:
    """Join the logs of several LIBERO output folders (shards, or runs of other tasks) into the new
    folder ``out_dir`` (``vla0.sim.merge``: equal settings, each episode once, nothing overwritten);
    folders of another shard layout, or whose ``run.json`` has no shard layout (their shards may hold single
    episodes of a task), are refused."""
    return merge_folders(dirs, out_dir, write_libero_results, check=_check_mergeable)


def _check_mergeable(folder: Path, settings: dict) -> None:
    if settings.get("suite") == "metaworld" or not {"seed", "settle_steps"} <= settings.keys():
        raise UserError(f"{folder} is not a LIBERO output folder (its {RUN_FILE} has no LIBERO settings)")
    if "shard_layout" not in settings and not settings.get("seed_every_episode"):
        raise UserError(
            f"{folder} has no shard_layout in its {RUN_FILE}, so its shards may hold single episodes "
            "of a task: its episodes may follow other episodes than the protocol's in their env; run "
            "it again into a new folder"
        )
