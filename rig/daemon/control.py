"""The daemon's control API: one JSON request and one JSON reply per Unix-socket connection.

The socket lives in ``$XDG_RUNTIME_DIR/rig/`` (else ``/tmp/rig-$UID/``), in a directory
only its owner can enter, and is itself owner-only. Both ends check that directory
(:func:`check_socket_dir`): the daemon does not serve, and a client does not connect,
through a symbolic link or a directory another user owns or can write to, and a client
connects only to a socket its own user made. The server bounds what a client can hold:
the request line must arrive within ``read_timeout_s``, at most ``max_connections`` are
served at once (more are refused with a message) and a client that goes away is one log
line. A client retries briefly while the listen backlog is full.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import socket
import socketserver
import stat
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

MAX_MESSAGE_BYTES = 1 << 20
LISTEN_BACKLOG = 128
MAX_CONNECTIONS = 64
READ_TIMEOUT_S = 5.0  # for the whole request line: a client writes it as it connects
WRITE_TIMEOUT_S = 5.0
CONNECT_RETRY_S = 5.0  # a client retries a full listen backlog this long
MALFORMED = "malformed request: expected one line of a JSON object with a 'command'"

log = logging.getLogger(__name__)


class ControlError(Exception):
    """The daemon could not be reached or answered with an error."""


def default_socket_path() -> Path:
    """``$XDG_RUNTIME_DIR/rig/rig.sock``, else ``/tmp/rig-$UID/rig.sock``."""
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    base = Path(runtime) / "rig" if runtime else Path(f"/tmp/rig-{os.getuid()}")
    return base / "rig.sock"


def check_socket_dir(directory: Path, uid: int | None = None, *, tighten: bool = False) -> None:
    """Refuse a socket directory another user could control; ControlError with the fix.

    It must be a directory (not a symbolic link) owned by ``uid`` (default: this process's
    user) with mode 0700. ``tighten`` (the daemon) makes a directory of its own that others
    can read but not write 0700 instead of refusing it.
    """
    uid = os.getuid() if uid is None else uid
    info = os.lstat(directory)
    where = f"the socket directory {directory}"
    elsewhere = "choose another --socket (or set XDG_RUNTIME_DIR)"
    if stat.S_ISLNK(info.st_mode):
        raise ControlError(
            f"{where} is a symbolic link (to {os.readlink(directory)}): another user may have "
            f"put it there to take over the rig's control socket. Remove it, or {elsewhere}"
        )
    if not stat.S_ISDIR(info.st_mode):
        raise ControlError(f"{where} is not a directory: remove it, or {elsewhere}")
    if info.st_uid != uid:
        raise ControlError(
            f"{where} belongs to uid {info.st_uid}, not to uid {uid}: that user could replace "
            f"the rig's control socket. Remove it (as that user or root), or {elsewhere}"
        )
    mode = stat.S_IMODE(info.st_mode)
    if tighten and mode & 0o077 and not mode & 0o022:
        os.chmod(directory, 0o700)
    elif mode & 0o077:
        raise ControlError(
            f"{where} has mode {mode:04o}: other users can enter it"
            + (" and may have replaced the socket" if mode & 0o022 else "")
            + f". Remove it and start the daemon again (it makes it 0700), or {elsewhere}"
        )


def check_socket_path(path: Path, uid: int | None = None) -> None:
    """Before connecting: ``path`` is a socket of ``uid``'s in a directory only it controls.

    Nothing at ``path`` is not an error here (connecting then says there is no daemon).
    """
    uid = os.getuid() if uid is None else uid
    try:
        info = os.lstat(path)
    except FileNotFoundError:
        return
    check_socket_dir(path.parent, uid)
    if not stat.S_ISSOCK(info.st_mode) or info.st_uid != uid:
        raise ControlError(
            f"{path} is not a socket of uid {uid}'s (a {stat.filemode(info.st_mode)} of uid "
            f"{info.st_uid}): not connecting. Remove it, or stop the daemon that made it"
        )


def request(socket_path: Path, command: str, timeout_s: float = 30.0, **args: Any) -> dict:
    """Send one command to the daemon and return its reply; ControlError on failure."""
    message = json.dumps({"command": command, **args}).encode() + b"\n"
    try:
        check_socket_path(socket_path)
        with _connect(socket_path, timeout_s) as conn:
            conn.sendall(message)
            data = _read_line(conn, time.monotonic() + timeout_s, limit=None)
    except (FileNotFoundError, ConnectionRefusedError):
        raise ControlError(
            f"no rig daemon at {socket_path}: start one with `rig daemon --config FILE` "
            "(or pass --socket)"
        ) from None
    except OSError as error:
        raise ControlError(f"rig daemon at {socket_path}: {error}") from None
    try:
        reply = json.loads(data)
    except ValueError:
        raise ControlError(f"rig daemon at {socket_path} sent a malformed reply") from None
    if not isinstance(reply, dict) or not reply.get("ok"):
        error = reply.get("error") if isinstance(reply, dict) else None
        raise ControlError(error or "the daemon refused the request")
    return reply


def _connect(path: Path, timeout_s: float) -> socket.socket:
    """A connection to ``path``, retried with back-off while the listen backlog is full."""
    deadline = time.monotonic() + min(CONNECT_RETRY_S, timeout_s)
    pause = 0.005
    while True:
        conn = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        conn.settimeout(timeout_s)
        try:
            conn.connect(str(path))
        except BlockingIOError:  # EAGAIN: the backlog is full
            conn.close()
            if time.monotonic() + pause > deadline:
                raise
            time.sleep(pause)
            pause = min(pause * 2, 0.2)
            continue
        except BaseException:
            conn.close()
            raise
        return conn


def _read_line(
    conn: socket.socket, deadline: float, limit: int | None = MAX_MESSAGE_BYTES
) -> bytes:
    """Bytes up to the first newline, or to end of file; TimeoutError after ``deadline``.

    ValueError when ``limit`` bytes (None: no limit) come without a newline.
    """
    data = bytearray()
    while b"\n" not in data:
        if limit is not None and len(data) > limit:
            raise ValueError(f"no newline within {limit} bytes")
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise TimeoutError("timed out")
        conn.settimeout(remaining)
        chunk = conn.recv(65536)
        if not chunk:
            break
        data += chunk
    return bytes(data.split(b"\n", 1)[0])


def prepare_socket_path(path: Path) -> None:
    """Make (or check) the socket's directory and clear a stale socket.

    ControlError when the directory is not safe or a live daemon serves ``path``.
    """
    if not os.path.lexists(path.parent):
        path.parent.mkdir(parents=True, mode=0o700)
    check_socket_dir(path.parent, tighten=True)
    if path.exists() or path.is_symlink():
        try:
            request(path, "ping", timeout_s=1.0)
        except ControlError:
            path.unlink()  # a stale socket from a daemon that died (or not ours)
        else:
            raise ControlError(f"a rig daemon is already running at {path}; stop it first")


class ControlServer(socketserver.ThreadingMixIn, socketserver.UnixStreamServer):
    """Serves ``handler(command, args) -> reply dict`` on an owner-only Unix socket."""

    daemon_threads = True
    request_queue_size = LISTEN_BACKLOG

    def __init__(
        self,
        path: Path,
        handler: Callable[[str, dict], dict],
        *,
        read_timeout_s: float = READ_TIMEOUT_S,
        max_connections: int = MAX_CONNECTIONS,
    ) -> None:
        prepare_socket_path(path)
        self.path = path
        self.handler = handler
        self.read_timeout_s = read_timeout_s
        self.max_connections = max_connections
        self._slots = threading.BoundedSemaphore(max_connections)
        old_umask = os.umask(0o177)
        try:
            super().__init__(str(path), _Connection)
        finally:
            os.umask(old_umask)
        os.chmod(path, 0o600)

    def process_request(self, request: socket.socket, client_address: Any) -> None:
        """Serve in a thread of its own once a slot is free; refuse after ``read_timeout_s``.

        Connections beyond the cap wait in the listen backlog meanwhile; a slot frees at
        the latest when its client's read timeout passes.
        """
        if not self._slots.acquire(timeout=self.read_timeout_s):
            log.warning("control connection refused: %d connections open", self.max_connections)
            _refuse(request, _busy(self.max_connections))
            self.shutdown_request(request)
            return
        try:
            super().process_request(request, client_address)
        except BaseException:
            self._slots.release()
            raise

    def process_request_thread(self, request: socket.socket, client_address: Any) -> None:
        """Serve one connection, then free its slot."""
        try:
            super().process_request_thread(request, client_address)
        finally:
            self._slots.release()

    def handle_error(self, request: Any, client_address: Any) -> None:
        """One log line, not a traceback (the client already has its reply or is gone)."""
        log.warning("control connection failed: %r", sys.exc_info()[1])

    def reply_to(self, line: bytes) -> dict:
        """The reply to one request line."""
        try:
            message = json.loads(line)
        except (ValueError, RecursionError):
            return {"ok": False, "error": MALFORMED}
        if not isinstance(message, dict) or not isinstance(message.get("command"), str):
            return {"ok": False, "error": MALFORMED}
        command = message.pop("command")
        try:
            return {"ok": True, **self.handler(command, message)}
        except Exception as error:  # every failure goes back to the client as a message
            return {"ok": False, "error": str(error) or type(error).__name__}

    def server_close(self) -> None:
        """Close and remove the socket file."""
        super().server_close()
        if self.path.exists():
            self.path.unlink()


def _busy(connections: int) -> dict:
    return {
        "ok": False,
        "error": f"the rig daemon is busy: {connections} control connections open; try again",
    }


def _encode(reply: dict) -> bytes:
    return json.dumps(reply, default=str).encode() + b"\n"


def _refuse(conn: socket.socket, reply: dict) -> None:
    """Send ``reply`` without blocking; a client that is gone or not reading loses it.

    What the client sent is read first: closing a Unix socket with unread data resets
    the connection, and the client would get that instead of the reply.
    """
    with contextlib.suppress(OSError):
        conn.setblocking(False)
        while conn.recv(65536):
            pass
    with contextlib.suppress(OSError):
        conn.send(_encode(reply))


class _Connection(socketserver.BaseRequestHandler):
    def handle(self) -> None:
        conn: socket.socket = self.request
        server: ControlServer = self.server
        try:
            line = _read_line(conn, time.monotonic() + server.read_timeout_s)
        except TimeoutError:
            log.warning(
                "control client sent no complete request within %.1f s: closed",
                server.read_timeout_s,
            )
            return
        except ValueError as error:
            reply = {"ok": False, "error": f"{MALFORMED} ({error})"}
        except OSError as error:
            log.warning("control client went away before its request: %s", error)
            return
        else:
            reply = server.reply_to(line)
        try:
            conn.settimeout(WRITE_TIMEOUT_S)
            conn.sendall(_encode(reply))
        except OSError as error:
            log.warning("control client went away before its reply: %s", error)
