"""One writer per folder: an advisory lock that names the process holding it.

    with FolderLock(out, "vla0 train"):
        ...  # only this process writes into out

The lock is ``fcntl.flock`` on ``<folder>/.vla0.lock``: the kernel releases it when the
holder dies (SIGKILL included), so a crashed run never leaves a stale lock behind. The
file records the holder's pid, host and command line so that the refusal can say who it is.
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import socket
import sys
from pathlib import Path

from vla0.errors import UserError

LOCK_FILE = ".vla0.lock"


class FolderLock:
    def __init__(self, folder: str | Path, what: str = "vla0"):
        self.folder = Path(folder)
        self.what = what
        self._fd: int | None = None

    def acquire(self) -> FolderLock:
        self.folder.mkdir(parents=True, exist_ok=True)
        path = self.folder / LOCK_FILE
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise UserError(f"{self.folder} is in use by {_holder(path)}; wait for it to finish or choose another folder") from None
        os.ftruncate(fd, 0)
        os.write(fd, json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "what": self.what,
                                 "command": " ".join(sys.argv)}).encode())  # fmt: skip
        os.fsync(fd)
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> FolderLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def _holder(path: Path) -> str:
    try:
        info = json.loads(path.read_text() or "{}")
    except (OSError, ValueError):
        info = {}
    if not info:
        return "another process"
    return f"{info.get('what', 'vla0')} (pid {info.get('pid')} on {info.get('host')}: {info.get('command', '')[:200]})"


def partial_path(out: Path) -> Path:
    """Where this process builds ``out`` before renaming it into place (``.OUT.partial-PID``):
    concurrent writers never share one."""
    return out.parent / f".{out.name}.partial-{os.getpid()}"


def remove_stale_partials(out: Path) -> None:
    """``partial_path`` folders of processes that are gone (killed mid-way), and this process's own."""
    for path in out.parent.glob(f".{out.name}.partial-*"):
        pid = path.name.rsplit("-", 1)[-1]
        if not pid.isdigit():
            continue
        try:
            alive = int(pid) != os.getpid() and (os.kill(int(pid), 0) is None)
        except ProcessLookupError:
            alive = False
        except PermissionError:  # another user's process
            alive = True
        if not alive:
            shutil.rmtree(path, ignore_errors=True)
