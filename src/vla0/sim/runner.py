"""The one episode loop every simulator shares: folder claim, lock, resumable log, progress,
videos and the policy's decode counters.

    results = run_episodes(sim, policy, items, out_dir, identity, what="vla0 eval metaworld")

A simulator module (``vla0.sim.metaworld``, ``vla0.sim.libero``) turns its protocol into a
list of ``WorkItem``s and a ``Simulator`` (build an environment, play one episode); this
module does everything around that and knows neither simulator nor model. ``policy`` is
anything with ``reset()`` and ``act(obs)``, or a callable ``task -> policy`` for per-task
scripted policies.

``num_envs=N`` plays N episodes at once, each in a simulator process of its own (spawned, so
that MuJoCo's EGL contexts and torch's threads are never forked). A model policy (one with
``predict_chunks``) stays in this process: at every step the observations of the N envs go
into one batched decode call over the envs that need a new chunk, and each env keeps its own
ensembler, action queue and previous chunk (``vla0.policy_base.EpisodeStream``), so every
episode gets the actions, and the decode counters, it gets with N = 1. Scripted policies are
sent to the workers and run there; so is a copy of a model policy with ``policy_per_env``
(one observation per decode call, in N processes side by side: faster on a CPU with a core
per env, where one batched call leaves the other cores idle while it runs). Episodes that
share an environment in sequence (LIBERO's env seeded once per task: later episodes follow
from earlier ones) stay together in one worker, in order; independent ones are spread over
the workers.

``resolve_shard`` reads ``--shard`` from the launcher's environment (torchrun's RANK and
WORLD_SIZE, or a SLURM array's SLURM_ARRAY_TASK_ID and SLURM_ARRAY_TASK_COUNT) when it is not given.

An output folder belongs to what produced it: ``identity`` (the policy's name or
checkpoint digest, its model's device type and dtype, and every setting that changes
results) is written to ``run.json`` on
the first run, and a later run whose identity differs is refused with the first field
that differs, so that episodes of two policies are never counted together. One writer
at a time: the folder is locked (``vla0.lock.FolderLock``) for the whole run.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import os
import pickle
import struct
import sys
import time
import traceback
from collections import deque
from collections.abc import Callable, Hashable, Mapping, Sequence
from dataclasses import asdict, dataclass
from multiprocessing.connection import wait
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from vla0.errors import UserError
from vla0.folders import claim, identity_difference
from vla0.lock import FolderLock
from vla0.policy_base import EpisodeStream, refill
from vla0.sim.results import EPISODES_FILE, EpisodeLog, EpisodeResult

IDENTITY_FILE = "run.json"
# kept by vla0.policy.Policy: chunks and their repairs, then the decode statistics (vla0.decode.DecodeStats)
POLICY_COUNTERS = ("calls", "repaired_calls", "failed_calls",
                   "model_calls", "generated_tokens", "forward_passes", "accepted_draft_tokens")  # fmt: skip
WARN_FAILED = 0.10  # more failed decodes than this and the summary warns
DIGEST_SAMPLE = 1 << 16  # bytes of weights read at three places per file: different training steps differ


@dataclass(frozen=True)
class WorkItem:
    suite: str
    task: str  # the name logged
    episode: int  # index within its task
    seed: int
    max_steps: int  # the episode's step limit (the progress bar counts steps)
    env_key: Hashable  # consecutive items with the same key share one environment
    payload: Any = None  # what the simulator needs to play it (a LIBERO task, ...)

    @property
    def key(self) -> tuple[str, str, int]:
        return (self.suite, self.task, self.episode)


class Simulator(Protocol):
    fps: int  # of the videos
    # (optional) True when an episode does not depend on those played before it in its env:
    # then num_envs > 1 may spread one env_key's items over several workers
    independent_episodes: bool

    def make_env(self, item: WorkItem): ...  # has close()

    def play(self, env, policy, item: WorkItem, on_step: Callable[[], None],
             frames: list | None) -> tuple[bool, int, dict]: ...  # (success, steps, extra)

    def video_name(self, item: WorkItem, success: bool) -> str: ...


# ---------------------------------------------------------------- what produced a folder


def checkpoint_identity(folder: str | Path) -> dict:
    """A checkpoint's path and a digest of its config, its weights' headers (names, shapes,
    dtypes) and three small samples of each weights file: cheap, and two training steps differ."""
    if not Path(folder).expanduser().is_dir():
        return {"policy": str(folder)}  # a hub id: its name is all there is
    folder = Path(folder).expanduser().resolve()
    h = hashlib.sha256()
    for name in ("vla0_config.json", "model.safetensors.index.json", "adapter_config.json"):
        if (folder / name).is_file():
            h.update(name.encode() + (folder / name).read_bytes())
    for path in sorted(folder.glob("*.safetensors")):
        size = path.stat().st_size
        with open(path, "rb") as f:
            (n,) = struct.unpack("<Q", f.read(8))
            h.update(path.name.encode() + f.read(min(n, size)))
            for at in (8 + n, (8 + n + size) // 2, max(8 + n, size - DIGEST_SAMPLE)):
                f.seek(at)
                h.update(f.read(DIGEST_SAMPLE))
    return {"policy": str(folder), "policy_digest": h.hexdigest()[:16]}


def policy_identity(policy) -> dict:
    """The name of a policy passed as an object (or a factory), its ensembling, and for a model
    policy where its weights live and in what precision (``model_placement``)."""
    one = policy if hasattr(policy, "act") else None
    name = getattr(policy, "__qualname__", None) or type(policy).__qualname__
    identity = {"policy": name}
    config = getattr(getattr(one, "ensembler", None), "config", None)
    if config is not None:
        identity.update(ensemble_identity(config))
    identity.update(model_placement(one))
    return identity


def model_placement(policy) -> dict:
    """``{"device": "cuda", "dtype": "bfloat16"}`` of a model policy, local or served (its
    ``metadata``, as ``vla0.policy.Policy.metadata`` and ``vla0 serve`` give it); {} for a scripted
    one. bf16 on a GPU and fp32 on a CPU decode different actions, so their episodes never share a
    folder. The device's type only: under torchrun every rank has its own cuda:N, and the shards must merge."""
    meta = getattr(policy, "metadata", None)
    if not isinstance(meta, dict) or "device" not in meta:
        return {}
    return {"device": meta["device"], "dtype": meta.get("dtype")}


