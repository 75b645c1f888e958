"""The daemon's control API: one JSON request and one JSON reply per Unix-socket connection.

The socket lives in ``$XDG_RUNTIME_DIR/rig/`` (else ``/tmp/rig-$UID/``), in a directory
only its owner can enter, and is itself owner-only.
"""

from __future__ import annotations

import json
import os
import socket
import socketserver
import stat
from collections.abc import Callable
from pathlib import Path
from typing import Any

MAX_MESSAGE_BYTES = 1 << 20


class ControlError(Exception):
    """The daemon could not be reached or answered with an error."""


def default_socket_path() -> Path:
    """``$XDG_RUNTIME_DIR/rig/rig.sock``, else ``/tmp/rig-$UID/rig.sock``."""
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    base = Path(runtime) / "rig" if runtime else Path(f"/tmp/rig-{os.getuid()}")
    return base / "rig.sock"


def request(socket_path: Path, command: str, timeout_s: float = 30.0, **args: Any) -> dict:
    """Send one command to the daemon and return its reply; ControlError on failure."""
    message = json.dumps({"command": command, **args}).encode() + b"\n"
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as conn:
            conn.settimeout(timeout_s)
            conn.connect(str(socket_path))
            conn.sendall(message)
            data = b""
            while not data.endswith(b"\n"):
                chunk = conn.recv(65536)
                if not chunk:
                    break
                data += chunk
    except (FileNotFoundError, ConnectionRefusedError):
        raise ControlError(
            f"no rig daemon at {socket_path}: start one with `rig daemon --config FILE` "
            "(or pass --socket)"
        ) from None
    except OSError as error:
        raise ControlError(f"rig daemon at {socket_path}: {error}") from None
    try:
        reply = json.loads(data)
    except json.JSONDecodeError:
        raise ControlError(f"rig daemon at {socket_path} sent a malformed reply") from None
    if not reply.get("ok"):
        raise ControlError(reply.get("error", "the daemon refused the request"))
    return reply


def _prepare_socket_path(path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
    info = path.parent.stat()
    if info.st_uid != os.getuid() or stat.S_IMODE(info.st_mode) & 0o077:
        os.chmod(path.parent, 0o700)
    if path.exists() or path.is_symlink():
        try:
            request(path, "ping", timeout_s=1.0)
        except ControlError:
            path.unlink()  # a stale socket from a daemon that died
        else:
            raise ControlError(f"a rig daemon is already running at {path}; stop it first")


class ControlServer(socketserver.ThreadingMixIn, socketserver.UnixStreamServer):
    """Serves ``handler(command, args) -> reply dict`` on an owner-only Unix socket."""

    daemon_threads = True

    def __init__(self, path: Path, handler: Callable[[str, dict], dict]) -> None:
        _prepare_socket_path(path)
        self.path = path
        self.handler = handler
        old_umask = os.umask(0o177)
        try:
            super().__init__(str(path), _Connection)
        finally:
            os.umask(old_umask)
        os.chmod(path, 0o600)

    def server_close(self) -> None:
        """Close and remove the socket file."""
        super().server_close()
        if self.path.exists():
            self.path.unlink()


class _Connection(socketserver.StreamRequestHandler):
    def handle(self) -> None:
        line = self.rfile.readline(MAX_MESSAGE_BYTES)
        try:
            message = json.loads(line)
            command = message.pop("command")
            reply = {"ok": True, **self.server.handler(command, message)}
        except (json.JSONDecodeError, KeyError, TypeError, AttributeError):
            reply = {
                "ok": False,
                "error": "malformed request: expected a JSON object with a 'command'",
            }
        except Exception as error:  # every failure goes back to the client as a message
            reply = {"ok": False, "error": str(error)}
        self.wfile.write(json.dumps(reply, default=str).encode() + b"\n")
