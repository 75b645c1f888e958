"""``rig hardware check``: the first-day checks of a new board and cameras, each measured.

Where ``rig doctor`` answers "is the wiring right?" in a few seconds, the hardware check
measures what the rig delivers over a longer window and writes it down for a bug report:

- ``mcu``: the handshake (firmware and protocol version, the board's USB identity, its
  capabilities), the clock model and lost events (:func:`rig.daemon.doctor.mcu_check`);
- ``strobes_wired`` (the camera strobes on the strobe inputs, doctor's check) or, with
  loopback wires on, ``loopback_selftest`` (:mod:`firmware_protocol.selftest`);
- ``rs_fsin_lock``: the RS frames' phase against the MCU's RS trigger period stays put over
  the window (:class:`rig.engine.fsin_lock.FsinLock`), on the RS line (not the GS line);
- ``rs_interval_jitter``: the RS frame interval against the trigger period (rms, peak);
- ``gs_snapshot_latency``: GS frame time minus its trigger edge (median and spread),
  one frame per edge (:func:`rig.daemon.doctor.gs_follows_trigger`);
- ``imu``: the board's IMU: the gyroscope's sample rate against the one asked, reports
  lost and its timestamp scatter (:func:`imu_result`; skipped without an IMU);
- ``usb_round_trip``: ping round trips over the MCU link (median, p99), under load;
- ``disk_write_rate``: written with fsync under the sessions root, against the rate the
  configured capture writes (:func:`measure_disk_write`, :func:`disk_write_check`).

The daemon runs the MCU and camera checks holding the MCU (:func:`run_hardware_check`):
one window of the RS line at the capture rate and one GS edge per RS frame, a quarter
period later, during which the MCU link is pinged. ``--port`` runs the MCU checks alone
(:func:`run_mcu_only`), with no daemon and no cameras. The command line measures the disk
itself (it runs on the daemon's host) and prints or writes the report.

Frames are placed on the MCU clock and kept only between the window's first and last edge
(a trigger train the MCU runs before or after the window is not the window's). The window
keeps each frame's time and sequence number, not its pixels.
"""

from __future__ import annotations

import dataclasses
import math
import os
import platform
import shutil
import socket
import statistics
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import numpy as np

from firmware_protocol.errors import LinkError
from firmware_protocol.link import DeviceInfo, EventRecord, McuLink, PingSample
from firmware_protocol.messages import Channel, SetSchedule, StrobeEdge, TriggerEdge
from firmware_protocol.schedule import build_schedule
from firmware_protocol.selftest import PAIRING_WINDOW_US, analyse_loopback, pair_edges
from rig.backends.base import Frame
from rig.backends.imu import ImuBatch, ImuInfo
from rig.daemon import doctor
from rig.daemon.doctor import Check, DoctorInputs, HostLoad, HostMeter, Probe
from rig.engine.bus import CameraFrame, Topic
from rig.engine.fsin_lock import DRIFT_LIMIT_US, MIN_FRAMES, SPREAD_LIMIT_US, FsinLock
from rig.engine.pairing import PAIRING_TOLERANCE_US
from rig.engine.schedule_run import RunPorts

PASS, FAIL, SKIP = "pass", "fail", "skip"
DEFAULT_DURATION_S = 30.0
DEFAULT_PINGS = 200
DEFAULT_DISK_MB = 256
PORT_MODE_FPS = 30.0  # the loopback's trigger rate when there is no rig config (--port)
GS_OFFSET_FRACTION = 0.25  # the GS edge a quarter period after each RS edge
PING_GAP_S = 0.01
# Frames are placed on the MCU clock through the clock model; the figures include its noise.
JITTER_RMS_LIMIT_US = PAIRING_TOLERANCE_US / 10  # rms of frame-time scatter (RS interval, GS)
JITTER_PEAK_LIMIT_US = PAIRING_TOLERANCE_US  # one interval this far off: a frame near unpaired
LOOPBACK_MAX_DELAY_US = 5.0  # an input synchroniser and a wire: far below a microsecond
LOOPBACK_MAX_JITTER_US = 1.0
LOOPBACK_MAX_OFFSET_ERROR_US = 1.0
RTT_MEDIAN_LIMIT_US = 5_000.0  # USB full speed polls every 1 ms: a few ms, more is a hub
RTT_P99_LIMIT_US = 20_000.0  # replies this late near the link's 30 ms retransmit timeout
DISK_MARGIN = 1.5  # the disk must write this many times the capture's rate
DISK_CHUNK_BYTES = 4 << 20
DISK_FREE_RESERVE_BYTES = 64 << 20  # left free while measuring
IMU_RATE_TOLERANCE = 0.05  # the gyroscope's delivered rate against the one asked
HOST_FIX = "close other programs (or lower capture.fps) and run rig hardware check again"
NO_CAMERAS = "no cameras in --port mode (run through the daemon for the camera checks)"
NO_PIXELS = np.zeros((0, 0), np.uint8)


@dataclass(frozen=True)
class Result:
    """One check of the report: pass, fail or skip; a one-line summary of the figures; what
    was measured; the fix when it fails. ``host``: the failure is the host's (it could not
    keep up), not the rig's."""

    name: str
    status: str
    summary: str
    measured: dict[str, Any] = field(default_factory=dict)
    fix: str = ""
    host: bool = False

    @property
    def ok(self) -> bool:
        """Not failed (a skipped check does not fail the report)."""
        return self.status != FAIL

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {
            "name": self.name,
            "status": self.status,
            "ok": self.ok,
            "summary": self.summary,
            "measured": self.measured,
            "fix": self.fix,
            "host": self.host,
        }


def _from_doctor(check: Check, summary: str, **measured: Any) -> Result:
    return Result(
        check.name,
        PASS if check.ok else FAIL,
        summary,
        {**check.measured, **measured},
        check.fix.replace(doctor.HOST_FIX, HOST_FIX),
        check.host,
    )