def ensemble_identity(config) -> dict:
    return {"ensemble": config.mode, "execute_steps": config.execute_steps, "max_chunks": config.max_chunks}


def claim_folder(out: Path, identity: dict) -> None:
    """Record ``identity`` in a folder without episodes yet; refuse a folder whose episodes something else made."""
    identity = json.loads(json.dumps(identity))  # tuples -> lists, as read back

    def refuse(old: dict, changed: list[str]) -> str:
        return f"{out} holds episodes made by another run: {identity_difference(old, identity, changed)}; use another --out"

    claim(out, identity, IDENTITY_FILE, refuse=refuse, empty=lambda folder: not EpisodeLog(folder).read(),
          missing=f"{out} holds episodes but no {IDENTITY_FILE} (an older vla0 made it), so nothing "
                  "says what produced them; use another --out")  # fmt: skip


# ---------------------------------------------------------------- which shard


# the launchers whose environment says which shard a process is: (rank variable, count variable, name)
SHARD_LAUNCHERS = (("RANK", "WORLD_SIZE", "torchrun"),
                   ("SLURM_ARRAY_TASK_ID", "SLURM_ARRAY_TASK_COUNT", "a SLURM job array"))  # fmt: skip


def is_shard(i: int, n: int) -> bool:
    return n >= 1 and 0 <= i < n


def check_shard(shard: tuple[int, int]) -> tuple[int, int]:
    """``shard`` = (i, n) with 0 <= i < n, or one line."""
    i, n = shard
    if not is_shard(i, n):
        raise UserError(f"shard must be i/n with 0 <= i < n, got {i}/{n}")
    return i, n


def parse_shard(text: str) -> tuple[int, int]:
    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise UserError(f"--shard must look like i/n (e.g. 0/8), got {text!r}") from None
    return check_shard((i, n))


