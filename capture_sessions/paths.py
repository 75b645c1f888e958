"""Containment: the one rule for every relative path read from a session or an export.

A path a session names (a manifest row's ``rs_path``, ``gs_path``, ``raw_*_path``; the
session's own files; what a scan of its folders finds), or an export manifest lists, is
used only if it is a plain relative path (``/``-separated components, none empty, ``.`` or
``..``; no control character; at most ``MAX_PATH_CHARS``) that reaches its file without
passing a symbolic link. The recorder never makes a link, and a link is the one way a path
that looks inside could lead outside, so none is followed, wherever it points.

Files are opened component by component from the root with ``O_NOFOLLOW`` (a link swapped
in after a check is not followed either) and ``O_NONBLOCK`` (a FIFO does not hang the
reader). Writes go the same way: folders are created and opened beneath the root, new
files created with ``O_EXCL | O_NOFOLLOW``, and moves renamed between folder descriptors.
"""

from __future__ import annotations

import contextlib
import errno
import os
import stat
from collections.abc import Iterator, Sequence
from pathlib import Path

from .names import first_control_char, shown

MAX_PATH_CHARS = 1024
MAX_COMPONENT_BYTES = 255  # NAME_MAX of Linux file systems
PATH_RULE = "paths are relative, '/'-separated, without '..' and without symbolic links"
_DIR_FLAGS = os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW | os.O_CLOEXEC
_READ_FLAGS = os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC
_CREATE_FLAGS = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC


class SessionFileError(ValueError):
    """A file a session names cannot be used: the message says which, and why."""


class UnsafePathError(SessionFileError):
    """A path leads outside its root: absolute, ``..``, a symbolic link, NUL, too long."""


def path_parts(rel_path: object, what: str) -> tuple[str, ...]:
    """The components of ``rel_path`` if it is a plain relative path, else ``UnsafePathError``.

    ``what`` names the path in the message (``pair 3 rs_path``).
    """
    if not isinstance(rel_path, str):
        raise UnsafePathError(f"{what} is {shown(rel_path)}, not a path ({PATH_RULE})")
    parts = tuple(rel_path.split("/"))
    control = first_control_char(rel_path)
    if not rel_path:
        problem = "is empty"
    elif len(rel_path) > MAX_PATH_CHARS:
        problem = f"has {len(rel_path)} characters (at most {MAX_PATH_CHARS})"
    elif control is not None:
        problem = f"contains the control character U+{ord(control):04X}"
    elif rel_path.startswith("/"):
        problem = "is absolute"
    elif "\\" in rel_path:
        problem = "contains a backslash"
    elif any(part in ("", ".", "..") for part in parts):
        problem = "has an empty, '.' or '..' component"
    elif any(len(part.encode()) > MAX_COMPONENT_BYTES for part in parts):
        problem = f"has a component longer than {MAX_COMPONENT_BYTES} bytes"
    else:
        return parts
    raise UnsafePathError(f"{what} {shown(rel_path)} {problem} ({PATH_RULE})")


def _link_error(what: str, rel_path: str, link: str, target: str) -> UnsafePathError:
    """The error for a path that passes the symbolic link ``link`` (-> ``target``)."""
    return UnsafePathError(
        f"{what} {shown(rel_path)} passes the symbolic link {shown(link)} -> {shown(target)} "
        f"({PATH_RULE})"
    )


def check_beneath(root: Path, rel_path: object, what: str) -> Path:
    """``root / rel_path`` if the path is plain and passes no symbolic link on disk.

    Components that do not exist end the check (there is nothing to follow); whoever
    opens the path then finds it missing.
    """
    parts = path_parts(rel_path, what)
    path = root
    for part in parts:
        path = path / part
        try:
            mode = os.lstat(path).st_mode
        except OSError:
            break
        if stat.S_ISLNK(mode):
            link = path.relative_to(root).as_posix()
            raise _link_error(what, str(rel_path), link, os.readlink(path))
        if not stat.S_ISDIR(mode):
            break
    return root.joinpath(*parts)


