"""An output folder belongs to what made it: the one claim every long job makes on its folder.

    with FolderLock(out, "vla0 eval metaworld"):    # one writer (vla0.storage.lock)
        claim(out, identity, "run.json", refuse=...)  # out holds only this identity's work
        ...

A job (an evaluation, an ablation, the quickstart, a demo dataset) records what made the folder
(its *identity*: every setting that changes results) in a JSON file there on its first run.
Started again on that folder, it compares its own identity with the record before any work:
the same identity resumes, another is refused with one line (``refuse`` words it for its
command: which job, which fields), so that results of two settings are never counted together.
The claim is made under the folder's lock (``vla0.storage.lock.FolderLock``), held for the whole run.

Reading and writing the record (a broken one is one line, a write is atomic) is
``vla0.storage.records``; this module decides what a record means for a folder. It knows no job.
"""

from __future__ import annotations

from collections.abc import Callable, Collection
from pathlib import Path

from vla0.errors import UserError
from vla0.storage.records import differing_fields, read_record, write_record

# (the record found, the fields that differ, new's order first) -> the one line of the refusal
Refusal = Callable[[dict, list[str]], str]


def claim(folder: str | Path, identity: dict, identity_file: str, *, refuse: Refusal, missing: str | None = None,
          rewrite: bool = False, empty: Callable[[Path], bool] | None = None, section: str | None = None,
          ignore: Collection[str] = (), missing_ok: bool = False, fix: str = "use another --out") -> dict | None:
    """Check ``folder`` against ``identity``; return the record found there (None when there was none).

    - a record that differs (``differing_fields(record, identity, ignore, missing_ok)``): refused with
      ``refuse(record, fields)``;
    - the same: nothing is written, unless ``rewrite`` (the record then takes the new values of the
      ``ignore``d fields and of the fields it lacked);
    - no record: refused with ``missing`` when that is given, else ``identity`` is written;
    - ``empty(folder)`` true (the folder holds no results yet): ``identity`` is written, whatever
      was recorded before (a run that ended before its first result resumes with other settings).

    ``section``: the identity is the record's field of that name (a record without it counts as none;
    ``refuse`` gets that field).
    ``fix`` ends the line that a broken record, or a file where the folder should be, gives.
    """
    folder = Path(folder)
    where = not_a_folder(folder)
    if where is not None:
        raise UserError(f"{folder} {where}, not a folder: {fix}")
    path = folder / identity_file
    if empty is not None and empty(folder):
        write_record(path, identity)
        return None
    record = read_record(path, fix=fix)
    found = record if section is None or record is None else record.get(section)
    if found is None:
        if missing is not None:
            raise UserError(missing)
        write_record(path, identity)
        return None
    changed = differing_fields(found, identity, ignore=ignore, missing_ok=missing_ok)
    if changed:
        raise UserError(refuse(found, changed))
    if rewrite:
        write_record(path, identity)
    return record


def identity_difference(old: dict, new: dict, changed: list[str] | None = None) -> str | None:
    """'field: old vs new' for the first field that differs (new's order first), or None.
    ``changed``: the differing fields, when the caller has them (``differing_fields``)."""
    diffs = differing_fields(old, new) if changed is None else changed
    if not diffs:
        return None
    k = diffs[0]
    more = f" (and {', '.join(diffs[1:])})" if diffs[1:] else ""
    return f"{k} was {old.get(k)!r}, now {new.get(k)!r}{more}"


def blocking_file(path: str | Path) -> Path | None:
    """The file that stands where ``path`` or a folder above it should be (None: ``path`` can be a folder)."""
    path = Path(path).absolute()
    found = next((p for p in (path, *path.parents) if p.exists()), None)
    return found if found is not None and not found.is_dir() else None


def not_a_folder(path: str | Path) -> str | None:
    """'is a file' or 'is below X, which is a file' when ``path`` cannot be a folder, else None."""
    blocker = blocking_file(path)
    if blocker is None:
        return None
    return "is a file" if blocker == Path(path).absolute() else f"is below {blocker}, which is a file"
