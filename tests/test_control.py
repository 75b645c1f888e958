"""The control socket in-process: concurrency, the socket directory, slow and vanishing clients."""

from __future__ import annotations

import logging
import os
import socket
import stat
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from rig.daemon.control import (
    ControlError,
    ControlServer,
    check_socket_dir,
    check_socket_path,
    request,
)
from tests.support import wait_for

OTHER_UID = 4242  # a user that is not this process's


def _private_dir(path: Path) -> Path:
    path.mkdir(mode=0o700)
    return path


@contextmanager
def _serving(
    path: Path, handler: Callable[[str, dict], dict] | None = None, **options: float
) -> Iterator[ControlServer]:
    server = ControlServer(path, handler or (lambda command, args: {"command": command}), **options)
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05})
    thread.start()
    try:
        yield server
    finally:
        server.shutdown()
        thread.join()
        server.server_close()


def _slow(seconds: float) -> Callable[[str, dict], dict]:
    def handler(command: str, args: dict) -> dict:
        time.sleep(seconds)
        return {}

    return handler


# -- 5: parallel clients ------------------------------------------------------------------


def test_fifty_clients_at_once_are_all_served(tmp_path: Path) -> None:
    path = tmp_path / "rig.sock"
    start = threading.Barrier(50)
    failures: list[str] = []

    def client() -> None:
        start.wait()
        try:
            request(path, "status")
        except ControlError as error:
            failures.append(str(error))

    with _serving(path, _slow(0.05)):
        clients = [threading.Thread(target=client) for _ in range(50)]
        for thread in clients:
            thread.start()
        for thread in clients:
            thread.join()
    assert not failures, failures


# -- 6: the socket directory ----------------------------------------------------------------


def test_a_directory_of_another_user_is_refused(tmp_path: Path) -> None:
    directory = _private_dir(tmp_path / "run")
    with pytest.raises(ControlError, match=f"belongs to uid {os.getuid()}, not to uid 4242"):
        check_socket_dir(directory, OTHER_UID)
    check_socket_dir(directory)


def test_a_directory_others_can_enter_is_refused_or_tightened(tmp_path: Path) -> None:
    directory = _private_dir(tmp_path / "run")
    directory.chmod(0o777)
    with pytest.raises(ControlError, match="mode 0777.*may have replaced the socket"):
        check_socket_dir(directory, tighten=True)
    directory.chmod(0o755)
    with pytest.raises(ControlError, match="mode 0755: other users can enter it"):
        check_socket_dir(directory)
    check_socket_dir(directory, tighten=True)  # the daemon's own, others could not write
    assert stat.S_IMODE(directory.stat().st_mode) == 0o700


@pytest.mark.skipif(os.getuid() != 0, reason="chown to another user needs root")
def test_the_daemon_refuses_a_folder_another_user_made(tmp_path: Path) -> None:
    directory = tmp_path / "rig-shared"
    directory.mkdir()
    directory.chmod(0o777)
    os.chown(directory, OTHER_UID, OTHER_UID)
    with pytest.raises(ControlError, match="belongs to uid 4242"):
        ControlServer(directory / "rig.sock", lambda command, args: {})
    assert stat.S_IMODE(directory.stat().st_mode) == 0o777  # not chmod'ed, not used
    assert not (directory / "rig.sock").exists()


def test_the_daemon_refuses_a_symlinked_folder_and_leaves_its_target(tmp_path: Path) -> None:
    target = tmp_path / "system"
    target.mkdir()
    target.chmod(0o755)
    link = tmp_path / "rig-link"
    link.symlink_to(target)
    with pytest.raises(ControlError, match="is a symbolic link"):
        ControlServer(link / "rig.sock", lambda command, args: {})
    assert stat.S_IMODE(target.stat().st_mode) == 0o755
    assert not (target / "rig.sock").exists()


@pytest.mark.skipif(os.getuid() != 0, reason="chown to another user needs root")
def test_the_client_does_not_talk_to_a_socket_another_user_controls(tmp_path: Path) -> None:
    """Another user's folder (and socket) with a fake daemon that answers session_start."""
    directory = _private_dir(tmp_path / "rig-0")
    path = directory / "rig.sock"
    answered: list[str] = []
    fake = lambda command, args: answered.append(command) or {"session_dir": "/fake"}  # noqa: E731
    with _serving(path, fake):
        os.chown(directory, OTHER_UID, OTHER_UID)
        directory.chmod(0o777)
        with pytest.raises(ControlError, match="belongs to uid 4242"):
            request(path, "session_start", scene="t", pairs=5)
        directory.chmod(0o700)
        os.chown(directory, os.getuid(), os.getgid())
        os.chown(path, OTHER_UID, OTHER_UID)  # a socket another user put in our folder
        with pytest.raises(ControlError, match="not a socket of uid"):
            request(path, "session_start", scene="t", pairs=5)
        os.chown(path, os.getuid(), os.getgid())
    assert answered == []


def test_the_client_refuses_a_symlink_in_place_of_the_socket(tmp_path: Path) -> None:
    directory = _private_dir(tmp_path / "run")
    elsewhere = _private_dir(tmp_path / "elsewhere")
    with _serving(elsewhere / "rig.sock"):
        (directory / "rig.sock").symlink_to(elsewhere / "rig.sock")
        with pytest.raises(ControlError, match="is not a socket"):
            check_socket_path(directory / "rig.sock")


# -- 7: slow and vanishing clients ---------------------------------------------------------


def _handler_threads() -> int:
    return sum(1 for t in threading.enumerate() if "process_request_thread" in t.name)


def _read_to_end(conn: socket.socket, timeout_s: float) -> bytes:
    """What the server sent before it closed the connection (TimeoutError if it did not)."""
    conn.settimeout(timeout_s)
    data = b""
    while chunk := conn.recv(4096):
        data += chunk
    return data


def test_half_written_connections_are_closed_and_capped(tmp_path: Path) -> None:
    """300 connections that never finish their request hold at most the cap, briefly."""
    path = tmp_path / "rig.sock"
    conns: list[socket.socket] = []
    peak = 0
    opened = threading.Event()

    def watch() -> None:
        nonlocal peak
        while not opened.is_set() or _handler_threads():
            peak = max(peak, _handler_threads())
            time.sleep(0.005)

    with _serving(path, read_timeout_s=0.2, max_connections=16) as server:
        watcher = threading.Thread(target=watch)
        watcher.start()
        try:
            for _ in range(300):
                conn = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                conns.append(conn)
                conn.connect(str(path))  # waits while the backlog is full
                conn.sendall(b'{"command": "sta')  # and never the rest
            opened.set()
            replies = [_read_to_end(conn, 10.0) for conn in conns]
            watcher.join(timeout=5.0)
            assert request(path, "ping")["command"] == "ping"
        finally:
            opened.set()
            for conn in conns:
                conn.close()
    assert 0 < peak <= server.max_connections
    assert replies == [b""] * 300  # each closed after its read timeout, none left open


def test_a_client_that_goes_away_is_one_log_line(tmp_path: Path, caplog, capfd) -> None:
    path = tmp_path / "rig.sock"
    with caplog.at_level(logging.WARNING, "rig.daemon.control"), _serving(path, _slow(0.3)):
        for _ in range(3):
            conn = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            conn.connect(str(path))
            conn.sendall(b'{"command": "status"}\n')
            conn.close()
        assert wait_for(lambda: len(caplog.records) >= 3, 3.0)
    assert "Traceback" not in capfd.readouterr().err
    messages = [r.getMessage() for r in caplog.records]
    assert all("went away before its reply" in m and "\n" not in m for m in messages), messages
