"""Durable file I/O: atomic writes with fsync, directory fsync, disk-full detection, reserve.

A file is written to ``<name>.tmp`` beside its final name, fsync'ed and renamed; the
caller fsyncs the directory to make the rename durable. So a crash leaves either the
complete file or a stray ``.tmp``, never a truncated file under the final name.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import sqlite3
import zlib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

TMP_SUFFIX = ".tmp"
RESERVE_BYTES = 256 * 1024  # freed on disk full so the stop record can still be written
_DISK_FULL_ERRNOS = (errno.ENOSPC, errno.EDQUOT)
_SQLITE_FULL = 13


def write_atomic(path: Path, chunks: Sequence[Any]) -> tuple[int, int]:
    """Write ``chunks`` to ``path`` via ``path.tmp`` + fsync + rename; return (bytes, crc32).

    On any error the temporary file is removed and the error re-raised; the caller fsyncs
    the directory to make the rename durable.
    """
    tmp = path.with_name(path.name + TMP_SUFFIX)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o644)
    size = crc = 0
    try:
        for chunk in chunks:
            view = memoryview(chunk).cast("B")
            crc = zlib.crc32(view, crc)
            while view:
                written = os.write(fd, view)
                view = view[written:]
                size += written
        os.fsync(fd)
    except BaseException:
        os.close(fd)
        unlink_quietly(tmp)
        raise
    os.close(fd)
    os.rename(tmp, path)
    return size, crc


def write_json_atomic(path: Path, document: Mapping[str, Any]) -> None:
    """Write ``document`` as JSON to ``path`` atomically (temp file, fsync, rename, dir fsync)."""
    text = json.dumps(document, indent=2, allow_nan=False) + "\n"
    unlink_quietly(path.with_name(path.name + TMP_SUFFIX))
    write_atomic(path, [text.encode()])
    fsync_dir(path.parent)


def unlink_quietly(path: Path) -> None:
    """Remove ``path`` if it exists, ignoring errors (cleanup after a failure)."""
    with contextlib.suppress(OSError):
        os.unlink(path)


def fsync_dir(path: Path) -> None:
    """fsync a directory so renames and creations inside it are durable."""
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def free_bytes(path: Path) -> int | None:
    """Bytes available to this user on the file system holding ``path`` (None: unknown)."""
    try:
        st = os.statvfs(path)
    except OSError:
        return None
    return st.f_bavail * st.f_frsize


def is_disk_full(exc: BaseException) -> bool:
    """True for ENOSPC/EDQUOT from the OS and SQLITE_FULL from SQLite."""
    if isinstance(exc, OSError):
        return exc.errno in _DISK_FULL_ERRNOS
    return isinstance(exc, sqlite3.Error) and getattr(exc, "sqlite_errorcode", None) == _SQLITE_FULL


def reserve_space(path: Path, n_bytes: int = RESERVE_BYTES) -> None:
    """Pre-allocate a file of ``n_bytes``; deleting it on disk full frees room for a last write."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o644)
    try:
        os.posix_fallocate(fd, 0, n_bytes)
    finally:
        os.close(fd)
