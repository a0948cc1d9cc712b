"""A LeRobot dataset found and opened, every failure one line: a local folder or a hub id
(``find_dataset``: an unfinished or damaged local dataset names the file; a dataset in a format
older than v3.0 says how to convert it), and ``load_lerobot``, whose failures keep their cause.
"""

from __future__ import annotations

from pathlib import Path

from vla0.errors import UserError, one_line
from vla0.storage.records import read_json, read_record

DAMAGED = "the dataset folder is damaged"  # ends the line that a broken file of a local dataset gives


def find_dataset(name: str) -> tuple[str, Path | None]:
    """(repo id, local root or None for a hub id) of the dataset ``name``; a local one checked whole."""
    repo_id, root = _resolve_source(name)
    if root is not None:
        check_version(_read_info(root), name)
        _check_files(root)
    return repo_id, root


def _resolve_source(name: str) -> tuple[str, Path | None]:
    path = Path(name).expanduser()
    partial = path.with_name(path.name + ".partial")
    if not path.exists() and partial.is_dir():
        raise UserError(f"dataset {name} is not finished: `vla0 demos` was recording it in {partial} and was "
                        "killed or failed; rerun that command")  # fmt: skip
    if path.exists():
        _check_complete(path)
        if not (path / "meta" / "info.json").is_file():
            raise UserError(f"{name} is not a LeRobot dataset folder (meta/info.json is missing)")
        return f"local/{path.resolve().name}", path.resolve()
    if name.startswith((".", "/", "~")) or name.count("/") != 1:
        raise UserError(f"dataset {name!r} not found: no such folder, and not a hub id of the form owner/name")
    return name, None


def _check_complete(root: Path) -> None:
    """A dataset that vla0 is still writing (or that a killed writer left) says so in its record."""
    record = root / "meta" / "vla0_demos.json"
    complete = (read_record(record, fix=DAMAGED) or {}).get("complete", True)
    if complete is False:
        raise UserError(f"dataset {root} is unfinished (complete: false in {record}); rerun the `vla0 demos` "
                        "command that made it")  # fmt: skip


def _read_info(root: Path) -> dict:
    path = root / "meta" / "info.json"
    info = read_json(path, fix=DAMAGED)
    if not isinstance(info, dict):
        raise UserError(f"{path} is not a LeRobot info file (a JSON object is expected)")
    return info


def _check_files(root: Path) -> None:
    """Name the damaged file of a local dataset before lerobot fails on it without saying which."""
    import pyarrow.parquet as pq

    for path in sorted((root / "meta").glob("*.json")):
        read_json(path, fix=DAMAGED)
    data = sorted((root / "data").rglob("*.parquet"))
    if not data:
        raise UserError(f"dataset folder {root} has no data files (data/**/*.parquet)")
    for path in [root / "meta" / "tasks.parquet", *sorted((root / "meta" / "episodes").rglob("*.parquet")), *data]:
        if not path.exists():
            continue  # lerobot names what it misses
        try:
            pq.read_metadata(path)  # the footer only: cheap, and what truncation destroys
        except Exception as e:
            raise UserError(f"{path} is not a readable parquet file ({type(e).__name__}: {one_line(e)}); it is "
                            "damaged or was never finished (an interrupted recording)") from e  # fmt: skip


def _chain(e: BaseException) -> list[BaseException]:
    """``e`` and the exceptions behind it (``__cause__``, else ``__context__``), outermost first."""
    out = [e]
    while (nxt := out[-1].__cause__ or out[-1].__context__) is not None and nxt not in out:
        out.append(nxt)
    return out


def _cause_text(e: BaseException) -> str:
    """``Type: first line`` of ``e``, plus that of its innermost cause where there is one."""
    inner = _chain(e)[-1]
    text = f"{type(e).__name__}: {one_line(e)}"
    return text + (f" (caused by {type(inner).__name__}: {one_line(inner)})" if inner is not e else "")


def _old_format_message(name: str, version: str) -> str:
    return (
        f"dataset {name} is in LeRobot format {version}; vla0 reads v3.0. Convert it with lerobot's converter "
        "(`python -m lerobot.scripts.convert_dataset_v21_to_v30 --repo-id <id>`; v2.0 data needs lerobot's "
        "v2.0->v2.1 step first), or use the same data already in v3.0 (LIBERO: `lerobot/libero` is "
        "physical-intelligence/libero in v3.0)."
    )


def check_version(info: dict, name: str) -> None:
    version = str(info.get("codebase_version", "?"))
    if not version.startswith("v3"):
        raise UserError(_old_format_message(name, version))


_HUB_MODULES = ("huggingface_hub", "requests", "httpx", "httpcore", "urllib3")


def load_lerobot(repo_id: str, root: Path | None, name: str | None = None, **kwargs):
    """``LeRobotDataset(repo_id, root, **kwargs)``; a failure becomes one line that keeps its cause."""
    import traceback

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    name = name or (str(root) if root else repo_id)
    try:
        return LeRobotDataset(repo_id, root=root, **kwargs)
    except UserError:
        raise
    except Exception as e:  # the hub is unreachable, the id is wrong, files are missing or damaged
        chain = _chain(e)
        # lerobot refuses pre-v3 data from its version check (for v2.0 with a NotImplementedError)
        if any("BackwardCompatibilityError" in (f.line or "") for x in chain for f in traceback.extract_tb(x.__traceback__)):
            raise UserError(_old_format_message(name, "older than v3.0")) from e
        hub = [x for x in chain if type(x).__module__.startswith(_HUB_MODULES)]
        if root is None and hub:  # a hub id and a relative path look alike: a mistyped folder ends up here
            raise UserError(f"dataset {name!r} not found: no such folder (and as a hub id it could not be "
                            f"fetched: {type(hub[0]).__name__}: {one_line(hub[0])})") from e  # fmt: skip
        where = f"folder {root}" if root else f"hub id {repo_id}"
        raise UserError(
            f"cannot open the LeRobot dataset ({where}): {_cause_text(e)} (vla0 --debug shows the traceback)"
        ) from e
