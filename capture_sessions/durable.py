"""Durable file I/O: atomic writes with fsync, directory fsync, disk-full detection, reserve.

A file is written to ``<name>.tmp`` beside its final name, fsync'ed and renamed; the
caller fsyncs the directory to make the rename durable. So a crash leaves either the
complete file or a stray ``.tmp``, never a truncated file under the final name.

Large files (raw frames) bypass the page cache: their bytes are gathered into a page-aligned
buffer kept per thread and written with ``O_DIRECT`` in one call (the last partial block
buffered), so the disk gets large aligned writes and the fsync has almost nothing left to
flush (docs/decisions/0005). A file system without ``O_DIRECT`` (tmpfs) gets buffered writes.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import mmap
import os
import sqlite3
import threading
import zlib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

TMP_SUFFIX = ".tmp"
RESERVE_BYTES = 256 * 1024  # freed on disk full so the stop record can still be written
_DISK_FULL_ERRNOS = (errno.ENOSPC, errno.EDQUOT)
_SQLITE_FULL = 13
DIRECT_IO_MIN_BYTES = 1 << 20  # files from this size on are written with O_DIRECT
DIRECT_IO_ALIGN_BYTES = 4096  # O_DIRECT offset, length and buffer alignment
_O_DIRECT = getattr(os, "O_DIRECT", 0)
_WRITE_FLAGS = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC
_direct_buffers = threading.local()  # .buffer: this thread's page-aligned mmap


def _aligned_buffer(n_bytes: int) -> mmap.mmap:
    """This thread's page-aligned write buffer, at least ``n_bytes`` (reused: no page faults)."""
    buffer = getattr(_direct_buffers, "buffer", None)
    if buffer is None or len(buffer) < n_bytes:
        if buffer is not None:
            buffer.close()
        size = -(-n_bytes // DIRECT_IO_ALIGN_BYTES) * DIRECT_IO_ALIGN_BYTES
        buffer = mmap.mmap(-1, size)
        _direct_buffers.buffer = buffer
    return buffer


def _write_all(fd: int, view: memoryview) -> None:
    """``os.write`` until all of ``view`` is written."""
    while view:
        view = view[os.write(fd, view) :]


def _open_direct(tmp: Path) -> int | None:
    """``tmp`` opened for O_DIRECT writing; None if its file system refuses O_DIRECT."""
    if not _O_DIRECT:
        return None
    try:
        return os.open(tmp, _WRITE_FLAGS | _O_DIRECT, 0o644)
    except OSError as exc:
        if exc.errno != errno.EINVAL:
            raise
        return None


def write_atomic(path: Path, chunks: Sequence[Any]) -> tuple[int, int]:
    """Write ``chunks`` to ``path`` via ``path.tmp`` + fsync + rename; return (bytes, crc32).

    On any error the temporary file is removed and the error re-raised; the caller fsyncs
    the directory to make the rename durable.
    """
    tmp = path.with_name(path.name + TMP_SUFFIX)
    views = [memoryview(chunk).cast("B") for chunk in chunks]
    size = sum(len(view) for view in views)
    fd = _open_direct(tmp) if size >= DIRECT_IO_MIN_BYTES else None
    direct = fd is not None
    if fd is None:
        fd = os.open(tmp, _WRITE_FLAGS, 0o644)
    crc = 0
    try:
        if direct:
            crc = _write_direct(fd, views, size)
        else:
            for view in views:
                crc = zlib.crc32(view, crc)
                _write_all(fd, view)
        os.fsync(fd)
    except BaseException:
        os.close(fd)
        unlink_quietly(tmp)
        raise
    os.close(fd)
    os.rename(tmp, path)
    return size, crc


def _write_direct(fd: int, views: list[memoryview], size: int) -> int:
    """Gather ``views`` into the aligned buffer, write it with O_DIRECT; return the crc32.

    The whole blocks go in one O_DIRECT write; the last partial block after clearing
    O_DIRECT on ``fd`` (O_DIRECT needs whole blocks).
    """
    buffer = _aligned_buffer(size)
    offset = 0
    for view in views:
        buffer[offset : offset + len(view)] = view
        offset += len(view)
    data = memoryview(buffer)[:size]
    try:
        crc = zlib.crc32(data)
        whole = size - size % DIRECT_IO_ALIGN_BYTES
        _write_all(fd, data[:whole])
        fcntl.fcntl(fd, fcntl.F_SETFL, fcntl.fcntl(fd, fcntl.F_GETFL) & ~_O_DIRECT)
        _write_all(fd, data[whole:])
    finally:
        data.release()
    return crc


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
