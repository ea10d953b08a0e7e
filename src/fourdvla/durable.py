"""Durable replacement of files and folders: after a crash, a kill or a power cut a reader finds
the old version or the new one, never a part of one.

``os.replace`` alone is atomic against a crash of the process but not against a power cut: the
new file's data and the rename itself may still be in the page cache, so after a reboot the
name can point at an empty file, or the rename can be lost. Hence the order here: write a
temporary sibling, fsync it (for a folder: every file and folder in it), rename it into place,
then fsync the parent folder, which holds the rename. No project imports: the data and train
packages both use it.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path


def fsync_file(path: str | Path) -> None:
    with open(path, "rb") as f:  # Linux syncs a file's data through any descriptor of it
        os.fsync(f.fileno())


def fsync_dir(path: str | Path) -> None:
    """fsync a folder: its entries (created, renamed, removed names) reach the disk."""
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_tree(root: str | Path) -> None:
    """fsync every file and folder under ``root`` and ``root`` itself, each folder after what
    it holds."""
    for folder, _, files in os.walk(root, topdown=False):
        for name in files:
            fsync_file(os.path.join(folder, name))
        fsync_dir(folder)


def replace_file(tmp: str | Path, path: str | Path) -> None:
    """Rename the finished file ``tmp`` onto ``path``: its data synced first, the rename after."""
    fsync_file(tmp)
    os.replace(tmp, path)
    fsync_dir(Path(path).parent)


def write_atomic(path: str | Path, data: str | bytes) -> None:
    """Write a small file through a temporary sibling (one per process, so several processes
    may write the same file at once; the last rename wins)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_bytes(data.encode() if isinstance(data, str) else data)
        replace_file(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def replace_dir(tmp: str | Path, path: str | Path) -> None:
    """Rename the finished folder ``tmp`` onto ``path``, replacing a folder already there.

    POSIX renames a folder only onto an empty one, so an old ``path`` is first renamed aside to
    ``.<name>.old`` and removed after the new one is in place; a crash in between leaves both
    complete folders, the new one still at ``tmp``.
    """
    tmp, path = Path(tmp), Path(path)
    fsync_tree(tmp)
    old = path.with_name(f".{path.name}.old")
    if path.exists():
        shutil.rmtree(old, ignore_errors=True)
        os.replace(path, old)
    os.replace(tmp, path)
    fsync_dir(path.parent)
    shutil.rmtree(old, ignore_errors=True)