def resolve_shard(text: str | None, environ: Mapping[str, str] = os.environ) -> tuple[tuple[int, int], str]:
    """``--shard i/n`` if given, else the launcher's: torchrun's RANK/WORLD_SIZE, or a SLURM job
    array's SLURM_ARRAY_TASK_ID/SLURM_ARRAY_TASK_COUNT (less SLURM_ARRAY_TASK_MIN, so that
    ``--array=1-8`` gives 0/8 .. 7/8), else 0/1 -> ((i, n), where it came from)."""
    if text is not None:
        return parse_shard(text), "--shard"
    found = []
    for rank, count, name in SHARD_LAUNCHERS:
        if (rank in environ) != (count in environ):
            have, lack = (rank, count) if rank in environ else (count, rank)
            raise UserError(f"{have} is set but {lack} is not: cannot tell this process's shard; give --shard i/n")
        if rank not in environ:
            continue
        try:
            i, n = int(environ[rank]), int(environ[count])
            if rank.startswith("SLURM"):
                i -= int(environ.get("SLURM_ARRAY_TASK_MIN", 0))
        except ValueError:
            raise UserError(f"{rank}={environ[rank]!r} and {count}={environ[count]!r} are not a shard (integers "
                            "expected); give --shard i/n") from None  # fmt: skip
        if not is_shard(i, n):
            raise UserError(f"{rank}/{count} give shard {i}/{n}, not i/n with 0 <= i < n; give --shard i/n")
        found.append(((i, n), f"{rank}/{count} ({name})"))
    if len(found) == 2 and found[0][0] != found[1][0]:
        (a, wa), (b, wb) = found
        raise UserError(f"{wa} say shard {a[0]}/{a[1]} but {wb} say {b[0]}/{b[1]}; give --shard i/n")
    return found[0] if found else ((0, 1), "default")


def shard_line(shard: tuple[int, int], source: str) -> str:
    return f"shard {shard[0]}/{shard[1]} (from {source})"


# ---------------------------------------------------------------- the loop


def run_episodes(sim: Simulator, policy, items: Sequence[WorkItem], out_dir: str | Path, identity: dict, *,
                 what: str, write: Callable[[list[EpisodeResult]], Any] | None = None, video: bool = False,
                 video_dir: str | Path | None = None, progress: bool = True, num_envs: int = 1,
                 video_episodes: int | None = None, policy_per_env: bool = False):
    """Play every item not yet in ``out_dir``'s log; return ``write(results)`` (default: the results),
    ``results`` being those of ``items`` (``asked_results``), not every episode the folder holds.

    Videos go to ``video_dir`` (default ``out_dir/videos``), named by ``sim.video_name``; with
    ``video_episodes`` only episodes whose index is below it get one (the first N of each task).
    ``num_envs`` > 1 plays that many episodes at once (see the module docstring); a model policy
    decodes for all of them in batches here, or with ``policy_per_env`` a copy of it runs in each
    simulator process (one observation per call, as with ``num_envs`` 1: on a CPU with a core per
    env the model calls then run side by side)."""
    if num_envs < 1:
        raise UserError(f"--num-envs must be >= 1, got {num_envs}")
    from tqdm import tqdm

    out = Path(out_dir)
    videos = VideoRequest(Path(video_dir) if video_dir is not None else out / "videos", video_episodes) if video else None
    with FolderLock(out, what):
        claim_folder(out, identity)
        log = EpisodeLog(out)
        finished = {r.key: r for r in log.read()}
        todo = []
        for item in items:
            done = finished.get(item.key)
            if done is not None and done.seed != item.seed:
                raise UserError(f"{out} already holds {item.task} episode {item.episode} with seed {done.seed}, "
                                f"not {item.seed}; use another --out")  # fmt: skip
            if done is None:
                todo.append(item)
        print(f"{what}: {len(items)} episodes, {len(items) - len(todo)} already done in {out}", flush=True)
        bar = tqdm(total=sum(i.max_steps for i in todo), desc=what.removeprefix("vla0 "), unit="step",
                   disable=not progress, dynamic_ncols=True)  # fmt: skip
        per_task = isinstance(policy, type) or not hasattr(policy, "act")  # a class is a factory too

        def record(item, success, steps, extra, seconds, counts, video_path):
            nonlocal played, wins
            bar.total -= item.max_steps - steps  # an episode that ends early frees its remaining steps
            extra = {**extra, "seconds": seconds, **counts}
            if video_path is not None:
                extra["video"] = os.path.relpath(video_path, out)
            log.append(EpisodeResult(item.suite, item.task, item.episode, item.seed, success, steps, extra))
            played, wins = played + 1, wins + success
            bar.set_postfix_str(f"episodes {played}/{len(todo)}, success {wins}/{played}", refresh=True)

        played = wins = 0
        try:
            if num_envs > 1 and len(todo) > 1:
                _play_vectorised(sim, policy, todo, num_envs, record, bar, videos, policy_per_env)
            else:
                _play_serially(sim, policy, per_task, todo, record, bar, videos)
        finally:
            bar.close()
        results = asked_results(out, items, log.read())
        returned = write(results) if write is not None else results
    rates = decode_rates(results)
    if rates is not None:
        print(rates_line(rates), flush=True)
    return returned


