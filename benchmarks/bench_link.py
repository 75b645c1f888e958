"""Link benchmarks: raw pty floor, protocol round trip, decoder throughput, clock error.

Prints one `name: value unit` line per figure. The raw pty echo is the baseline the
protocol's round trip is compared against, measured in the same run, twice:

- the device in its own process, as a real MCU is (``rig sim mcu``, the firmware's core
  in that process; the echo in a child process): ``pty_echo_rtt_us`` and
  ``link_rtt_us``, the figures the target (<= 2x) is about;
- the device as a thread of this process (``SimMcu``; the echo a thread), where every
  read, write and select can hand the GIL to the simulated board: the ``_in_process``
  figures.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import threading
import time
import tty
from collections.abc import Callable

import serial

from firmware_protocol.clock import ClockModel
from firmware_protocol.framing import FrameDecoder, encode_frame
from firmware_protocol.link import open_link
from firmware_protocol.messages import TriggerEdge, decode_payload, encode_payload
from rig.backends.sim.mcu import SimMcu, SimMcuConfig
from rig.testing.cli import rig_sim_mcu


def pty_echo_rtt_us(n: int = 500) -> float:
    """Median round trip of 16 bytes through a pty with an echoing thread: the floor."""
    master, slave = os.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)
    stop = threading.Event()

    def echo() -> None:
        while not stop.is_set():
            try:
                data = os.read(master, 64)
            except OSError:
                return
            os.write(master, data)

    thread = threading.Thread(target=echo, daemon=True)
    thread.start()
    port = serial.serial_for_url(path, timeout=1.0)
    message = bytes(range(1, 17))
    rtts = []
    for _ in range(n):
        started = time.perf_counter_ns()
        port.write(message)
        got = port.read(16)
        rtts.append((time.perf_counter_ns() - started) / 1000)
        assert got == message
    stop.set()
    port.close()
    os.close(master)
    os.close(slave)
    return statistics.median(rtts)


ECHO_CHILD = """
import os, sys
fd = int(sys.argv[1])
while True:
    try:
        data = os.read(fd, 64)
    except OSError:
        break
    if not data:
        break
    os.write(fd, data)
"""


def pty_echo_rtt_us_process(n: int = 500) -> float:
    """Median round trip of 16 bytes through a pty to an echoing child process."""
    master, slave = os.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)
    child = subprocess.Popen([sys.executable, "-c", ECHO_CHILD, str(master)], pass_fds=(master,))
    port = serial.serial_for_url(path, timeout=1.0)
    message = bytes(range(1, 17))
    rtts = []
    try:
        for _ in range(n):
            started = time.perf_counter_ns()
            port.write(message)
            got = port.read(16)
            rtts.append((time.perf_counter_ns() - started) / 1000)
            assert got == message
    finally:
        port.close()
        child.terminate()
        child.wait(timeout=10)
        os.close(master)
        os.close(slave)
    return statistics.median(rtts)


def link_rtt_us_process(n: int = 500) -> float:
    """Median PING round trip to ``rig sim mcu`` in its own process, USB latency 0."""
    with rig_sim_mcu("--latency-us", "0", "--jitter-us", "0", "--seed", "1") as port:
        link = open_link(port)
        try:
            for _ in range(50):  # the child's first turns (imports, caches) are not the link
                link.ping()
            rtts = [link.ping().rtt_us for _ in range(n)]
        finally:
            link.close()
    return statistics.median(rtts)


def link_rtt_us(n: int = 500) -> float:
    """Median PING round trip through the whole stack, simulated USB latency set to 0."""
    with SimMcu(SimMcuConfig(usb_latency_us=0, usb_jitter_us=0, seed=1)) as sim:
        link = open_link(sim.port)
        try:
            rtts = [link.ping().rtt_us for _ in range(n)]
        finally:
            link.close()
    return statistics.median(rtts)


def decode_frames_per_s(n: int = 20_000) -> tuple[float, float]:
    """Frames per second through COBS+CRC+message decoding, and CRC-only as a baseline."""
    import zlib

    frames = b"".join(
        encode_frame(encode_payload(TriggerEdge(0, 0, 0, i, i, 10_000_000 + i), i))
        for i in range(n)
    )
    started = time.perf_counter()
    decoder = FrameDecoder()
    count = sum(1 for p in decoder.feed(frames) if decode_payload(p))
    full = count / (time.perf_counter() - started)
    chunks = frames.split(b"\x00")
    started = time.perf_counter()
    for chunk in chunks:
        zlib.crc32(chunk)
    crc_only = len(chunks) / (time.perf_counter() - started)
    return full, crc_only


def clock_offset_err_us(duration_s: float = 5.0) -> tuple[float, float]:
    """Offset error against the simulator's truth after pinging for ``duration_s``."""
    config = SimMcuConfig(drift_ppm=200.0, seed=2)
    with SimMcu(config) as sim:
        link = open_link(sim.port)
        model = ClockModel(link.info.capabilities.tick_hz)
        try:
            started = time.monotonic()
            while time.monotonic() - started < duration_s:
                s = link.ping()
                model.add_sample(s.host_send_ns, s.host_recv_ns, s.device_ticks)
                time.sleep(0.02)
        finally:
            link.close()
        now = time.monotonic_ns()
        estimate = model.estimate(now)
        return abs(estimate.offset_us - sim.true_offset_us(now)), estimate.uncertainty_us


def interleaved_rtts_us(
    floor: Callable[[int], float], link: Callable[[int], float], rounds: int = 5, n: int = 200
) -> tuple[float, float]:
    """Median pty echo and link round trips, measured in alternating rounds.

    Alternating keeps both under the same conditions (the machine's other load, its clock
    speed), which one long run of each does not on a shared machine.
    """
    floors, links = [], []
    for _ in range(rounds):
        floors.append(floor(n))
        links.append(link(n))
    return statistics.median(floors), statistics.median(links)


def main() -> None:
    """Run every link benchmark and print its figures."""
    floor_us, link_us = interleaved_rtts_us(pty_echo_rtt_us_process, link_rtt_us_process)
    print(f"pty_echo_rtt_us: {floor_us:.1f} us (echo in its own process)")
    print(f"link_rtt_us: {link_us:.1f} us (simulated MCU in its own process)")
    print(f"link_rtt_over_pty_echo: {link_us / floor_us:.1f} x (target: <= 2)")
    floor_us, link_us = interleaved_rtts_us(pty_echo_rtt_us, link_rtt_us)
    print(f"pty_echo_rtt_us_in_process: {floor_us:.1f} us (echo thread)")
    print(f"link_rtt_us_in_process: {link_us:.1f} us (simulated MCU thread)")
    print(f"link_rtt_over_pty_echo_in_process: {link_us / floor_us:.1f} x")
    full, crc_only = decode_frames_per_s()
    print(f"decode_frames_per_s: {full:.0f} frames/s")
    print(f"baseline_crc_only_frames_per_s: {crc_only:.0f} frames/s")
    error, uncertainty = clock_offset_err_us()
    print(f"clock_offset_err_us: {error:.1f} us")
    print(f"clock_offset_uncertainty_us: {uncertainty:.1f} us")


if __name__ == "__main__":
    main()