@dataclass(frozen=True)
class Options:
    """What the command line asks of a hardware check."""

    duration_s: float = DEFAULT_DURATION_S
    loopback: bool = False
    rs_input: int = doctor.RS_STROBE_INPUT  # with loopback: the input the RS line is wired to
    gs_input: int = doctor.GS_STROBE_INPUT
    pings: int = DEFAULT_PINGS

    def __post_init__(self) -> None:
        if not self.duration_s > 0:
            raise ValueError(f"duration_s must be positive, got {self.duration_s}")
        if self.pings < 1:
            raise ValueError(f"pings must be at least 1, got {self.pings}")
        if self.loopback and self.rs_input == self.gs_input:
            raise ValueError(
                f"the RS and GS lines cannot loop back to the same strobe input {self.rs_input}"
            )

    def wiring(self) -> dict[Channel, int]:
        """The loopback wiring: trigger line -> strobe input."""
        return {Channel.RS: self.rs_input, Channel.GS: self.gs_input}


# -- the window -------------------------------------------------------------------------------


@dataclass
class Window:
    """What the window collected: a doctor :class:`Probe` of frame times (no pixels), edges,
    strobes and the host's load, plus the raw MCU events the loopback analysis pairs."""

    probe: Probe
    tick_hz: int
    gs_offsets_ticks: tuple[int, ...]
    triggers: list[TriggerEdge] = field(default_factory=list)
    strobe_edges: list[StrobeEdge] = field(default_factory=list)
    fault: str = ""  # a device fault during the window

    @property
    def seconds(self) -> float:
        """The window's length on the MCU clock."""
        return max(self.probe.stop_us - self.probe.start_us, 0.0) / 1e6


def window_schedule(tick_hz: int, period_us: float) -> SetSchedule:
    """The window's schedule: the RS line at ``period_us``, one GS edge a quarter period later."""
    return build_schedule(
        tick_hz=tick_hz,
        period_us=period_us,
        rs_pulse_us=doctor.TRIGGER_PULSE_US,
        gs_pulse_us=doctor.TRIGGER_PULSE_US,
        gs_offsets_us=(GS_OFFSET_FRACTION * period_us,),
    )


