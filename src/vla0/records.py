"""The JSON record that says which settings made an output folder.

Every long job (an evaluation, an ablation, the quickstart) writes one into its folder and,
when it is started again on that folder, compares it with its own settings before any work:
the same settings resume, others are refused with one line naming the fields. This module is
the shared part: read a record (a broken one is one line, not a traceback), list the fields
that differ, and write it atomically (a kill mid-write must not leave a torn record that then
refuses every rerun). What a record means for a folder (resume, refuse, write) is
``vla0.folders.claim``; the wording of each refusal stays with its caller.
"""

from __future__ import annotations

import json
from collections.abc import Collection
from pathlib import Path

from vla0.errors import UserError


def read_record(path: Path, fix: str = "use another --out") -> dict | None:
    """The record at ``path``, or None when there is none."""
    if not path.is_file():
        return None
    try:
        record = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise UserError(f"{path} is not readable JSON ({e}): {fix}") from None
    if not isinstance(record, dict):
        raise UserError(f"{path} must hold a JSON object, got {type(record).__name__}: {fix}")
    return record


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
    """Write ``record`` to ``path`` through a temporary file and a rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(record, indent=2))
    tmp.replace(path)
