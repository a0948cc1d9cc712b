"""Placing another folder's file (a release's weights, a checkpoint's) into a new folder, safely.

A hard link is one file under two names, so an in-place write into either name changes both:
transformers' ``save_pretrained`` truncates and rewrites ``config.json``, ``generation_config.json``
and the processor's files of the folder it is given (safetensors 0.8 replaces the weights file
instead, older versions wrote it in place too). So a file is copied by default: a reflink where the file system can
(btrfs, XFS, bcachefs, ZFS 2.2+: no extra disk, and a later write changes only the copy), else
the bytes. ``link=True`` hard-links it (no extra disk on any file system) and takes the write
permission off that one file, the original's name included, so that a save into either folder
fails instead of writing through. Root ignores permissions: with links, never save into the folder.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import shutil
import stat
from pathlib import Path

LINKED, REFLINKED, COPIED = "hard-linked", "reflinked", "copied"
LINK_RISK = (
    "hard links share one file with the original, so an in-place save into either folder would rewrite both; "
    "the linked files are made read-only (the originals too, and root ignores that): save into another "
    "folder"
)


def place(src: Path, dst: Path, link: bool = False) -> str:
    """``src`` (a symlink is followed: a hub cache holds symlinks to blobs) as the new file ``dst``;
    returns how: LINKED (only with ``link``, read-only then), REFLINKED or COPIED."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    target = Path(src).resolve()
    if link:
        try:
            os.link(target, dst)
        except OSError:  # another file system, or links not allowed: a copy instead
            pass
        else:
            mode = stat.S_IMODE(os.stat(target).st_mode)
            with contextlib.suppress(OSError):  # another user's file (a shared hub cache): left as it is
                os.chmod(target, mode & ~(stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH))
            return LINKED
    return copy_file(target, dst)


def copy_file(src: Path, dst: Path) -> str:
    """A copy of ``src``'s bytes at ``dst`` (a new file, writable whatever ``src``'s mode): REFLINKED
    when the file system clones it, else COPIED."""
    with open(src, "rb") as fin, open(dst, "xb") as fout:
        clone = getattr(fcntl, "FICLONE", None)  # Linux, Python 3.12+
        if clone is not None:
            try:
                fcntl.ioctl(fout.fileno(), clone, fin.fileno())
                return REFLINKED
            except OSError:  # ext4, tmpfs, another file system: no clones
                pass
    shutil.copyfile(src, dst)  # sendfile where it can: the kernel copies
    return COPIED
