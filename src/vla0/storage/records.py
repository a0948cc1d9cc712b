"""The JSON record that says which settings made an output folder.

Every long job (an evaluation, an ablation, the quickstart) writes one into its folder and,
when it is started again on that folder, compares it with its own settings before any work:
the same settings resume, others are refused with one line naming the fields. This module is
the shared part: read a record (a broken one is one line, not a traceback: ``read_json``, which
also reads the JSON of checkpoints, model folders and datasets), list the fields that differ,
and write it atomically (``write_atomic``, which every file vla0 rewrites in place goes through: a
kill mid-write must not leave a torn record that then refuses every rerun). What a record means for a folder (resume, refuse, write) is
``vla0.storage.folders.claim``; the wording of each refusal stays with its caller.
"""

from __future__ import annotations

import json
import os
from collections.abc import Collection
from pathlib import Path

from vla0.errors import UserError


def read_json(path: Path, fix: str | None = None, *, need_object: bool = False, unreadable: str = "is not valid JSON"):
    """The JSON value in ``path``, or one line naming the file: ``PATH is not valid JSON: ERROR``, or
    with ``fix`` ``PATH is not valid JSON (ERROR): FIX``; with ``need_object`` anything but an object
    is ``PATH must hold a JSON object, got list`` (``: FIX``). ``unreadable`` words the first."""
    try:
        value = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise UserError(f"{path} {unreadable} ({e}): {fix}" if fix else f"{path} {unreadable}: {e}") from e
    if need_object and not isinstance(value, dict):
        tail = f": {fix}" if fix else ""
        raise UserError(f"{path} must hold a JSON object, got {type(value).__name__}{tail}")
    return value


def read_record(path: Path, fix: str = "use another --out") -> dict | None:
    """The record at ``path`` (a JSON object), or None when there is none."""
    if not path.is_file():
        return None
    return read_json(path, fix, need_object=True, unreadable="is not readable JSON")


def differing_fields(old: dict, new: dict, ignore: Collection[str] = (), missing_ok: bool = False) -> list[str]:
    """The fields whose values differ, ``new``'s order first; a field absent on one side counts as
    None, or, with ``missing_ok``, is not compared when ``old`` lacks it (a record written before
    the field existed, whose run had the field's default)."""
    new = json.loads(json.dumps(new))  # tuples -> lists, as a record reads back
    keys = list(new) + [k for k in old if k not in new]
    if missing_ok:
        keys = [k for k in keys if k in old]
    return [k for k in keys if k not in ignore and old.get(k) != new.get(k)]


def write_record(path: Path, record: dict) -> None:
    """Write ``record`` to ``path`` atomically (``write_atomic``), making its folder if need be."""
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, json.dumps(record, indent=2))


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file beside it and a rename: a reader sees the
    old file or the new one, never a torn one, even if the writer is killed mid-write. The temporary
    name holds the process id, so processes writing the same file at once do not share one."""
    path = Path(path)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