def _open_dir(root: Path, parts: Sequence[str], rel_path: str, what: str, create: bool) -> int:
    """A descriptor of the folder ``root/parts...``, opened without following a link."""
    fd = os.open(root, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
    try:
        for depth, part in enumerate(parts):
            if create:
                with contextlib.suppress(FileExistsError):
                    os.mkdir(part, dir_fd=fd)
            try:
                child = os.open(part, _DIR_FLAGS, dir_fd=fd)
            except OSError as error:
                _raise_if_link(fd, part, error, what, rel_path, parts[: depth + 1])
                raise
            os.close(fd)
            fd = child
    except BaseException:
        os.close(fd)
        raise
    return fd


def _raise_if_link(
    dir_fd: int, name: str, error: OSError, what: str, rel_path: str, link_parts: Sequence[str]
) -> None:
    """Raise ``UnsafePathError`` if ``error`` came from ``name`` being a symbolic link."""
    if error.errno not in (errno.ELOOP, errno.ENOTDIR):
        return
    with contextlib.suppress(OSError):
        if stat.S_ISLNK(os.stat(name, dir_fd=dir_fd, follow_symlinks=False).st_mode):
            target = os.readlink(name, dir_fd=dir_fd)
            raise _link_error(what, rel_path, "/".join(link_parts), target) from None


def read_beneath(root: Path, rel_path: object, what: str, max_bytes: int | None = None) -> bytes:
    """The bytes of the regular file ``root/rel_path``, reached without following a link.

    ``SessionFileError`` (``UnsafePathError`` for a link or a bad path) names the path and
    the problem: missing, not a regular file, larger than ``max_bytes``, unreadable.
    """
    parts = path_parts(rel_path, what)
    name = shown(rel_path)
    try:
        dir_fd = _open_dir(root, parts[:-1], str(rel_path), what, create=False)
        try:
            try:
                fd = os.open(parts[-1], _READ_FLAGS, dir_fd=dir_fd)
            except OSError as error:
                _raise_if_link(dir_fd, parts[-1], error, what, str(rel_path), parts)
                raise
        finally:
            os.close(dir_fd)
        with open(fd, "rb", closefd=True) as f:
            info = os.fstat(f.fileno())
            if not stat.S_ISREG(info.st_mode):
                raise SessionFileError(f"{what} {name} is not a regular file")
            if max_bytes is not None and info.st_size > max_bytes:
                raise SessionFileError(
                    f"{what} {name} has {info.st_size} bytes, more than the {max_bytes} expected"
                )
            return f.read()
    except FileNotFoundError:
        raise SessionFileError(f"{what} {name} is missing") from None
    except OSError as error:
        raise SessionFileError(f"{what} {name} cannot be read: {error.strerror}") from None


def create_beneath(root: Path, rel_path: str, data: bytes) -> None:
    """Write ``data`` to the new file ``root/rel_path``, creating its folders beneath ``root``.

    Never follows a link and never replaces a file: an existing one raises
    ``FileExistsError``, a link on the way ``UnsafePathError``.
    """
    parts = path_parts(rel_path, "file")
    dir_fd = _open_dir(root, parts[:-1], rel_path, "file", create=True)
    try:
        fd = os.open(parts[-1], _CREATE_FLAGS, 0o644, dir_fd=dir_fd)
    finally:
        os.close(dir_fd)
    with open(fd, "wb", closefd=True) as f:
        f.write(data)


def remove_beneath(root: Path, rel_path: str, what: str) -> None:
    """Remove the file ``root/rel_path`` (a link itself, never what it points to); a missing
    file is fine. Then remove each of its folders below ``root`` that is left empty."""
    parts = path_parts(rel_path, what)
    for depth in range(len(parts), 0, -1):
        try:
            dir_fd = _open_dir(root, parts[: depth - 1], rel_path, what, create=False)
        except FileNotFoundError:
            continue
        try:
            if depth == len(parts):
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(parts[-1], dir_fd=dir_fd)
            else:
                os.rmdir(parts[depth - 1], dir_fd=dir_fd)
        except OSError as error:
            if error.errno in (errno.ENOTEMPTY, errno.EEXIST, errno.ENOENT):
                return
            raise
        finally:
            os.close(dir_fd)


def move_beneath(root: Path, rel_path: str, target_rel_path: str, what: str) -> str:
    """Rename ``root/rel_path`` to ``root/target_rel_path`` (``.1``, ``.2``... appended if
    taken), creating the target's folders; no link on either side is followed. Returns the
    target's relative path."""
    parts = path_parts(rel_path, what)
    target = path_parts(target_rel_path, what)
    source_fd = _open_dir(root, parts[:-1], rel_path, what, create=False)
    try:
        target_fd = _open_dir(root, target[:-1], target_rel_path, what, create=True)
        try:
            name, suffix = target[-1], 0
            while _exists(name, target_fd):
                suffix += 1
                name = f"{target[-1]}.{suffix}"
            os.rename(parts[-1], name, src_dir_fd=source_fd, dst_dir_fd=target_fd)
        finally:
            os.close(target_fd)
    finally:
        os.close(source_fd)
    return "/".join((*target[:-1], name))


def _exists(name: str, dir_fd: int) -> bool:
    """Whether ``name`` (a link counts as itself) is in the folder ``dir_fd``."""
    try:
        os.stat(name, dir_fd=dir_fd, follow_symlinks=False)
    except FileNotFoundError:
        return False
    return True


def walk_beneath(root: Path, rel_dir: str) -> Iterator[tuple[str, bool]]:
    """(relative path, is a link) of every file and link below ``root/rel_dir``, sorted per
    folder; folders are entered, links never (``rel_dir`` itself included)."""
    top = root / rel_dir
    try:
        if not stat.S_ISDIR(os.lstat(top).st_mode):
            return
    except OSError:
        return
    for dirpath, dirnames, filenames, dir_fd in os.fwalk(top, follow_symlinks=False):
        base = Path(dirpath).relative_to(root)
        for name in sorted(dirnames + filenames):
            try:
                mode = os.stat(name, dir_fd=dir_fd, follow_symlinks=False).st_mode
            except FileNotFoundError:
                continue  # gone since the folder was listed (a recorder's temp file renamed)
            if not stat.S_ISDIR(mode):
                yield (base / name).as_posix(), stat.S_ISLNK(mode)