def asked_results(out: Path, items: Sequence[WorkItem], logged: Sequence[EpisodeResult]) -> list[EpisodeResult]:
    """The results of exactly the episodes asked for, in their order: a rerun with fewer episodes
    (or tasks) than the folder holds reports what it asked, not the folder's larger count. The log
    keeps every episode (``vla0 eval merge`` joins logs); a line says how many were left out."""
    by_key = {r.key: r for r in logged}
    results = [by_key[item.key] for item in items if item.key in by_key]
    others = len(by_key) - len(results)
    if others:
        print(f"{out} also holds {others} episodes this run did not ask for: results.json counts the "
              f"{len(results)} asked ({EPISODES_FILE} keeps all)", flush=True)  # fmt: skip
    return results


def _play_serially(sim: Simulator, policy, per_task: bool, todo: Sequence[WorkItem], record, bar, videos):
    env = env_key = task = task_policy = None
    try:
        for item in todo:
            if env is None or item.env_key != env_key:
                if env is not None:
                    env.close()
                env, env_key = sim.make_env(item), item.env_key
            if task_policy is None or (per_task and item.task != task):
                task, task_policy = item.task, policy(item.task) if per_task else policy
            record(item, *play_item(sim, env, task_policy, item, lambda: bar.update(1), videos))
    finally:
        if env is not None:
            env.close()


@dataclass(frozen=True)
class VideoRequest:
    """Where videos go, and which episodes get one (index below ``episodes``; None: every one)."""

    folder: Path
    episodes: int | None = None

    def wants(self, item: WorkItem) -> bool:
        return self.episodes is None or item.episode < self.episodes


def play_item(sim: Simulator, env, policy, item: WorkItem, on_step, videos: VideoRequest | None) -> tuple:
    """One episode -> (success, steps, extra, seconds, the policy's counter deltas, video path or None)."""
    before = counters(policy)
    frames = [] if videos is not None and videos.wants(item) else None
    t0 = time.time()
    success, steps, extra = sim.play(env, policy, item, on_step, frames)
    seconds = round(time.time() - t0, 2)
    counts = {k: v - before[k] for k, v in counters(policy).items()}
    path = None
    if frames:
        path = videos.folder / sim.video_name(item, success)
        write_video(path, frames, sim.fps)
    return success, steps, extra, seconds, counts, path


# ---------------------------------------------------------------- N envs at once


def is_model_policy(policy) -> bool:
    """A policy whose chunks can be batched over envs here (``vla0.policy.Policy``)."""
    return hasattr(policy, "predict_chunks") and hasattr(policy, "ensembler") and hasattr(policy, "act")


class _RemotePolicy:
    """A worker's stand-in for the model policy: ``act`` asks the main process and waits."""

    def __init__(self, conn):
        self.conn = conn

    def reset(self) -> None:
        self.conn.send(("reset",))

    def act(self, obs: dict):
        self.conn.send(("act", obs))
        return self.conn.recv()


