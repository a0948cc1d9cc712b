"""What the expert-demonstration recorders share (``vla0 demos metaworld``, ``vla0 demos libero``).

    record = build_demos(out, settings, "vla0 demos libero", lambda staging: ...)   # all or nothing

A demo dataset is built in ``OUT.partial/dataset`` (``vla0.sim.metaworld.partial_folder``) under
that folder's lock and renamed to ``OUT`` when finished, so a kill never leaves a half-made
``OUT``; a finished ``OUT`` with the same settings is returned as it is, other settings are
refused in one line (``finished_demos``, ``unfinished_record``). Seeds are played in simulator
processes ahead of the writer and consumed in seed order (``played_in_order``), so N processes
make the dataset one process makes.

A recorder that resumes (LIBERO's: its episodes are slow) saves *checkpoints* of its LeRobot
dataset (``save_checkpoint``): the dataset is finalized (every parquet file closed, its footer
written), the files it then holds are listed with their sizes and mtimes, and the three metadata
files that lerobot rewrites in place as episodes are added (``meta/info.json``, ``meta/stats.json``,
``meta/tasks.parquet``) are copied aside. ``restore_checkpoint`` undoes whatever came after:
files not listed are deleted and the three copied back, so ``LeRobotDataset.resume`` appends to
exactly the checkpointed episodes. A listed file that changed (lerobot 0.6.1 writes a resumed
dataset's episodes to new files, never to old ones: the check is there in case a version does)
voids the checkpoint, and the recorder starts over.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import shutil
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from vla0.errors import UserError
from vla0.sim.metaworld import DEMOS_META_FILE, partial_folder
from vla0.storage.folders import claim, identity_difference
from vla0.storage.lock import FolderLock
from vla0.storage.records import read_record, write_record

WRITER_THREADS = 2  # PNG encoding overlaps rendering: ~1.6x faster demos on 2 cores
REWRITTEN = ("meta/info.json", "meta/stats.json", "meta/tasks.parquet")  # rewritten in place by lerobot
MANIFEST = "manifest.json"


def check_counts(episodes: int, num_envs: int) -> None:
    if episodes < 1:
        raise UserError(f"--episodes must be >= 1, got {episodes}")
    if num_envs < 1:
        raise UserError(f"--num-envs must be >= 1, got {num_envs}")


def build_demos(out: Path, settings: dict, what: str, record: Callable[[Path], dict]) -> dict:
    """The record of the finished dataset in ``out``: at once when ``out`` is complete (same
    settings), else ``record(staging)`` builds it in ``OUT.partial/dataset`` under the folder's
    lock (``what`` names the holder), and the finished dataset is moved to ``out``."""
    if finished_demos(out, settings) is not None:  # before the lock: a finished folder needs none
        return finished_demos(out, settings)
    work = partial_folder(out)
    with FolderLock(work, what):
        found = finished_demos(out, settings)  # another process may have finished it meanwhile
        if found is None:
            found = record(work / "dataset")
            if out.exists():
                out.rmdir()  # empty (checked): the finished dataset takes its place
            (work / "dataset").rename(out)
    shutil.rmtree(work, ignore_errors=True)
    return found


def finished_demos(out: Path, settings: dict) -> dict | None:
    """The record of a complete dataset made with ``settings`` in ``out``; None if ``out``
    is missing or empty; UserError for anything else there."""
    if not out.exists() or (out.is_dir() and not any(out.iterdir())):
        return None
    fix = "choose a new output folder"

    def refuse(old: dict, changed: list[str]) -> str:
        return f"{out} holds demos recorded with other settings: {identity_difference(old, settings, changed)}; {fix}"

    return claim(out, settings, DEMOS_META_FILE, refuse=refuse, section="settings", fix=fix,
                 missing=f"{out} already exists and is not empty (and is no dataset of this vla0 version); {fix}")


def unfinished_record(staging: Path, settings: dict) -> dict | None:
    """The record of the unfinished dataset in ``staging`` (made with ``settings``), None when
    there is none; other settings, or a folder that is no demo dataset, are refused in one line."""
    if not staging.exists():
        return None
    found = read_record(staging / DEMOS_META_FILE, fix=f"delete {staging.parent} to start over")
    old = None if found is None else found.get("settings", {})
    difference = old is not None and identity_difference(old, settings)
    if difference:
        raise UserError(
            f"{staging.parent} holds an unfinished demo dataset recorded with other settings: "
            f"{difference}; rerun with its settings, or delete "
            f"{staging.parent} to start over"
        )
    if old is None and not (staging / "meta" / "info.json").is_file():
        raise UserError(f"{staging} is not an unfinished vla0 demo dataset; delete it or choose another --out")
    return found


@contextlib.contextmanager
def quiet_dataset_bars():
    """No ``datasets`` progress bar (save_episode's ``Map`` bar, once per episode, under ours);
    given back as it was."""
    import datasets

    were_on = not datasets.are_progress_bars_disabled()
    datasets.disable_progress_bars()
    try:
        yield
    finally:
        if were_on:
            datasets.enable_progress_bars()


def simulator_pool(num_envs: int) -> ProcessPoolExecutor | None:
    """``num_envs`` spawned simulator processes (None for one: this process plays). Spawned, not
    forked: MuJoCo's GL contexts and torch's threads do not survive a fork."""
    if num_envs <= 1:
        return None
    return ProcessPoolExecutor(num_envs, mp_context=multiprocessing.get_context("spawn"), initializer=end_with_parent)


def end_with_parent() -> None:
    """On Linux, this process gets SIGTERM when its parent dies: a recorder or quickstart killed with
    SIGKILL takes its simulator processes with it instead of leaving them playing."""
    import signal
    import sys

    if sys.platform.startswith("linux"):
        import ctypes

        ctypes.CDLL(None).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def played_in_order(
    pool: ProcessPoolExecutor | None, ahead_n: int, play: Callable, calls: Iterable[tuple]
) -> Iterator[tuple]:
    """(args, play(*args)) for each argument tuple of ``calls``, in order. With a pool,
    ``ahead_n`` calls run at once while the caller consumes the one before; calls made but not
    consumed (the caller stopped) are dropped."""
    if pool is None:
        for args in calls:
            yield args, play(*args)
        return
    ahead: deque = deque()
    try:
        for args in calls:
            ahead.append((args, pool.submit(play, *args)))
            if len(ahead) > ahead_n:  # ahead_n playing while the caller writes the one before
                args, future = ahead.popleft()
                yield args, future.result()
        while ahead:
            args, future = ahead.popleft()
            yield args, future.result()
    finally:
        for _, future in ahead:
            future.cancel()


# ---------------------------------------------------------------- checkpoints of a LeRobot dataset


def _files(root: Path) -> dict[str, list[int]]:
    return {
        p.relative_to(root).as_posix(): [p.stat().st_size, p.stat().st_mtime_ns]
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def save_checkpoint(staging: Path, where: Path, record: dict) -> None:
    """Mark the *finalized* dataset in ``staging`` and ``record`` (written to its
    ``DEMOS_META_FILE`` too) as the point ``restore_checkpoint`` returns to. ``where``: a folder
    beside the dataset; the manifest is written last, atomically, so a kill leaves the last
    checkpoint or this one."""
    write_record(staging / DEMOS_META_FILE, record)
    step = (read_record(where / MANIFEST, fix=f"delete {where.parent} to start over") or {}).get("step", 0) + 1
    copies = where / str(step)
    shutil.rmtree(copies, ignore_errors=True)
    copied = [name for name in REWRITTEN if (staging / name).is_file()]
    for name in copied:
        (copies / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(staging / name, copies / name)
    files = {k: v for k, v in _files(staging).items() if k not in REWRITTEN and k != DEMOS_META_FILE}
    write_record(where / MANIFEST, {"step": step, "record": record, "files": files, "copied": copied})
    for old in where.iterdir():
        if old.is_dir() and old.name != str(step):
            shutil.rmtree(old, ignore_errors=True)


def restore_checkpoint(staging: Path, where: Path) -> tuple[dict | None, str]:
    """Put ``staging`` back to the last checkpoint: (its record, "") or, when there is none or
    it cannot be trusted, (None, why). Nothing is deleted unless the checkpoint is sound."""
    manifest = read_record(where / MANIFEST, fix=f"delete {where.parent} to start over")
    if manifest is None or not staging.is_dir():
        return None, "no episode was checkpointed"
    files, copies = manifest["files"], where / str(manifest["step"])
    now = _files(staging)
    changed = [k for k, v in files.items() if now.get(k) != v]
    if changed:
        return None, f"{changed[0]} changed after the last checkpoint"
    if any(not (copies / name).is_file() for name in manifest["copied"]):
        return None, f"the checkpoint's copies in {copies} are incomplete"
    for name in now:  # what came after the checkpoint, and the files copied back below
        if name not in files:
            (staging / name).unlink()
    for name in manifest["copied"]:
        shutil.copy2(copies / name, staging / name)
    for folder in sorted((p for p in staging.rglob("*") if p.is_dir()), key=lambda p: -len(p.parts)):
        with contextlib.suppress(OSError):
            folder.rmdir()  # the empty folders of what was removed
    write_record(staging / DEMOS_META_FILE, manifest["record"])
    return manifest["record"], ""
