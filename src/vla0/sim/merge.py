"""Join output folders of ``vla0 eval`` (shards, or runs of other tasks) into one new folder.

    summary = merge_folders(["runs/s0", "runs/s1"], "runs/all", write_libero_results)

The checks are the same for every simulator: every input holds a ``run.json`` and the same one
(the same policy and settings, so that no table counts episodes of two policies or two
protocols together), no episode is in two inputs (a shard given twice, or overlapping runs,
would otherwise be counted once by chance of order), and the output folder is new: a folder
that holds results is refused before anything in it is touched. The simulator modules add
their own check (``vla0.sim.libero``: the shard layout) and write their own tables
(``write(out, results, settings)``). Video paths, relative to the folder that recorded them,
are rewritten relative to the output so that they keep working.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Sequence
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

from vla0.errors import UserError
from vla0.sim.identity import IDENTITY_FILE
from vla0.sim.results import EPISODES_FILE, RESULTS_FILE, TABLE_FILE, EpisodeLog, EpisodeResult
from vla0.storage.folders import identity_difference
from vla0.storage.lock import FolderLock
from vla0.storage.records import read_record, write_atomic, write_record

RESULT_FILES = (IDENTITY_FILE, EPISODES_FILE, RESULTS_FILE, TABLE_FILE)  # a folder with any of them holds results


def read_settings(folder: str | Path) -> dict:
    """The ``run.json`` of an output folder of ``vla0 eval``; UserError for any other folder."""
    folder = Path(folder)
    settings = read_record(folder / IDENTITY_FILE, fix="merge only output folders of vla0 eval")
    if settings is None:
        raise UserError(f"{folder} is not an output folder of vla0 eval (no {IDENTITY_FILE})")
    return settings


def merge_folders(
    dirs: Sequence[str | Path],
    out_dir: str | Path,
    write: Callable[[Path, list, dict], Any],
    check: Callable[[Path, dict], None] | None = None,
) -> Any:
    """Check ``dirs`` (``check(folder, settings)`` adds the simulator's own), write their episodes
    and ``run.json`` into the new folder ``out_dir``; return ``write(out, results, settings)``."""
    if not dirs:
        raise UserError("merge needs at least one output folder")
    out = Path(out_dir)
    refuse_results(out)  # before the lock: a folder that holds results is left untouched
    settings, first, source, combined = None, None, {}, {}
    for folder in map(Path, dirs):
        s = read_settings(folder)
        if check is not None:
            check(folder, s)
        if settings is None:
            settings, first = s, folder
        elif diff := identity_difference(settings, s):
            raise UserError(f"{folder} was run with other settings than {first}: {diff}")
        for r in EpisodeLog(folder).read():
            if r.key in source:
                raise UserError(
                    f"{source[r.key]} and {folder} both hold {r.suite} {r.task} episode {r.episode}: "
                    "each episode must come from one folder (was a shard given twice?)"
                )
            source[r.key], combined[r.key] = folder, _relocate_video(r, folder, out)
    with FolderLock(out, "vla0 eval merge"):
        refuse_results(out)  # again, now that no other process can write it
        write_record(out / IDENTITY_FILE, settings)
        results = sorted(combined.values(), key=lambda r: r.key)
        write_atomic(EpisodeLog(out).path, "".join(json.dumps(asdict(r)) + "\n" for r in results))
        return write(out, results, settings)


def refuse_results(out: Path) -> None:
    held = [name for name in RESULT_FILES if (out / name).exists()]
    if held:
        raise UserError(
            f"{out} already holds results ({', '.join(held)}); merge writes only into a new folder: "
            "give another --out (nothing was changed there)"
        )


def _relocate_video(r: EpisodeResult, folder: Path, out: Path) -> EpisodeResult:
    video = r.extra.get("video")
    if not video:
        return r
    return replace(r, extra={**r.extra, "video": os.path.relpath(folder / video, out)})
