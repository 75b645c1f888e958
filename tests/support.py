"""Helpers shared by the tests: polling, raw pseudo-terminals, and the daemon's activity
watched while a run goes on."""

from __future__ import annotations

import os
import select
import threading
import time
from typing import Self


def wait_for(predicate, timeout_s: float, interval_s: float = 0.01) -> bool:
    """Poll ``predicate`` until it is true or ``timeout_s`` passed; return its last value."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval_s)
    return bool(predicate())


def pty_pair() -> tuple[int, str]:
    """A raw pseudo-terminal: (master fd, slave path); the caller closes the master."""
    import tty

    master, slave = os.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)
    os.close(slave)
    return master, path


class _InBackground:
    """Runs ``_run`` in a daemon thread inside a ``with`` block; ``_stop`` is set at its end."""

    def __init__(self, name: str) -> None:
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    def _run(self) -> None:
        raise NotImplementedError

    def __enter__(self) -> Self:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()


class ScriptedDevice(_InBackground):
    """A device on a raw pty that answers every command frame the host sends.

    ``answer(packet)`` returns the bytes to write back (frames or anything else); a frame
    that does not decode is answered with nothing. ``received`` holds every decoded
    command, in order. Use as a context manager; ``port`` is the path to open.
    """

    def __init__(self, answer) -> None:
        from firmware_protocol.framing import FrameDecoder

        self.answer = answer
        self.received: list = []
        self.master, self.port = pty_pair()
        self._decoder = FrameDecoder()
        super().__init__("scripted-device")

    def __exit__(self, *exc: object) -> None:
        super().__exit__(*exc)
        os.close(self.master)

    def _run(self) -> None:
        from firmware_protocol.errors import ProtocolError
        from firmware_protocol.messages import decode_payload

        while not self._stop.is_set():
            ready, _, _ = select.select([self.master], [], [], 0.02)
            try:
                data = os.read(self.master, 4096) if ready else b""
            except OSError:  # nobody has the port open yet
                time.sleep(0.01)
                continue
            for item in self._decoder.feed(data):
                try:
                    packet = decode_payload(item)
                except (ProtocolError, TypeError):
                    continue
                self.received.append(packet)
                reply = self.answer(packet)
                if reply:
                    os.write(self.master, reply)


def info_frame(seq: int, nonce: int, **fields: int) -> bytes:
    """A wire frame of a protocol-2 INFO reply (the simulated MCU's values unless given)."""
    from firmware_protocol.framing import encode_frame
    from firmware_protocol.messages import PROTOCOL_VERSION, Info, encode_payload

    values = dict(
        boot_id=0x1234, protocol_version=PROTOCOL_VERSION, fw_major=0, fw_minor=2, fw_patch=0,
        trigger_channels=3, strobe_inputs=2, has_led=1, max_gs_offsets=8, max_led_pulses=16,
        reserved=0, tick_hz=10_000_000, min_pulse_ticks=10, host_nonce=nonce,
        next_event_seq=0, device_time_ticks=time.monotonic_ns() // 100,
    )  # fmt: skip
    values.update(fields)
    return encode_frame(encode_payload(Info(**values), seq))


def send_and_read(path, data: bytes, timeout_s: float = 10.0) -> bytes:
    """Send ``data`` on the Unix socket ``path``, end it (half-close) and read to the end."""
    import socket

    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as conn:
        conn.settimeout(timeout_s)
        conn.connect(str(path))
        conn.sendall(data)
        conn.shutdown(socket.SHUT_WR)
        answer = b""
        while chunk := conn.recv(65536):
            answer += chunk
    return answer


class ActivityWatch(_InBackground):
    """Polls a daemon's ``status`` (what ``rig status --json`` prints) in a thread and keeps
    every ``activity`` it showed, in order. Use as a context manager around the run."""

    def __init__(self, socket_path, interval_s: float = 0.2) -> None:
        self.socket_path = socket_path
        self.interval_s = interval_s
        self.seen: list[dict] = []
        super().__init__("activity watch")

    def _run(self) -> None:
        from rig.daemon.control import ControlError, request

        while not self._stop.wait(self.interval_s):
            try:
                activity = request(self.socket_path, "status", timeout_s=5.0).get("activity")
            except ControlError:  # a status that times out under load: the next one comes
                continue
            if activity:
                self.seen.append(activity)

    def of(self, what: str) -> list[dict]:
        """The activities of the run named ``what``."""
        return [activity for activity in self.seen if activity["what"] == what]