def _worker(conn, sim: Simulator, policy, videos: VideoRequest | None, threads: int | None = None) -> None:
    """A simulator process: plays the items it is sent, one at a time, until it is sent None.
    ``policy`` None: the model's actions come from the main process; else a policy (or ``task ->
    policy`` factory) that runs here, a model's with ``threads`` torch threads."""
    if threads is not None:
        import torch

        torch.set_num_threads(threads)
    per_task = policy is not None and (isinstance(policy, type) or not hasattr(policy, "act"))
    task_policy = _RemotePolicy(conn) if policy is None else None
    env = env_key = task = None
    try:
        while (item := conn.recv()) is not None:
            if env is None or item.env_key != env_key:
                if env is not None:
                    env.close()
                env, env_key = sim.make_env(item), item.env_key
            if policy is not None and (task_policy is None or (per_task and item.task != task)):
                task, task_policy = item.task, policy(item.task) if per_task else policy
            conn.send(("done", *play_item(sim, env, task_policy, item, lambda: None, videos)))
    except (EOFError, KeyboardInterrupt, BrokenPipeError):
        pass  # the main process is gone or stopping: nothing to report to
    except BaseException as e:
        user = isinstance(e, UserError)
        conn.send(("error", str(e) if user else traceback.format_exc(), user))
    finally:
        if env is not None:
            env.close()


@dataclass
class _Slot:
    """One worker process, seen from the main process."""

    process: Any
    conn: Any
    stream: Any  # EpisodeStream, when the model runs here
    unit: deque  # the rest of the items it plays in sequence
    item: WorkItem | None = None
    obs: dict | None = None  # waiting for its action
    counts: dict | None = None  # decode counters of its episode


def work_units(todo: Sequence[WorkItem], independent: bool) -> deque:
    """What one worker plays in sequence: each item alone when episodes are independent, else the
    runs of consecutive items that share an environment (their order matters)."""
    units: deque = deque()
    for item in todo:
        if independent or not units or units[-1][-1].env_key != item.env_key:
            units.append(deque([item]))
        else:
            units[-1].append(item)
    return units


def _play_vectorised(sim: Simulator, policy, todo: Sequence[WorkItem], num_envs: int, record, bar, videos,
                     policy_per_env: bool = False):
    model = is_model_policy(policy) and not policy_per_env  # batched here; else it runs in the workers
    threads = None  # a model copied into the workers decodes with this process's torch threads
    if is_model_policy(policy) and policy_per_env and "torch" in sys.modules:
        threads = sys.modules["torch"].get_num_threads()
    if not model:
        try:
            pickle.dumps(policy)
        except Exception:
            raise UserError(f"--num-envs: the policy {type(policy).__name__} cannot be sent to simulator processes; "
                            "give a picklable policy or a task -> policy factory") from None  # fmt: skip
    units = work_units(todo, bool(getattr(sim, "independent_episodes", False)))
    ctx = multiprocessing.get_context("spawn")  # no fork: EGL contexts and torch threads do not survive it
    slots: list[_Slot] = []
    try:
        for _ in range(min(num_envs, len(units))):
            here, there = ctx.Pipe()
            process = ctx.Process(target=_worker, args=(there, sim, None if model else policy, videos, threads),
                                  daemon=True)  # fmt: skip
            process.start()
            there.close()
            stream = EpisodeStream(policy.ensembler.config) if model else None
            slots.append(_Slot(process, here, stream, deque()))
        for slot in slots:
            _next(slot, units)
        while busy := [s for s in slots if s.item is not None]:
            for conn in wait([s.conn for s in busy if s.obs is None]):
                slot = next(s for s in busy if s.conn is conn)
                _receive(slot, record, bar)
                if slot.item is None:
                    _next(slot, units)
            ready = [s for s in slots if s.item is not None]
            if ready and all(s.obs is not None for s in ready):
                _step(policy, ready, bar)
    finally:  # idle workers stop; busy ones (this run failed or was interrupted) are stopped
        for slot in slots:
            if slot.item is not None:
                slot.process.terminate()
                continue
            try:
                slot.conn.send(None)
            except (BrokenPipeError, OSError):
                pass
        for slot in slots:
            slot.process.join(timeout=30)
            if slot.process.is_alive():
                slot.process.terminate()


