"""One writer per folder: an advisory lock that names the process holding it.

    with FolderLock(out, "vla0 train"):
        ...  # only this process writes into out

The lock is ``fcntl.flock`` on ``<folder>/.vla0.lock``: the kernel releases it when the
holder dies (SIGKILL included), so a crashed run never leaves a stale lock behind. The
file records the holder's pid, host and command line so that the refusal can say who it is.
A filesystem that has no locks (NFSv3 without lockd, Lustre mounted ``noflock``) is named in
one warning line and the folder is used without the lock.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import shutil
import socket
import sys
from pathlib import Path

from vla0.errors import UserError
from vla0.storage.folders import not_a_folder

LOCK_FILE = ".vla0.lock"
# flock's answers on a filesystem without locks (rather than "held by another process")
NO_LOCKS = {errno.ENOLCK, errno.ENOSYS, errno.EOPNOTSUPP, errno.EINVAL}


class FolderLock:
    def __init__(self, folder: str | Path, what: str = "vla0"):
        self.folder = Path(folder)
        self.what = what
        self._fd: int | None = None

    def acquire(self) -> FolderLock:
        where = not_a_folder(self.folder)
        if where is not None:
            raise UserError(f"{self.folder} {where}, not a folder: choose another folder")
        self.folder.mkdir(parents=True, exist_ok=True)
        path = self.folder / LOCK_FILE
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise UserError(
                f"{self.folder} is in use by {_holder(path)}; wait for it to finish or choose another folder"
            ) from None
        except OSError as e:
            os.close(fd)
            if e.errno not in NO_LOCKS:
                raise
            # The folder is still usable; refusing would leave such a cluster no way to train at all.
            print(
                f"warning: cannot lock {self.folder}: its filesystem ({filesystem_of(self.folder)}) has no file "
                f"locks ({errno.errorcode[e.errno]}); going on without the one-writer check, so start no "
                "second run on this folder",
                file=sys.stderr,
            )
            return self
        os.ftruncate(fd, 0)
        os.write(
            fd,
            json.dumps(
                {"pid": os.getpid(), "host": socket.gethostname(), "what": self.what, "command": " ".join(sys.argv)}
            ).encode(),
        )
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


def filesystem_of(folder: Path) -> str:
    """``"TYPE at MOUNT"`` for the mount holding ``folder`` (from /proc/self/mounts), or "unknown"."""
    target = os.path.realpath(folder)
    best = None
    try:
        with open("/proc/self/mounts") as f:
            for line in f:
                fields = line.split()
                if len(fields) < 3:
                    continue
                mount = fields[1].replace("\\040", " ")
                inside = target == mount or target.startswith(mount.rstrip("/") + "/")
                if inside and (best is None or len(mount) >= len(best[0])):
                    best = (mount, fields[2])
    except OSError:
        return "unknown"
    return f"{best[1]} at {best[0]}" if best else "unknown"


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
