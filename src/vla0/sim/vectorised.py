"""``num_envs`` > 1: N episodes at once, each in a simulator process of its own.

The processes are spawned, so that MuJoCo's EGL contexts and torch's threads are never
forked. A model policy (one with ``predict_chunks``) stays in this process: at every step the
observations of the N envs go into one batched decode call over the envs that need a new
chunk, and each env keeps its own ensembler, action queue and previous chunk
(``vla0.policy.stream.EpisodeStream``), so every episode gets the actions, and the decode
counters, it gets with N = 1. Scripted policies are sent to the workers and run there; so is a
copy of a model policy with ``policy_per_env``. Episodes that share an environment in sequence
stay together in one worker, in order (``work_units``); independent ones are spread over the
workers.
"""

from __future__ import annotations

import multiprocessing
import pickle
import sys
import traceback
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from multiprocessing.connection import wait
from typing import Any

from vla0.errors import UserError
from vla0.policy.stream import EpisodeStream, refill
from vla0.sim.counters import POLICY_COUNTERS, chunk_counters
from vla0.sim.episode import Simulator, VideoRequest, WorkItem, play_item


def is_model_policy(policy) -> bool:
    """A policy whose chunks can be batched over envs here (``vla0.policy.local.Policy``)."""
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


def play_vectorised(sim: Simulator, policy, todo: Sequence[WorkItem], num_envs: int, record, bar, videos,
                     policy_per_env: bool = False):
    model = is_model_policy(policy) and not policy_per_env  # batched here; else it runs in the workers
    threads = None  # a model copied into the workers decodes with this process's torch threads
    if is_model_policy(policy) and policy_per_env and "torch" in sys.modules:
        threads = sys.modules["torch"].get_num_threads()
    if not model:
        try:
            pickle.dumps(policy)
        except Exception:
            raise UserError(
                f"--num-envs: the policy {type(policy).__name__} cannot be sent to simulator processes; "
                "give a picklable policy or a task -> policy factory"
            ) from None
    units = work_units(todo, bool(getattr(sim, "independent_episodes", False)))
    ctx = multiprocessing.get_context("spawn")  # no fork: EGL contexts and torch threads do not survive it
    slots: list[_Slot] = []
    try:
        for _ in range(min(num_envs, len(units))):
            here, there = ctx.Pipe()
            process = ctx.Process(
                target=_worker, args=(there, sim, None if model else policy, videos, threads), daemon=True
            )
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
        raise RuntimeError(
            f"the simulator process playing {slot.item.task} episode {slot.item.episode} died "
            f"(exit code {slot.process.exitcode})"
        ) from None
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
    for i, result in refill(policy, [s.stream for s in ready], [s.obs for s in ready]).items():
        for k, v in chunk_counters(result).items():
            ready[i].counts[k] += v
    for slot in ready:
        action = slot.stream.act(slot.obs)
        slot.obs = None
        slot.conn.send(action)
        bar.update(1)