def _next(slot: _Slot, units: deque) -> None:
    """Send the slot its next item: the rest of its unit, else a new unit, else nothing (idle)."""
    if not slot.unit and units:
        slot.unit = units.popleft()
    if slot.unit:
        slot.item = slot.unit.popleft()
        slot.counts = {k: 0 for k in POLICY_COUNTERS}
        slot.conn.send(slot.item)


def _receive(slot: _Slot, record, bar) -> None:
    try:
        message = slot.conn.recv()
    except EOFError:
        raise RuntimeError(f"the simulator process playing {slot.item.task} episode {slot.item.episode} died "
                           f"(exit code {slot.process.exitcode})") from None  # fmt: skip
    kind = message[0]
    if kind == "reset":
        slot.stream.reset()
        slot.counts = {k: 0 for k in POLICY_COUNTERS}
    elif kind == "act":
        slot.obs = message[1]
    elif kind == "done":
        success, steps, extra, seconds, counts, path = message[1:]
        record(slot.item, success, steps, extra, seconds, counts if slot.stream is None else slot.counts, path)
        if slot.stream is None:
            bar.update(steps)
        slot.item = None
    else:  # "error"
        text, user = message[1:]
        if user:
            raise UserError(text)
        raise RuntimeError(f"the simulator process playing {slot.item.task} episode {slot.item.episode} failed:\n{text}")


def _step(policy, ready: list[_Slot], bar) -> None:
    """Every busy env waits for its action: one decode call for those that need a new chunk."""
    need = refill(policy, [s.stream for s in ready], [s.obs for s in ready])
    results = getattr(policy, "last_results", None) or [None] * len(need)
    for i, result, stats in zip(need, results, policy.last_stats):
        counts = {"calls": 1, "repaired_calls": int(result.repaired), "failed_calls": int(result.failed),
                  **asdict(stats)}  # fmt: skip
        for k, v in counts.items():
            ready[i].counts[k] += v
    for slot in ready:
        action = slot.stream.act(slot.obs)
        slot.obs = None
        slot.conn.send(action)
        bar.update(1)


def counters(policy) -> dict[str, int]:
    return {k: int(getattr(policy, k)) for k in POLICY_COUNTERS if hasattr(policy, k)}


def decode_rates(results: Sequence[EpisodeResult]) -> dict | None:
    """Model calls and how many outputs were repaired / failed to decode, over ``results``;
    None when the policy keeps no counters (scripted policies)."""
    logged = [r.extra for r in results if "calls" in r.extra]
    calls = sum(e["calls"] for e in logged)
    if not calls:
        return None
    repaired = sum(e.get("repaired_calls", 0) for e in logged)
    failed = sum(e.get("failed_calls", 0) for e in logged)
    return {"calls": calls, "repaired_calls": repaired, "failed_calls": failed,
            "repair_rate": repaired / calls, "failure_rate": failed / calls}  # fmt: skip


def rates_line(rates: dict) -> str:
    line = (f"model outputs: {rates['calls']} calls, {100 * rates['repair_rate']:.1f}% repaired, "
            f"{100 * rates['failure_rate']:.1f}% failed to decode")  # fmt: skip
    if rates["failure_rate"] > WARN_FAILED:
        line += (f"\nwarning: {rates['failed_calls']} of {rates['calls']} model outputs failed to decode into "
                 "actions: the checkpoint is not writing action text (untrained, or another prompt/codec?)")
    return line


def write_video(path: Path, frames: list[np.ndarray], fps: int) -> None:
    """H.264 mp4 through PyAV (MPEG-4 where libx264 is missing); odd sides are cropped to even."""
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), mode="w") as container:
        stream = container.add_stream("libx264" if "libx264" in av.codecs_available else "mpeg4", rate=fps)
        height, width = (n // 2 * 2 for n in frames[0].shape[:2])  # yuv420p needs even sides
        stream.height, stream.width, stream.pix_fmt = height, width, "yuv420p"
        for image in frames:
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(image[:height, :width]), format="rgb24")
            container.mux(stream.encode(frame))
        container.mux(stream.encode())