class Pinger:
    """Pings the MCU ``count`` times in a thread (``PING_GAP_S`` apart): the round trips."""

    def __init__(self, ping: Callable[[], PingSample], count: int) -> None:
        self._ping = ping
        self._count = count
        self.rtts_us: list[float] = []
        self.lost = 0
        self.last_error = ""
        self._thread = threading.Thread(target=self._run, name="hardware-check-ping", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        for _ in range(self._count):
            try:
                self.rtts_us.append(self._ping().rtt_us)
            except LinkError as error:
                self.lost += 1
                self.last_error = str(error)
            time.sleep(PING_GAP_S)

    def join(self) -> Pinger:
        """Wait for the last ping."""
        self._thread.join()
        return self


def run_window(inputs: DoctorInputs, duration_s: float) -> Window:
    """Run the window's schedule for ``duration_s`` and collect what came (the caller holds
    the MCU)."""
    ports = inputs.ports
    sync = ports.sync
    tick_hz = sync.info.capabilities.tick_hz
    tick_us = 1e6 / tick_hz
    timing = ports.context.calibration.timing
    latency_us = {"rs": timing.rs_latency_us, "gs": timing.gs_latency_us}
    readout_us = {"rs": (timing.rows_read_out - 1) * timing.line_time_us, "gs": 0.0}
    schedule = window_schedule(tick_hz, 1e6 / ports.context.config.capture.fps)
    period_us = schedule.rs_period_ticks * tick_us
    subscription = ports.bus.subscribe({Topic.FRAME, Topic.EDGE, Topic.LOST})
    collected: list[tuple[Topic, Any, int]] = []  # with when it was taken off the bus

    def drain(timeout_s: float) -> list[tuple[Topic, Any]]:
        items = subscription.drain(timeout_s)
        now_ns = time.monotonic_ns()
        collected.extend((topic, _light(item), now_ns) for topic, item in items)
        return items

    inputs.strobes.start()
    meter = HostMeter(inputs.backends)
    fault = ""
    try:
        start_us = sync.run_schedule(schedule) * tick_us
        deadline = time.monotonic() + duration_s
        while (left := deadline - time.monotonic()) > 0 and not ports.faults.current:
            drain(min(left, 0.05))
        fault = ports.faults.current
        ack = sync.stop()  # the RS train may run on after it (not this window's edges)
        stop_ticks = getattr(ack, "stop_time_ticks", None)
        stop_us = (
            stop_ticks * tick_us
            if stop_ticks
            else sync.device_us_at(time.monotonic_ns()) or start_us + duration_s * 1e6
        )
        _drain_backlog(drain, sync, stop_us)
    finally:
        subscription.close()
        strobes = inputs.strobes.stop()
    probe = Probe(period_us, start_us, stop_us)
    probe.host = meter.stop()
    probe.clock_uncertainty_us = sync.estimate().uncertainty_us
    window = Window(probe, tick_hz, schedule.gs_offsets_ticks, fault=fault or ports.faults.current)
    frames: list[tuple[str, float | None, Frame, int]] = []
    notices = {"rs": 0, "gs": 0}  # lost-frame notices of the window's frames
    for topic, item, taken_ns in collected:
        if topic is Topic.EDGE and isinstance(item, TriggerEdge):
            if start_us - tick_us <= item.device_time_ticks * tick_us <= stop_us:
                window.triggers.append(item)
        elif topic in (Topic.FRAME, Topic.LOST) and isinstance(item, CameraFrame):
            device_us = sync.device_us_at(item.frame.host_time_ns)
            if item.frame.lost:
                if device_us is None or device_us >= start_us - period_us / 2:
                    notices[item.camera] = notices.get(item.camera, 0) + 1
                continue
            exposed_us = readout_us.get(item.camera, 0.0) + item.frame.exposure_us
            lag_us = (taken_ns - item.frame.host_time_ns) / 1000 - exposed_us
            probe.host.count_delivery(item.camera, lag_us)
            frames.append((item.camera, device_us, item.frame, taken_ns))
    for message in window.triggers:
        probe.edges.setdefault(message.channel, []).append(message.device_time_ticks * tick_us)
    edges = [t for times in probe.edges.values() for t in times]
    last_edge_us = max(edges) if edges else stop_us
    for camera, device_us, frame, _ in frames:
        if device_us is None:
            probe.unplaced[camera] += 1
            continue
        made_us = device_us - latency_us.get(camera, 0.0)
        if start_us - period_us / 2 <= made_us <= last_edge_us + period_us / 2:
            probe.frames[camera].append((device_us, frame))
    for camera_frames in probe.frames.values():
        camera_frames.sort(key=lambda placed: placed[1].sequence)
    for camera, count in notices.items():
        drops = probe.host.host_behind_drops
        drops[camera] = max(drops.get(camera, 0), count)
    for edge in strobes:
        t_us = edge.device_time_ticks * tick_us
        if start_us - period_us / 2 <= t_us <= last_edge_us + period_us:
            window.strobe_edges.append(edge)
            if edge.rising:
                probe.strobes.setdefault(edge.input, []).append(t_us)
    return window


def _light(item: Any) -> Any:
    """A bus item without the frame's pixels (a 30 s window would hold gigabytes of them)."""
    if isinstance(item, CameraFrame):
        return CameraFrame(item.camera, dataclasses.replace(item.frame, image=NO_PIXELS))
    return item


def _drain_backlog(drain: Callable[[float], list], sync, stop_us: float) -> None:
    """After the stop: frames still rendering or in transit, and a loaded host's backlog of
    frames exposed before the stop (frames exposed after it do not hold the window open)."""
    deadline = time.monotonic() + doctor.AFTER_STOP_S
    while (left := deadline - time.monotonic()) > 0:
        drain(min(left, 0.05))
    deadline = time.monotonic() + doctor.BACKLOG_MAX_S
    while time.monotonic() < deadline:
        items = drain(doctor.BACKLOG_QUIET_S)
        if not any(
            topic is Topic.FRAME
            and (device_us := sync.device_us_at(item.frame.host_time_ns)) is not None
            and device_us < stop_us
            for topic, item in items
        ):
            return


# -- the checks -------------------------------------------------------------------------------


def usb_board(port: str) -> dict[str, Any]:
    """The board's USB identity from the serial port's descriptor (the protocol's INFO names
    no board); ``usb: None`` for a port that is not a USB device (a pty, a URL)."""
    from serial.tools import list_ports

    real = os.path.realpath(port)
    for info in list_ports.comports():
        if info.vid is not None and os.path.realpath(info.device) == real:
            return {
                "usb": f"{info.vid:04x}:{info.pid:04x}",
                "manufacturer": info.manufacturer or "",
                "product": info.product or "",
                "serial_number": info.serial_number or "",
            }
    return {"usb": None, "note": "not a USB serial device (a pty or URL): no board identity"}


def _board_text(board: dict[str, Any]) -> str:
    if not board.get("usb"):
        return "board not identified (not a USB device)"
    name = " ".join(filter(None, (board.get("manufacturer"), board.get("product"))))
    return f"board {name or 'unnamed'} (USB {board['usb']})"


def mcu_result(base: Check, info: DeviceInfo, board: dict[str, Any], resets: list[str]) -> Result:
    """The MCU: doctor's check (versions, clock model, lost events), the board and what the
    rig needs of its capabilities (two trigger outputs, two strobe inputs, the LED)."""
    caps = info.capabilities
    capabilities = {
        "tick_hz": caps.tick_hz,
        "trigger_channels": caps.trigger_channels,
        "strobe_inputs": caps.strobe_inputs,
        "has_led": caps.has_led,
        "max_gs_offsets": caps.max_gs_offsets,
    }
    missing = []
    if caps.trigger_channels < 2:
        missing.append(f"{caps.trigger_channels} trigger outputs (the rig needs RS and GS)")
    if caps.strobe_inputs < 2:
        missing.append(f"{caps.strobe_inputs} strobe inputs (the rig reads two)")
    if not caps.has_led:
        missing.append("no LED output (the timing calibration needs it)")
    fix = base.fix
    if resets:
        fix = (
            f"the MCU reset during the check ({'; '.join(resets)}): check its power and USB "
            "cable, and its firmware (rig firmware build)"
        )
    elif not fix and missing:
        fix = (
            f"this firmware reports {', '.join(missing)}: flash the reference firmware "
            "(docs/firmware.md, rig firmware build)"
        )
    estimate = base.measured.get("clock_uncertainty_us")
    summary = (
        f"firmware {info.firmware_version}, protocol {info.protocol_version}, "
        f"{_board_text(board)}; {caps.trigger_channels} trigger outputs, {caps.strobe_inputs} "
        f"strobe inputs, LED {'yes' if caps.has_led else 'no'}; clock "
        f"{'converged' if base.measured.get('clock_converged') else 'NOT converged'} "
        f"(+-{estimate} us)"
    )
    measured = {**base.measured, "board": board, "capabilities": capabilities}
    if resets:
        measured["resets"] = resets
    return Result("mcu", FAIL if fix else PASS, summary, measured, fix)


def mcu_unreachable(port: str, error: Exception) -> Result:
    """The MCU did not answer the handshake (the link's message names the fix)."""
    return Result(
        "mcu",
        FAIL,
        f"no handshake on {port}",
        {"port": port, "error": type(error).__name__},
        str(error),
    )


def strobes_result(window: Window) -> Result:
    """The camera strobes come back on their inputs at the frames' exposure starts (doctor)."""
    check = doctor.strobes_wired(window.probe)
    rs, gs = check.measured["rs"], check.measured["gs"]
    summary = (
        f"camera strobes: RS {rs['windows']} exposure windows for {rs['frames']} frames "
        f"(median {_us(rs['median_disagreement_us'])} off), GS {gs['windows']} for "
        f"{gs['frames']} (median {_us(gs['median_disagreement_us'])} off); the loopback "
        "self-test was not run (--loopback)"
    )
    return _with_fault(_from_doctor(check, summary), window)


def loopback_result(
    triggers: list[TriggerEdge],
    strobes: list[StrobeEdge],
    wiring: dict[Channel, int],
    tick_hz: int,
    gs_offsets_ticks: tuple[int, ...],
) -> Result:
    """Trigger outputs wired back to strobe inputs: every edge comes back, at once, on time."""
    wires = ", ".join(f"{c.name} line -> strobe input {i}" for c, i in wiring.items())
    per_line = {}
    pairs = pair_edges(triggers, strobes, wiring, tick_hz)
    for channel, strobe_input in wiring.items():
        sent = sum(1 for t in triggers if t.channel == channel)
        back = sum(1 for t, _ in pairs if t.channel == channel)
        per_line[channel.name.lower()] = {"strobe_input": strobe_input, "edges": sent, "back": back}
    measured: dict[str, Any] = {"wiring": wires, "lines": per_line}
    try:
        report = analyse_loopback(triggers, strobes, wiring, tick_hz, gs_offsets_ticks)
    except ValueError as error:
        return Result(
            "loopback_selftest",
            FAIL,
            f"loopback self-test: no trigger edge came back ({wires})",
            measured,
            f"{error}: wire each trigger output to its strobe input (1.8 V/3.3 V as the "
            "inputs need, common ground), or run without --loopback when the strobe inputs "
            "carry the camera strobes",
        )
    figures = {k: _finite(v) for k, v in report.as_dict().items()}
    measured.update(figures)
    problems = [
        f"{name.upper()} line: {line['back']} of {line['edges']} edges came back on strobe "
        f"input {line['strobe_input']}"
        for name, line in per_line.items()
        if line["back"] < line["edges"]
    ]
    fix = ""
    if report.capture_delay_median_us > LOOPBACK_MAX_DELAY_US:
        fix = (
            f"the strobe inputs see edges {report.capture_delay_median_us:.1f} us after the "
            f"triggers (a loopback wire: under {LOOPBACK_MAX_DELAY_US:g} us): these are the "
            "camera strobes, not loopback wires. Run without --loopback for the strobe check, "
            "or put the loopback wires on"
        )
    elif problems:
        fix = (
            "; ".join(problems)
            + ": check the loopback wires (trigger output to strobe input, common ground)"
        )
    elif (
        report.capture_jitter_us > LOOPBACK_MAX_JITTER_US
        or report.offset_error_max_us > LOOPBACK_MAX_OFFSET_ERROR_US
    ):
        fix = (
            f"the outputs or the capture jitter ({report.capture_jitter_us:.3f} us rms, GS-RS "
            f"offset off by up to {report.offset_error_max_us:.3f} us; limits "
            f"{LOOPBACK_MAX_JITTER_US:g} and {LOOPBACK_MAX_OFFSET_ERROR_US:g} us): reflash the "
            "reference firmware, and keep the loopback wires short"
        )
    summary = (
        f"loopback self-test: {report.edges_paired} edges back, {report.edges_unpaired} not; "
        f"capture delay median {report.capture_delay_median_us:.3f} us, jitter "
        f"{report.capture_jitter_us:.3f} us rms; GS-RS offset error max "
        f"{_fmt(report.offset_error_max_us, 3)} us"
    )
    return Result("loopback_selftest", FAIL if fix else PASS, summary, measured, fix)


def rs_lock_result(window: Window, rs_latency_us: float) -> Result:
    """The RS frames' phase against the RS trigger period stays put (FsinLock), on the RS line."""
    probe = window.probe
    times = probe.times("rs")
    rs_edges, gs_edges = probe.edges.get(Channel.RS, []), probe.edges.get(Channel.GS, [])
    lock = FsinLock(probe.start_us, probe.period_us, rs_latency_us)
    verdict, worst_spread = None, 0.0
    for t in times:
        lock.add_frame(t)
        if lock.frames >= MIN_FRAMES:
            worst_spread = max(worst_spread, lock.spread_us())
            verdict = verdict or lock.verdict()
    verdict = lock.verdict() or verdict  # over the whole window when it still holds
    on_rs, on_gs = doctor.line_matches(times, rs_edges, gs_edges, rs_latency_us)
    latencies = doctor.latencies_us(times, rs_edges, probe.period_us, rs_latency_us)
    measured = {
        "frames": len(times),
        "frames_not_placed": probe.unplaced["rs"],
        "rs_edges": len(rs_edges),
        "window_s": round(window.seconds, 2),
        "trigger_period_us": round(probe.period_us, 1),
        "phase_spread_us": round(worst_spread, 1),  # the worst over any RECENT_FRAMES frames
        "phase_drift_us": round(lock.drift_us(), 1),
        "phase_spread_limit_us": SPREAD_LIMIT_US,
        "phase_drift_limit_us": DRIFT_LIMIT_US,
        "frames_on_rs_line": on_rs,
        "frames_on_gs_line": on_gs,
        "latency_us": _median(latencies),
        "calibrated_latency_us": rs_latency_us,
    }
    fix = ""
    if not times and probe.unplaced["rs"]:
        fix = (
            f"{probe.unplaced['rs']} RS frames came but none could be placed on the MCU clock "
            "(the clock model was not converged): see the mcu check"
        )
    elif len(times) < MIN_FRAMES:
        fix = (
            f"{len(times)} RS frames for {len(rs_edges)} RS trigger edges: the RS does not "
            "follow FSIN. Check the FSIN wire to the RS module (1.8 V logic, level shifter, "
            "common ground), and that the RS runs in continuous FSIN sync"
        )
    elif verdict:
        fix = (
            f"{verdict}. The RS free-runs when its FSIN input sees no trigger: the RS FSIN "
            "wire is not connected (or not at 1.8 V, or the sensor is not in FSIN sync)"
        )
    elif on_gs > on_rs:
        fix = (
            f"the trigger lines are swapped: {on_gs} of {len(times)} RS frames follow the GS "
            "line's edges. Swap the two trigger wires at the MCU (RS line to the RS FSIN, GS "
            "line to the GS trigger)"
        )
    summary = (
        f"{len(times)} RS frames over {measured['window_s']:g} s: phase against the "
        f"{probe.period_us:.0f} us RS trigger period spread {worst_spread:.0f} us, drifted "
        f"{lock.drift_us():+.0f} us (limits {SPREAD_LIMIT_US:g}, {DRIFT_LIMIT_US:g}); "
        f"{on_rs} on the RS line, {on_gs} on the GS line; latency {_us(measured['latency_us'])}"
    )
    return _with_fault(
        Result("rs_fsin_lock", FAIL if fix else PASS, summary, measured, fix), window
    )


def interval_jitter(frames: list[tuple[float, Frame]], period_us: float) -> dict[str, Any]:
    """RS frame intervals (per sequence step) against the trigger period: rms, peak, p-p."""
    steps = np.array(
        [
            (t1 - t0) / (f1.sequence - f0.sequence)
            for (t0, f0), (t1, f1) in zip(frames, frames[1:], strict=False)
            if f1.sequence > f0.sequence
        ],
        dtype=np.float64,
    )
    if len(steps) < 2:
        return {"intervals": int(len(steps))}
    deviation = steps - period_us
    return {
        "intervals": int(len(steps)),
        "mean_interval_us": round(float(steps.mean()), 2),
        "rms_us": round(float(np.sqrt(np.mean(deviation**2))), 2),
        "peak_us": round(float(np.max(np.abs(deviation))), 2),
        "peak_to_peak_us": round(float(np.ptp(steps)), 2),
    }


def rs_jitter_result(window: Window, lock: Result) -> Result:
    """The RS frame-interval jitter; skipped when the RS is not locked to its line."""
    probe = window.probe
    measured = {
        **interval_jitter(probe.frames["rs"], probe.period_us),
        "trigger_period_us": round(probe.period_us, 1),
        "rms_limit_us": JITTER_RMS_LIMIT_US,
        "peak_limit_us": JITTER_PEAK_LIMIT_US,
        "sequence_gaps": doctor.sequence_gaps(probe.frames["rs"]),
    }
    if "rms_us" not in measured:
        return Result(
            "rs_interval_jitter",
            SKIP,
            "too few RS frames to measure intervals (see rs_fsin_lock)",
            measured,
        )
    summary = (
        f"{measured['intervals']} RS intervals: jitter {measured['rms_us']:g} us rms, "
        f"{measured['peak_to_peak_us']:g} us peak-to-peak (mean {measured['mean_interval_us']:g} "
        f"us, trigger period {probe.period_us:.1f} us)"
    )
    if not lock.ok:
        return Result(
            "rs_interval_jitter",
            SKIP,
            summary + "; not judged: the RS is not locked to its trigger (see rs_fsin_lock)",
            measured,
        )
    fix = ""
    if measured["rms_us"] > JITTER_RMS_LIMIT_US or measured["peak_us"] > JITTER_PEAK_LIMIT_US:
        fix = (
            f"the RS frame times scatter ({measured['rms_us']:g} us rms, one interval "
            f"{measured['peak_us']:g} us off; limits {JITTER_RMS_LIMIT_US:g} us rms, "
            f"{JITTER_PEAK_LIMIT_US:g} us peak): a noisy FSIN line (keep it short, twisted with "
            "ground, the level shifter next to the OAK) or an unsteady clock model (see "
            "usb_round_trip: a direct USB port, no hub, nothing else loading the host)"
        )
    return _with_fault(
        Result("rs_interval_jitter", FAIL if fix else PASS, summary, measured, fix), window
    )


def gs_latency_result(window: Window, frames_to_discard: int, gs_latency_us: float) -> Result:
    """GS frame time minus its trigger edge: one frame per edge (doctor), median and spread."""
    probe = window.probe
    times = probe.times("gs")
    gs_edges, rs_edges = probe.edges.get(Channel.GS, []), probe.edges.get(Channel.RS, [])
    base = doctor.gs_follows_trigger(probe, frames_to_discard, gs_latency_us)
    latencies = doctor.latencies_us(times, gs_edges, probe.period_us, gs_latency_us)
    on_gs, on_rs = doctor.line_matches(times, gs_edges, rs_edges, gs_latency_us)
    spread: dict[str, Any] = {
        "latency_median_us": _median(latencies),
        "latency_std_us": round(statistics.pstdev(latencies), 1) if len(latencies) > 1 else None,
        "latency_peak_to_peak_us": round(max(latencies) - min(latencies), 1) if latencies else None,
        "latencies": len(latencies),
        "calibrated_latency_us": gs_latency_us,
        "frames_on_gs_line": on_gs,
        "frames_on_rs_line": on_rs,
        "std_limit_us": JITTER_RMS_LIMIT_US,
    }
    summary = (
        f"{len(times)} GS frames for {len(gs_edges)} GS edges; latency median "
        f"{_us(spread['latency_median_us'])}, spread {_us(spread['latency_std_us'])} rms, "
        f"{_us(spread['latency_peak_to_peak_us'])} peak-to-peak"
    )
    result = dataclasses.replace(_from_doctor(base, summary, **spread), name="gs_snapshot_latency")
    if times and on_rs > on_gs:
        result = dataclasses.replace(
            result,
            status=FAIL,
            host=False,
            fix=(
                f"the trigger lines are swapped: {on_rs} of {len(times)} GS frames follow the "
                "RS line's edges. Swap the two trigger wires at the MCU (RS line to the RS "
                "FSIN, GS line to the GS trigger)"
            ),
        )
    elif result.ok and (spread["latency_std_us"] or 0.0) > JITTER_RMS_LIMIT_US:
        result = dataclasses.replace(
            result,
            status=FAIL,
            fix=(
                f"the GS latency scatters by {spread['latency_std_us']} us rms (limit "
                f"{JITTER_RMS_LIMIT_US:g} us): a noisy GS trigger line (short, twisted with "
                "ground), or an unsteady clock model (see usb_round_trip)"
            ),
        )
    return _with_fault(result, window)


def imu_result(info: ImuInfo | None, absent: str, batches: list[ImuBatch]) -> Result:
    """The board's IMU over the window: the gyroscope's sample rate (on its own clock)
    against the one asked, reports lost (sequence gaps) and the scatter of its timestamps;
    skipped without one."""
    if info is None:
        return Result("imu", SKIP, f"no IMU: {absent}", {"present": False})
    samples = sum(len(b.gyro_time_ns) for b in batches)
    sequences = [b.sequence for b in batches]
    lost = sum(max(0, b - a - 1) for a, b in zip(sequences, sequences[1:], strict=False))
    times = np.concatenate([b.gyro_time_ns for b in batches]) if batches else np.zeros(0)
    intervals = np.diff(np.sort(times)) / 1e3
    scatter_us = (
        1.4826 * float(np.median(np.abs(intervals - np.median(intervals)))) / np.sqrt(2)
        if len(intervals) > 2
        else None
    )
    span_s = (float(times.max()) - float(times.min())) / 1e9 if samples > 1 else 0.0
    rate_hz = (samples - 1) / span_s if span_s > 0 else 0.0  # on the IMU's own clock
    measured = {
        "name": info.name,
        "gyro_rate_hz": round(rate_hz, 1),
        "gyro_rate_asked_hz": info.gyro_rate_hz,
        "reports": len(batches),
        "reports_lost": lost,
        "timestamp_scatter_us": None if scatter_us is None else round(scatter_us, 2),
    }
    summary = (
        f"{info.name}: gyro {rate_hz:.0f} Hz of {info.gyro_rate_hz:g} Hz asked, "
        f"{len(batches)} reports, {lost} lost"
    )
    if lost or abs(rate_hz / info.gyro_rate_hz - 1) > IMU_RATE_TOLERANCE:
        return Result(
            "imu", FAIL, summary, measured,
            fix=(
                "the IMU delivers fewer samples than asked or loses reports: check the "
                "board's USB link (a USB3 port and cable, no hub) and the host's load, and "
                "that the rate is one the IMU supports (docs/hardware.md, The OAK IMU)"
            ),
        )  # fmt: skip
    return Result("imu", PASS, summary, measured)


def rtt_figures(rtts_us: list[float]) -> dict[str, Any]:
    """Median, p99 (nearest rank), min and max of round trips, microseconds."""
    if not rtts_us:
        return {}
    ordered = sorted(rtts_us)
    n = len(ordered)
    return {
        "min_us": round(ordered[0], 1),
        "median_us": round(statistics.median(ordered), 1),
        "p99_us": round(ordered[max(0, math.ceil(0.99 * n) - 1)], 1),
        "max_us": round(ordered[-1], 1),
    }


def usb_result(
    rtts_us: list[float],
    lost: int,
    last_error: str = "",
    during: str = "",
    host: HostLoad | None = None,
) -> Result:
    """Ping round trips over the MCU link: none lost, median and p99 within their limits.

    Slow answers while the host's CPU was saturated (``host``) are the host's.
    """
    figures = rtt_figures(rtts_us)
    measured: dict[str, Any] = {
        "pings": len(rtts_us) + lost,
        "answered": len(rtts_us),
        "lost": lost,
        **figures,
        "median_limit_us": RTT_MEDIAN_LIMIT_US,
        "p99_limit_us": RTT_P99_LIMIT_US,
        "during": during,
    }
    if last_error:
        measured["last_error"] = last_error
    if host is not None:
        measured["host_cpu_busy_percent"] = _percent(host.cpu_busy_fraction)
        measured["host_load_per_core"] = host.load_per_core
    fix, by_host = "", False
    if not rtts_us:
        fix = f"no ping was answered ({last_error}): check the USB cable and the port"
    elif lost:
        fix = (
            f"{lost} of {lost + len(rtts_us)} pings were lost ({last_error}): use a direct USB "
            "port (no hub) and a short cable"
        )
    elif figures["median_us"] > RTT_MEDIAN_LIMIT_US or figures["p99_us"] > RTT_P99_LIMIT_US:
        slow = (
            f"the link answers slowly (median {figures['median_us']:g} us, p99 "
            f"{figures['p99_us']:g} us; limits {RTT_MEDIAN_LIMIT_US:g} and {RTT_P99_LIMIT_US:g} us)"
        )
        by_host = host is not None and host.busy()
        if by_host:
            fix = (
                f"the host could not keep up: {slow} while its CPU was "
                f"{_percent(host.cpu_busy_fraction)} % busy: {HOST_FIX}"
            )
        else:
            fix = f"{slow}: use a direct USB port (no hub), and close what loads the host"
    summary = (
        f"{len(rtts_us)} of {lost + len(rtts_us)} pings answered; RTT median "
        f"{figures.get('median_us')} us, p99 {figures.get('p99_us')} us"
        + (f" ({during})" if during else "")
    )
    return Result("usb_round_trip", FAIL if fix else PASS, summary, measured, fix, by_host)


def skipped(name: str, reason: str) -> Result:
    """A check that was not run, and why."""
    return Result(name, SKIP, reason)


def _with_fault(result: Result, window: Window) -> Result:
    """A device fault during the window fails its checks (their figures are cut short)."""
    if not window.fault or result.status == SKIP:
        return result
    return dataclasses.replace(
        result,
        status=FAIL,
        fix=f"a device fault interrupted the window ({window.fault}): fix it and run the check "
        "again" + (f"; also: {result.fix}" if result.fix else ""),
    )


def _percent(fraction: float | None) -> float | None:
    return None if fraction is None else round(100 * fraction, 1)


def _us(value: float | None) -> str:
    return "n/a" if value is None else f"{value:g} us"


def _median(values: list[float]) -> float | None:
    return round(statistics.median(values), 1) if values else None


def _finite(value: Any) -> Any:
    return None if isinstance(value, float) and not math.isfinite(value) else value


def _fmt(value: float, digits: int) -> str:
    return f"{value:.{digits}f}" if math.isfinite(value) else "n/a"


# -- the disk -----------------------------------------------------------------------------


def capture_write_rate(
    *,
    fps: float,
    pairs_per_frame: int,
    output_size: int,
    gs_channels: int,
    raw: bool,
    rs_size: tuple[int, int],
    gs_size: tuple[int, int],
) -> dict[str, Any]:
    """What a session at the config writes per second, uncompressed (docs/dataset.md).

    Per RS frame: ``pairs_per_frame`` pairs of a colour RS output and a GS output
    (``output_size`` square); with raw frames kept, the raw RS frame (colour) once and the
    raw GS frame of each pair.
    """
    pair_bytes = output_size * output_size * (3 + gs_channels)
    raw_bytes = 0
    if raw:
        raw_bytes = rs_size[0] * rs_size[1] * 3 + pairs_per_frame * gs_size[0] * gs_size[1] * (
            gs_channels
        )
    frame_bytes = pairs_per_frame * pair_bytes + raw_bytes
    return {
        "fps": fps,
        "pairs_per_frame": pairs_per_frame,
        "pair_bytes": pair_bytes,
        "raw_bytes_per_frame": raw_bytes,
        "bytes_per_frame": frame_bytes,
        "bytes_per_s": round(fps * frame_bytes),
        "mb_per_s": round(fps * frame_bytes / 1e6, 2),
    }


def capture_needs(ports: RunPorts) -> dict[str, Any]:
    """The write rate the configured capture needs (its mode solved as a session would)."""
    from capture_sessions.timing import InfeasiblePlanError, plan_timing

    context = ports.context
    config = context.config
    capture = config.capture
    anchors = len(capture.anchors)
    try:
        plan = plan_timing(
            context.session_timing(capture.anchors, capture.mode),
            context.calibration.timing,
            context.session_geometry().geometry,
            ports.sync.info.capabilities,
        )
        mode, note = plan.mode, ""
    except InfeasiblePlanError as error:
        mode = "round_robin" if capture.mode == "round_robin" else "per_frame"
        note = f"the configured capture is not feasible ({error}); assumed {mode}"
    needs = capture_write_rate(
        fps=capture.fps,
        pairs_per_frame=anchors if mode == "per_frame" else 1,
        output_size=capture.output_size,
        gs_channels=3 if context.gs_sensor.color else 1,
        raw=capture.raw,
        rs_size=(config.cameras.rs.width, config.cameras.rs.height),
        gs_size=(config.cameras.gs.width, config.cameras.gs.height),
    )
    return {**needs, "mode": mode, "anchors": anchors, "raw": capture.raw, "note": note}


@dataclass(frozen=True)
class DiskWrite:
    """One measured write: how many bytes, how long (first write to last fsync), in which
    directory."""

    directory: str
    bytes_written: int
    seconds: float
    free_bytes: int
    error: str = ""

    @property
    def mb_per_s(self) -> float:
        """The measured rate, megabytes (1e6) per second."""
        return self.bytes_written / self.seconds / 1e6 if self.seconds > 0 else 0.0


def measure_disk_write(
    root: Path,
    megabytes: int,
    progress: Callable[[int], None] = lambda _: None,
    chunk_bytes: int = DISK_CHUNK_BYTES,
) -> DiskWrite:
    """Write ``megabytes`` MB into a temporary file under ``root`` in fsync'ed chunks; time it,
    delete it. ``progress`` gets the bytes of each chunk written."""
    root.mkdir(parents=True, exist_ok=True)
    total = megabytes * 1_000_000
    free = shutil.disk_usage(root).free
    if free < total + DISK_FREE_RESERVE_BYTES:
        return DiskWrite(
            str(root),
            0,
            0.0,
            free,
            f"{free / 1e6:.0f} MB free under {root}, too little to write {megabytes} MB",
        )
    chunk = os.urandom(min(chunk_bytes, total))  # random: a compressing filesystem cannot cheat
    fd, name = tempfile.mkstemp(prefix=".rig-hardware-check-", suffix=".tmp", dir=root)
    written = 0
    try:
        started = time.perf_counter()
        while written < total:
            part = memoryview(chunk)[: total - written]
            while part:
                n = os.write(fd, part)
                part = part[n:]
                written += n
                progress(n)
            os.fsync(fd)
        seconds = time.perf_counter() - started
    finally:
        os.close(fd)
        os.unlink(name)
    return DiskWrite(str(root), written, seconds, free)


def disk_write_check(measured: DiskWrite, needs: dict[str, Any]) -> Result:
    """The measured rate against what the capture writes, with ``DISK_MARGIN`` to spare."""
    need_mb_s = needs["bytes_per_s"] / 1e6
    required = need_mb_s * DISK_MARGIN
    figures = {
        "path": measured.directory,
        "written_mb": round(measured.bytes_written / 1e6, 1),
        "seconds": round(measured.seconds, 3),
        "measured_mb_per_s": round(measured.mb_per_s, 1),
        "capture_mb_per_s": round(need_mb_s, 2),
        "required_mb_per_s": round(required, 2),
        "margin": DISK_MARGIN,
        "free_gb": round(measured.free_bytes / 1e9, 2),
        "capture": needs,
    }
    if measured.error:
        return Result(
            "disk_write_rate",
            FAIL,
            f"not measured: {measured.error}",
            figures,
            f"{measured.error}: free space on the sessions' disk, or measure less (--disk-mb)",
        )
    fix = ""
    if measured.mb_per_s < required:
        fix = (
            f"the sessions' disk writes {measured.mb_per_s:.1f} MB/s with fsync, the capture "
            f"needs {need_mb_s:.1f} MB/s ({needs['fps']:g} fps x "
            f"{needs['bytes_per_frame'] / 1e6:.2f} MB per RS frame) and {DISK_MARGIN:g}x that to "
            "spare: record to a faster disk (a local SSD, not a network or USB-2 drive: set "
            "rig.data_root), or write less (capture.raw=false, fewer anchors, a lower "
            "capture.fps or capture.output_size)"
        )
    summary = (
        f"{measured.mb_per_s:.1f} MB/s written with fsync ({figures['written_mb']:g} MB in "
        f"{measured.seconds:.2f} s) under {figures['path']}; the capture needs "
        f"{need_mb_s:.2f} MB/s, x{DISK_MARGIN:g} = {required:.2f} MB/s"
    )
    return Result("disk_write_rate", FAIL if fix else PASS, summary, figures, fix)


# -- running them ---------------------------------------------------------------------------


def software_facts() -> dict[str, Any]:
    """The host and the versions a bug report needs."""
    from rig import __version__

    def installed(name: str) -> str:
        try:
            return version(name)
        except PackageNotFoundError:
            return "not installed"

    return {
        "host": socket.gethostname(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "rsgs_rig": __version__,
        "depthai": installed("depthai"),
        "pid": os.getpid(),
    }


def run_hardware_check(
    inputs: DoctorInputs, link: Callable[[], McuLink], options: Options
) -> dict[str, Any]:
    """The MCU and camera checks on the live rig (the caller holds the MCU), and what the
    command line needs for the disk check and the report. ``link`` gives the MCU link in use
    (it is replaced when the MCU re-enumerates)."""
    ports = inputs.ports
    sync = ports.sync
    context = ports.context
    cal = context.calibration.timing
    sync.wait_converged(doctor.CLOCK_WAIT_S)
    if options.loopback:
        _check_inputs(options, sync.info)
    lost_before = link().stats.events_lost
    pinger = Pinger(lambda: link().ping(), options.pings)
    imu_reports = ports.bus.subscribe({Topic.IMU})
    try:
        window = run_window(inputs, options.duration_s)
        imu_batches = [batch for _, batch in imu_reports.drain()]
    finally:
        imu_reports.close()
    pinger.join()
    # The MCU after the window: its clock model, the events lost meanwhile, a reset.
    stats = {**inputs.link_stats, "events_lost": link().stats.events_lost - lost_before}
    resets = [window.fault] if window.fault.startswith("mcu reset") else []
    base = doctor.mcu_check(_McuInputs(sync, stats))
    mcu = mcu_result(base, sync.info, usb_board(sync.info.port), resets)
    if options.loopback:
        strobe = loopback_result(
            window.triggers,
            window.strobe_edges,
            options.wiring(),
            window.tick_hz,
            window.gs_offsets_ticks,
        )
    else:
        strobe = strobes_result(window)
    rs_lock = rs_lock_result(window, cal.rs_latency_us)
    checks = [
        mcu,
        strobe,
        rs_lock,
        rs_jitter_result(window, rs_lock),
        gs_latency_result(window, context.config.cameras.gs.frames_to_discard, cal.gs_latency_us),
        imu_result(inputs.imu, inputs.imu_absent, imu_batches),
        usb_result(
            pinger.rtts_us, pinger.lost, pinger.last_error, "during the window", window.probe.host
        ),
    ]
    return {
        "checks": [c.as_dict() for c in checks],
        "mcu": sync.info.as_dict(),
        "window": {
            "seconds": round(window.seconds, 2),
            "trigger_period_us": round(window.probe.period_us, 1),
            "gs_offset_us": round(window.gs_offsets_ticks[0] * 1e6 / window.tick_hz, 1),
            "host_load": dataclasses.asdict(window.probe.host),
        },
        "capture_write": capture_needs(ports),
        "data_root": str(context.config.data_root),
        "calibration_id": context.calibration.calibration_id,
        "software": software_facts(),
    }


def _check_inputs(options: Options, info: DeviceInfo) -> None:
    inputs = info.capabilities.strobe_inputs
    for name, index in (("RS", options.rs_input), ("GS", options.gs_input)):
        if index >= inputs:
            raise ValueError(f"--{name.lower()}-input {index}: this MCU has {inputs} strobe inputs")


def run_mcu_only(port: str, options: Options) -> dict[str, Any]:
    """The MCU checks alone, straight on ``port`` (no daemon, no cameras)."""
    from rig.daemon.sync import SyncController

    events: list[object] = []
    resets: list[str] = []

    def on_event(event: EventRecord) -> None:
        if isinstance(event.message, (TriggerEdge, StrobeEdge)):
            events.append(event.message)

    facts = software_facts()
    try:
        sync = SyncController(port, on_event, resets.append)
    except LinkError as error:
        checks = [mcu_unreachable(port, error)]
        checks += [skipped(name, "the MCU did not answer") for name in _MCU_CHECK_NAMES]
        return _port_report(checks, {}, facts, options)
    try:
        sync.stop_rs_train()  # a host before may have left a run going (or an RS train)
        sync.wait_converged(doctor.CLOCK_WAIT_S)
        stats_before = dict(sync.link.stats.__dict__)
        meter = HostMeter({})
        pinger = Pinger(sync.link.ping, options.pings)
        loopback = None
        if options.loopback:
            _check_inputs(options, sync.info)
            tick_hz = sync.info.capabilities.tick_hz
            schedule = window_schedule(tick_hz, 1e6 / PORT_MODE_FPS)
            events.clear()
            start_ticks = sync.run_schedule(schedule)
            time.sleep(options.duration_s)
            sync.stop()
            time.sleep(PAIRING_WINDOW_US / 1e6 + 0.3)  # the last edges' events
            triggers = [
                m
                for m in events
                if isinstance(m, TriggerEdge) and m.device_time_ticks >= start_ticks
            ]
            strobes = [m for m in events if isinstance(m, StrobeEdge)]
            loopback = loopback_result(
                triggers, strobes, options.wiring(), tick_hz, schedule.gs_offsets_ticks
            )
        pinger.join()
        host = meter.stop()
        stats = dict(sync.link.stats.__dict__)
        lost = stats["events_lost"] - stats_before["events_lost"]
        inputs = _McuInputs(sync, {**stats, "events_lost": lost})
        mcu = mcu_result(doctor.mcu_check(inputs), sync.info, usb_board(port), resets)
        info = sync.info.as_dict()
    finally:
        sync.close()
    strobe = loopback or skipped(
        "strobes_wired",
        "the camera strobes need the cameras (run through the daemon); the loopback "
        "self-test needs loopback wires and --loopback",
    )
    checks = [
        mcu,
        strobe,
        skipped("rs_fsin_lock", NO_CAMERAS),
        skipped("rs_interval_jitter", NO_CAMERAS),
        skipped("gs_snapshot_latency", NO_CAMERAS),
        skipped("imu", NO_CAMERAS),
        usb_result(
            pinger.rtts_us,
            pinger.lost,
            pinger.last_error,
            "during the loopback run" if options.loopback else "the MCU idle",
            host,
        ),
    ]
    return _port_report(checks, info, facts, options)


_MCU_CHECK_NAMES = (
    "strobes_wired",
    "rs_fsin_lock",
    "rs_interval_jitter",
    "gs_snapshot_latency",
    "imu",
    "usb_round_trip",
)


def _port_report(
    checks: list[Result], info: dict[str, Any], facts: dict[str, Any], options: Options
) -> dict[str, Any]:
    return {
        "checks": [c.as_dict() for c in checks],
        "mcu": info,
        "window": {"seconds": options.duration_s if options.loopback else 0.0},
        "capture_write": None,
        "data_root": "",
        "calibration_id": "",
        "software": facts,
    }


@dataclass(frozen=True)
class _McuPorts:
    sync: Any


@dataclass(frozen=True)
class _McuInputs:
    """What :func:`rig.daemon.doctor.mcu_check` reads of its inputs: the sync port (as
    ``ports.sync``) and the link's counters (here: over the check alone), with or without a
    rig around the MCU (``--port``)."""

    sync: Any
    link_stats: dict[str, int]

    @property
    def ports(self) -> _McuPorts:
        """The sync port where mcu_check looks for it."""
        return _McuPorts(self.sync)
