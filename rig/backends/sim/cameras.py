"""Simulated RS and GS cameras wired to the simulated MCU's trigger lines.

Each camera implements :class:`rig.backends.base.CameraBackend` and has two halves, as a
real camera has a sensor and a link to the host:

- the **sensor** decides at each trigger edge on its line (from
  :meth:`rig.backends.sim.mcu.SimMcu.add_trigger_listener`, in the MCU's thread, at the
  edge's time) whether it exposes (busy = exposure + readout, physical numbers), gives the
  frame its sequence number and records its truth; once the exposure is over in real time
  (every LED pulse inside it has happened) its thread drives the strobe output and hands
  the frame to the host queue. It never waits for pixels;
- the **host queue** (``host_queue_frames`` frames, bounded) feeds a render worker that
  renders the frame at the physical times the edge dictates (docs/timing-model.md, Anchor
  formula) and delivers it with its true timestamps, however late. A frame that finds the
  queue full, or waited in it longer than ``host_queue_max_age_us`` (its pixels would come
  after the daemon's pairing deadline), is lost there and delivered as a notice
  (``Frame.lost = "host_behind"``, no pixels) counted in ``host_behind_drops``: the one
  place a busy host loses frames.

The simulated world runs on the MCU's clock: scene time is device microseconds.

- RS (IMX378-like, continuous FSIN sync): row ``r`` starts exposing at
  ``t_rs + L_rs + r * tau``; an FSIN interval off the configured frame period by more
  than ``fsin_tolerance_us`` yields a frame flagged bad. The sensor waits for its first
  FSIN pulse; once it has run, it keeps its own frame clock: when no pulse comes for two
  of its frame times it free-runs on it (period ``(1 + rs_free_run_period_error) /
  fps``), and when pulses come back off that clock's phase
  (a train that stopped, or restarted at another phase) it re-locks: ``relock_frames``
  frames flagged bad, their exposure starting off the edge by a shrinking phase error
  (``relocks`` counts how often; a rig that keeps its train running re-locks once, at
  bring-up, if ever).
- GS (snapshot; mono and OV9282-like, or with ``colour`` AR0234-like as configs/sim.toml
  sets it): one frame per edge, exposed from ``t_gs + L_gs``; an edge
  closer than ``min_trigger_interval_us`` to the previous accepted one is ignored (the
  sensor is busy), the first ``degraded_first_frames`` frames after start are bad.

Faults per camera: dropped frames (sequence gaps), delayed delivery, a camera that stops
delivering, a disconnect (and reconnect after a while). Wiring faults
(:class:`SimWiringConfig`, ``[sim.wiring]``): an RS whose FSIN is not connected free-runs
at its own rate, a GS whose trigger is not connected never fires, swapped trigger lines
(the RS on the GS line and the other way round), unconnected strobe outputs.
"""

from __future__ import annotations

import collections
import queue
import random
import struct
import threading
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, replace

import numpy as np

from calibration.model import LATENCY_US, LINE_TIME_US
from calibration.timing_model import ReadoutDirection
from rig.backends.base import (
    CameraConfig,
    ConfigurationRefusedError,
    DisconnectedError,
    Frame,
    NoFramesError,
    SensorInfo,
    ShutterType,
    TriggerMode,
)
from rig.backends.sim.mcu import Channel, EdgeOnLine, SimMcu
from rig.backends.sim.optics import BeamSplitter, Intrinsics
from rig.backends.sim.render import (
    GS_CAMERA_DEFAULT,
    RS_CAMERA_DEFAULT,
    Camera,
    render_gs,
    render_rs,
)
from rig.backends.sim.render import CameraConfig as RenderConfig
from rig.backends.sim.scene import Scene
from rig.backends.sim.trajectory import Trajectory
from strictdata import limited

RENDER_MARGIN_US = 3_000  # wait this long past the exposure end for the MCU's LED edges
HOST_BEHIND = "host_behind"  # Frame.lost of a frame the full host queue lost
NO_FRAMES_TIMEOUT_S = 1.5
MAX_WAIT_S = 0.5  # longer than any exposure plus delivery the simulator models
FREE_RUN_POLL_S = 0.005  # how often a free-running sensor looks whether a pulse came
TRUTH_FRAMES = 600  # frames whose truth a camera keeps (the newest), 20 s at 30 fps


@dataclass(frozen=True)
class CameraFaults:
    """Fault injection for one simulated camera. Zero means "never"."""

    drop_rate: float = 0.0  # fraction of frames produced but never delivered
    delay_rate: float = 0.0  # fraction of frames delivered late ...
    delay_ms: float = 0.0  # ... by this much
    stop_after_frames: int = 0  # the camera silently stops delivering after N frames
    disconnect_after_frames: int = 0  # the camera disconnects after N frames ...
    reconnect_after_s: float = 0.0  # ... and comes back after this long (0: never)
    seed: int = 0


@dataclass(frozen=True)
class SimWiringConfig:
    """``[sim.wiring]``: how the MCU's trigger lines and strobe inputs reach the cameras."""

    rs_fsin_connected: bool = True  # False: the RS free-runs at its own rate
    rs_free_run_period_error: float = 0.003  # free-running period = (1 + this) / fps
    gs_trigger_connected: bool = True  # False: the GS never fires
    triggers_swapped: bool = False  # the RS on the GS line, the GS on the RS line
    strobes_connected: bool = True  # False: no exposure-active edges reach the MCU

    def line_of(self, channel: Channel) -> Channel | None:
        """The MCU trigger line a camera's trigger input (``channel``) is wired to, if any."""
        if channel == Channel.RS and not self.rs_fsin_connected:
            return None
        if channel == Channel.GS and not self.gs_trigger_connected:
            return None
        if self.triggers_swapped:
            return Channel.GS if channel == Channel.RS else Channel.RS
        return channel


@dataclass(frozen=True)
class SimRsConfig:
    """Physical truth of the simulated RS camera (IMX378-like)."""

    line_time_us: float = limited(40.0, **LINE_TIME_US)
    trigger_latency_us: float = limited(60.0, **LATENCY_US)
    readout_direction: ReadoutDirection = ReadoutDirection.TOP_DOWN
    intrinsics: Intrinsics = RS_CAMERA_DEFAULT.intrinsics
    colour: bool = True
    noise_sigma_dn: float = 2.0
    seed: int = 0
    fsin_tolerance_us: float = 200.0
    relock_frames: int = 4  # unsynchronised (bad) frames after pulses resume off its phase
    delivery_latency_us: float = 3_000.0
    timestamp_jitter_us: float = 20.0
    strobe_input: int = 0  # MCU input its exposure-active output drives; -1 none
    sensor_name: str = "SIM-IMX378"
    stamp_truth: bool = False  # write the trigger edge's truth into row 0 (see stamp_truth)
    host_queue_frames: int = 16  # exposed frames awaiting render; more: host_behind; 0 = no bound
    host_queue_max_age_us: float = 300_000.0  # older when its render would start: host_behind
    faults: CameraFaults = CameraFaults()


@dataclass(frozen=True)
class SimGsConfig:
    """Physical truth of the simulated GS camera, seen through the splitter: mono
    (OV9282-like) unless ``colour`` (AR0234-like; what configs/sim.toml sets)."""

    trigger_latency_us: float = limited(25.0, **LATENCY_US)
    min_trigger_interval_us: float = 4_000.0
    intrinsics: Intrinsics = GS_CAMERA_DEFAULT.intrinsics
    beam_splitter: BeamSplitter = BeamSplitter()
    colour: bool = False
    noise_sigma_dn: float = 2.0
    seed: int = 1
    n_subframes: int = 1
    degraded_first_frames: int = 0
    delivery_latency_us: float = 2_000.0
    timestamp_jitter_us: float = 20.0
    strobe_input: int = 1
    sensor_name: str = "SIM-OV9282"
    stamp_truth: bool = False
    host_queue_frames: int = 16  # as SimRsConfig.host_queue_frames
    host_queue_max_age_us: float = 300_000.0  # as SimRsConfig.host_queue_max_age_us
    faults: CameraFaults = CameraFaults()


TRUTH_STAMP = struct.Struct("<dII")  # edge time us, frame index, slot
TRUTH_STAMP_PIXELS = TRUTH_STAMP.size


def stamp_truth(image: np.ndarray, edge: EdgeOnLine) -> None:
    """Write the edge's time, frame index and slot into the first pixels of row 0.

    Tests read them back from recorded raw frames to prove each frame was paired with the
    trigger that exposed it (the pymmcore-plus trick).
    """
    plane = image[0] if image.ndim == 2 else image[0, :, 0]
    plane[:TRUTH_STAMP_PIXELS] = np.frombuffer(
        TRUTH_STAMP.pack(edge.device_time_us, edge.frame_index, edge.slot), np.uint8
    )


def read_truth_stamp(image: np.ndarray) -> tuple[float, int, int]:
    """Inverse of :func:`stamp_truth`: (edge time us, frame index, slot)."""
    plane = image[0] if image.ndim == 2 else image[0, :, 0]
    return TRUTH_STAMP.unpack(np.ascontiguousarray(plane[:TRUTH_STAMP_PIXELS]).tobytes())


@dataclass(frozen=True)
class FrameTruth:
    """What the simulator knows about a frame it produced (tests compare against it)."""

    sequence: int
    frame_index: int  # RS frame index of the trigger edge
    slot: int
    edge_counter: int
    edge_time_us: float
    exposure_start_us: float
    delivered: bool


@dataclass(frozen=True)
class Exposure:
    """A frame the sensor exposed: its edge, window, sequence and what its faults decided."""

    edge: EdgeOnLine
    sequence: int
    start_us: float
    end_us: float
    bad: bool
    delivered: bool  # False: a configured drop, stop or disconnect loses it
    disconnects: bool  # the camera disconnects after this frame
    jitter_ns: int
    extra_delay_s: float
    config: CameraConfig  # the exposure and gain in force at the edge


def render_config(config: SimRsConfig | SimGsConfig) -> RenderConfig:
    """The renderer's camera for a simulated camera's truth (GS: seen through the splitter)."""
    return RenderConfig(
        intrinsics=config.intrinsics,
        colour=config.colour,
        noise_sigma_dn=config.noise_sigma_dn,
        seed=config.seed,
        beam_splitter=getattr(config, "beam_splitter", None),
    )


class SimWorld:
    """The scene, the trajectory and the LED state shared by both cameras."""

    def __init__(self, scene: Scene, trajectory: Trajectory) -> None:
        self.scene = scene
        self.trajectory = trajectory
        self._led_on_us: list[tuple[float, float]] = []
        self._lock = threading.Lock()

    def on_edge(self, edge: EdgeOnLine) -> None:
        """Trigger-line listener: an LED edge lights the LED for its pulse width."""
        if edge.channel == Channel.LED:
            with self._lock:
                self._led_on_us.append((edge.device_time_us, edge.device_time_us + edge.pulse_us))
                self._led_on_us = [
                    iv for iv in self._led_on_us if iv[1] > edge.device_time_us - 2e6
                ]

    def switch(self, scene: Scene, trajectory: Trajectory) -> None:
        """Show ``scene`` along ``trajectory`` from the next frame on (``rig sim scene``)."""
        with self._lock:
            self.scene, self.trajectory = scene, trajectory

    def scene_at(self, start_us: float, end_us: float) -> Scene:
        """The scene with the LED intervals that overlap ``[start_us, end_us]``."""
        if self.scene.led is None:
            return self.scene
        with self._lock:
            intervals = [iv for iv in self._led_on_us if iv[1] > start_us and iv[0] < end_us]
        return self.scene.with_led_on_intervals(intervals)


class SimCamera(ABC):
    """Common machinery of the simulated cameras; see :class:`SimRsCamera`, :class:`SimGsCamera`."""

    channel: Channel
    shutter: ShutterType
    allowed_trigger_mode: TriggerMode
    readout_direction = ReadoutDirection.TOP_DOWN

    def __init__(
        self,
        mcu: SimMcu,
        world: SimWorld,
        config: SimRsConfig | SimGsConfig,
        wiring: SimWiringConfig = SimWiringConfig(),
    ) -> None:
        self.mcu = mcu
        self.world = world
        self.sim_config = config
        self.wiring = wiring
        self.line = wiring.line_of(self.channel)
        self.camera = Camera(render_config(config))
        self.sensor_name = config.sensor_name
        self.faults = config.faults
        self.delivery_latency_us = config.delivery_latency_us
        self.timestamp_jitter_us = config.timestamp_jitter_us
        self.strobe_input = config.strobe_input if wiring.strobes_connected else -1
        self.stamp = config.stamp_truth
        # The newest TRUTH_FRAMES frames' truth (a daemon on the simulated rig runs for days).
        self.truth: collections.deque[FrameTruth] = collections.deque(maxlen=TRUTH_FRAMES)
        self.host_behind_drops = 0  # frames lost in the full host queue
        self.config: CameraConfig | None = None
        self._lit_for: float | None = None  # exposure x gain the scene is lit for
        self._rng = random.Random(config.faults.seed)
        self._exposures: queue.Queue[Exposure | None] = queue.Queue()
        self._host_queue: queue.Queue[Exposure | None] = queue.Queue(config.host_queue_frames)
        self._frames: queue.Queue[Frame] = queue.Queue()
        self._lock = threading.RLock()  # the sensor's state: edges come from the MCU's thread
        self._armed = False
        self._opened = False
        self._sequence = 0
        self._frames_since_start = 0
        self._started_s = 0.0
        self._last_frame_s: float | None = None
        self._disconnected_until_s: float | None = None
        self._worker: threading.Thread | None = None
        self._renderer: threading.Thread | None = None
        mcu.add_trigger_listener(self._on_edge)

    # -- CameraBackend -----------------------------------------------------------------

    def open(self) -> SensorInfo:
        """Connect (always succeeds for a simulated camera) and return the sensor info."""
        self._opened = True
        return self.sensor_info

    @property
    def sensor_info(self) -> SensorInfo:
        """Sensor facts in the simulated mode."""
        return SensorInfo(
            name=self.sensor_name,
            shutter=self.shutter,
            width=self.camera.width_px,
            height=self.camera.height_px,
            rows_read_out=self.camera.height_px,
            readout_direction=self.readout_direction,
            color=self.camera.config.colour,
        )

    def configure(self, config: CameraConfig) -> None:
        """Check and apply a configuration; refuse what the real sensor would refuse."""
        size = (self.camera.width_px, self.camera.height_px)
        if (config.width, config.height) != size:
            raise ConfigurationRefusedError(
                f"{self.sensor_name}: resolution {config.width}x{config.height} is not the "
                f"simulated sensor mode {size[0]}x{size[1]}; set the camera resolution to it"
            )
        if config.trigger_mode != self.allowed_trigger_mode:
            raise ConfigurationRefusedError(
                f"{self.sensor_name}: trigger mode {config.trigger_mode.value} is not supported; "
                f"this sensor runs in {self.allowed_trigger_mode.value}"
            )
        period_us = 1e6 / config.fps
        if not 0 < config.exposure_us < period_us:
            raise ConfigurationRefusedError(
                f"{self.sensor_name}: exposure {config.exposure_us:.0f} us must be positive and "
                f"shorter than the {period_us:.0f} us frame period at {config.fps:g} fps"
            )
        self.config = config
        if self._lit_for is None:
            self._lit_for = config.exposure_us * config.iso_gain

    def set_controls(self, exposure_us: float, iso_gain: float) -> None:
        """Change exposure and gain from the next trigger edge on (streaming or not).

        The simulated scene is lit for the exposure and gain first configured: the signal
        scales by their product against that, saturating at 255 (the LED's contribution,
        a pulse inside the exposure, scales with the gain only).
        """
        if self.config is None:
            raise ConfigurationRefusedError(
                f"{self.sensor_name}: configure() before set_controls()"
            )
        period_us = 1e6 / self.config.fps
        if not 0 < exposure_us < period_us:
            raise ConfigurationRefusedError(
                f"{self.sensor_name}: exposure {exposure_us:g} us must be positive and shorter "
                f"than the {period_us:.0f} us frame period at {self.config.fps:g} fps"
            )
        if not iso_gain > 0:
            raise ConfigurationRefusedError(
                f"{self.sensor_name}: iso_gain {iso_gain:g} must be positive"
            )
        with self._lock:
            self.config = replace(self.config, exposure_us=exposure_us, iso_gain=iso_gain)

    def _signal_scale(self, config: CameraConfig) -> float:
        """The signal of ``config`` against the exposure and gain the scene is lit for."""
        return config.exposure_us * config.iso_gain / (self._lit_for or 1.0)

    def start(self) -> None:
        """Arm for triggers; frames follow the trigger edges from now on."""
        if self.config is None:
            raise ConfigurationRefusedError(f"{self.sensor_name}: configure() before start()")
        self._armed = True
        self._started_s = time.monotonic()
        self._last_frame_s = None
        self._frames_since_start = 0
        if self._worker is None:
            self._worker = threading.Thread(
                target=self._sense, name=f"sim-{self.sensor_name}", daemon=True
            )
            self._renderer = threading.Thread(
                target=self._render_queued, name=f"sim-{self.sensor_name}-render", daemon=True
            )
            self._worker.start()
            self._renderer.start()

    def get_frame(self, timeout_s: float) -> Frame | None:
        """Next delivered frame, None on timeout; NoFramesError / DisconnectedError on faults."""
        now = time.monotonic()
        if self._disconnected_until_s is not None:
            if now < self._disconnected_until_s:
                raise DisconnectedError(f"{self.sensor_name}: camera disconnected")
            self._disconnected_until_s = None
        try:
            frame = self._frames.get(timeout=timeout_s)
        except queue.Empty:
            frame = None
        now = time.monotonic()
        if frame is not None:
            self._last_frame_s = now
            return frame
        if (
            self._armed
            and self._last_frame_s is None
            and now - self._started_s > NO_FRAMES_TIMEOUT_S
        ):
            raise NoFramesError(
                f"{self.sensor_name}: armed for {self.allowed_trigger_mode.value} triggers but no "
                f"frame for {now - self._started_s:.1f} s: is the MCU schedule running and "
                "wired to this camera's trigger input?"
            )
        return None

    def stop(self) -> None:
        """Disarm: later trigger edges produce no frames."""
        self._armed = False

    def close(self) -> None:
        """Stop the sensor and render threads. Safe to call twice."""
        self._armed = False
        if self._worker is not None:
            self._exposures.put(None)
            self._worker.join(timeout=2.0)
            self._worker = None
        if self._renderer is not None:
            self._host_queue.put(None)
            self._renderer.join(timeout=2.0)
            self._renderer = None

    # -- internals -----------------------------------------------------------------------

    def _on_edge(self, edge: EdgeOnLine) -> None:
        self.world.on_edge(edge)
        if edge.channel == self.line and self._armed:
            self._expose(edge)

    def _expose(self, edge: EdgeOnLine, free_run: bool = False) -> None:
        """The sensor at the trigger edge (or at a ``free_run`` frame start of its own
        clock): expose or not, and the frame's fate (no pixels)."""
        config = self.config
        assert config is not None
        with self._lock:
            accepted, bad = (True, False) if free_run else self._accept(edge, config)
            if not accepted:
                return
            start_us, end_us = self._exposure_window_us(edge, config)
            sequence = self._sequence
            self._sequence += 1
            self._frames_since_start += 1
            faults = self.faults
            drop = self._rng.random() < faults.drop_rate
            stopped = bool(faults.stop_after_frames and sequence >= faults.stop_after_frames)
            disconnects = bool(
                faults.disconnect_after_frames and sequence + 1 == faults.disconnect_after_frames
            )
            jitter_ns = int(self._rng.uniform(-1, 1) * self.timestamp_jitter_us * 1000)
            delayed = self._rng.random() < faults.delay_rate
            self.truth.append(
                FrameTruth(
                    sequence,
                    edge.frame_index,
                    edge.slot,
                    edge.edge_counter,
                    edge.device_time_us,
                    start_us,
                    not (drop or stopped),
                )
            )
        self._exposures.put(
            Exposure(
                edge,
                sequence,
                start_us,
                end_us,
                bad,
                not (drop or stopped),
                disconnects,
                jitter_ns,
                faults.delay_ms / 1000 if delayed else 0.0,
                config,
            )
        )

    def _sense(self) -> None:
        """After each exposure: the strobe, faults, and the hand-off to the host queue."""
        while (exposure := self._exposures.get()) is not None:
            self._wait_until_device_us(exposure.end_us + RENDER_MARGIN_US)
            self._strobe(exposure.start_us, exposure.end_us)
            if exposure.disconnects:
                back = self.faults.reconnect_after_s or float("inf")
                self._disconnected_until_s = time.monotonic() + back
            if not exposure.delivered or self._disconnected_until_s is not None:
                continue
            try:
                self._host_queue.put_nowait(exposure)
            except queue.Full:
                self._lose(exposure)

    def _lose(self, exposure: Exposure) -> None:
        """The host queue lost this frame: count it and deliver its notice."""
        self.host_behind_drops += 1
        self._frames.put(self._frame(exposure, np.zeros((0, 0), np.uint8), HOST_BEHIND))

    def _render_queued(self) -> None:
        """The host side: render each queued frame and deliver it, late if need be."""
        max_age_ns = self.sim_config.host_queue_max_age_us * 1000
        while (exposure := self._host_queue.get()) is not None:
            age_ns = time.monotonic_ns() - self.mcu.host_ns_at(exposure.end_us)
            if max_age_ns > 0 and age_ns > max_age_ns:
                self._lose(exposure)
                continue
            image = self._render(exposure.edge, exposure.config, exposure.start_us)
            if self.stamp:
                stamp_truth(image, exposure.edge)
            self._wait_until_device_us(exposure.end_us + self.delivery_latency_us)
            if exposure.extra_delay_s:
                time.sleep(exposure.extra_delay_s)
            self._frames.put(self._frame(exposure, image))

    def _frame(self, exposure: Exposure, image: np.ndarray, lost: str = "") -> Frame:
        """The delivered frame (or lost-frame notice) of an exposure, true timestamps."""
        host_ns = self.mcu.host_ns_at(exposure.start_us) + exposure.jitter_ns
        return Frame(
            image=image,
            sequence=exposure.sequence,
            device_time_ns=host_ns,  # camera clock synced to the host, like depthai
            host_time_ns=host_ns,
            exposure_us=exposure.config.exposure_us,
            sensor=self.sensor_info,
            timestamp_reference="exposure_start",
            bad=exposure.bad,
            lost=lost,
        )

    def _wait_until_device_us(self, device_us: float) -> None:
        delay_s = (self.mcu.host_ns_at(device_us) - time.monotonic_ns()) / 1e9
        # An MCU reset restarts its clock: a time of the old clock must not block the worker.
        if delay_s > 0:
            time.sleep(min(delay_s, MAX_WAIT_S))

    def _strobe(self, start_us: float, end_us: float) -> None:
        if self.strobe_input < 0:
            return
        tick_hz = self.mcu.config.tick_hz
        self.mcu.strobe_edge(self.strobe_input, True, int(start_us * tick_hz / 1e6))
        self.mcu.strobe_edge(self.strobe_input, False, int(end_us * tick_hz / 1e6))

    @abstractmethod
    def _accept(self, edge: EdgeOnLine, config: CameraConfig) -> tuple[bool, bool]:
        """Whether the sensor takes this edge, and whether the frame will be bad."""

    @abstractmethod
    def _exposure_window_us(self, edge: EdgeOnLine, config: CameraConfig) -> tuple[float, float]:
        """Device-time start and end of the whole frame's exposure."""

    @abstractmethod
    def _render(self, edge: EdgeOnLine, config: CameraConfig, start_us: float) -> np.ndarray:
        """The frame's pixels."""


class SimRsCamera(SimCamera):
    """Rolling-shutter camera in continuous FSIN sync."""

    channel = Channel.RS
    shutter = ShutterType.ROLLING
    serial = "sim-rs"
    allowed_trigger_mode = TriggerMode.CONTINUOUS_SYNC

    def __init__(
        self,
        mcu: SimMcu,
        world: SimWorld,
        config: SimRsConfig,
        wiring: SimWiringConfig = SimWiringConfig(),
    ) -> None:
        super().__init__(mcu, world, config, wiring)
        self.readout_direction = config.readout_direction
        self.relocks = 0  # times the sensor had to re-lock to a train off its own phase
        self._last_fsin_us: float | None = None
        self._last_start_us: float | None = None  # the sensor's frame clock: its last start
        self._relock_left = 0
        self._free_ran = False  # the last frame started on the sensor's own clock
        self._phase_error_us = 0.0  # the re-locking frame's start minus its synced start
        self._free_run: threading.Thread | None = None

    def start(self) -> None:
        """Arm; the sensor free-runs on its own frame clock whenever FSIN pulses stop."""
        super().start()
        if self._free_run is None:
            self._free_run = threading.Thread(
                target=self._free_running, name=f"sim-{self.sensor_name}-free-run", daemon=True
            )
            self._free_run.start()

    def _own_period_us(self) -> float:
        assert self.config is not None
        return (1 + self.wiring.rs_free_run_period_error) * 1e6 / self.config.fps

    def _free_running(self) -> None:
        """Frame starts on the sensor's own clock when no FSIN pulse came for two of its
        frame times (none is wired, or the train stopped), unrelated to the MCU's clock;
        a train at a longer period than the sensor's own keeps it following the pulses. It
        starts with the first pulse, or at arming when FSIN is not connected. Whether a
        pulse came is decided on device time: the slot is taken only once the MCU has driven
        its lines past it, however late a loaded host runs this thread."""
        ticks_per_us = self.mcu.config.tick_hz / 1e6
        latency_us = self.sim_config.trigger_latency_us
        frame = 0
        while self._worker is not None:
            with self._lock:
                last = self._last_start_us
                if last is None and self.line is None and self._armed:
                    now_us = self.mcu.device_us_at(time.monotonic_ns())
                    last = self._last_start_us = now_us
            if last is None or not self._armed:
                time.sleep(FREE_RUN_POLL_S)
                continue
            # A locked sensor waits out one missed pulse before it runs on its own clock.
            next_us = last + (1 if self._free_ran else 2) * self._own_period_us()
            self._wait_until_device_us(next_us)
            decided_us = next_us - latency_us + self.sim_config.fsin_tolerance_us
            while self._last_start_us == last and self.mcu.lines_driven_until_us() < decided_us:
                time.sleep(FREE_RUN_POLL_S)
            with self._lock:
                if self._last_start_us != last:
                    continue  # a pulse came: the sensor followed it
                self._last_start_us = next_us
                self._free_ran = True
                if self._armed:
                    ticks = int((next_us - latency_us) * ticks_per_us)
                    t_us = next_us - latency_us
                    self._expose(EdgeOnLine(Channel.RS, 0, frame, frame, ticks, t_us, 0.0, 0), True)
                    frame += 1

    def _accept(self, edge: EdgeOnLine, config: CameraConfig) -> tuple[bool, bool]:
        """Lock to the pulse: exact, unless it comes off the phase the sensor free-ran on
        (its train stopped and started again): then it re-locks, its frames bad."""
        previous, self._last_fsin_us = self._last_fsin_us, edge.device_time_us
        synced_us = edge.device_time_us + self.sim_config.trigger_latency_us
        last, self._last_start_us = self._last_start_us, synced_us
        tolerance_us = self.sim_config.fsin_tolerance_us
        free_ran, self._free_ran = self._free_ran, False
        if last is not None and free_ran:
            period_us = self._own_period_us()
            error_us = (last - synced_us + period_us / 2) % period_us - period_us / 2
            if abs(error_us) > tolerance_us:
                self.relocks += 1
                self._relock_left = self.sim_config.relock_frames
                self._phase_error_us = error_us
        if self._relock_left > 0:
            fraction = self._relock_left / self.sim_config.relock_frames
            self._relock_left -= 1
            self._last_start_us = synced_us + self._phase_error_us * fraction
            return True, True
        if previous is None:
            return True, False
        interval_us = edge.device_time_us - previous
        return True, abs(interval_us - 1e6 / config.fps) > tolerance_us

    def _exposure_window_us(self, edge: EdgeOnLine, config: CameraConfig) -> tuple[float, float]:
        """The window of the frame the sensor just started (synced, re-locking or free)."""
        c = self.sim_config
        start = self._last_start_us
        assert start is not None
        end = start + (self.camera.height_px - 1) * c.line_time_us + config.exposure_us
        return start, end

    def _render(self, edge: EdgeOnLine, config: CameraConfig, start_us: float) -> np.ndarray:
        c = self.sim_config
        end_us = start_us + (self.camera.height_px - 1) * c.line_time_us + config.exposure_us
        return render_rs(
            self.world.scene_at(start_us, end_us),
            self.world.trajectory,
            self.camera,
            start_us,
            self.sim_config.line_time_us,
            config.exposure_us,
            self.sim_config.readout_direction,
            self._signal_scale(config),
        )


class SimGsCamera(SimCamera):
    """Global-shutter camera in snapshot trigger mode, mirrored through the beam splitter."""

    channel = Channel.GS
    shutter = ShutterType.GLOBAL
    serial = "sim-gs"
    allowed_trigger_mode = TriggerMode.SNAPSHOT

    def __init__(
        self,
        mcu: SimMcu,
        world: SimWorld,
        config: SimGsConfig,
        wiring: SimWiringConfig = SimWiringConfig(),
    ) -> None:
        super().__init__(mcu, world, config, wiring)
        self._last_accepted_us: float | None = None

    def _accept(self, edge: EdgeOnLine, config: CameraConfig) -> tuple[bool, bool]:
        previous = self._last_accepted_us
        # A negative interval is an MCU reset (its clock restarted), not a busy sensor.
        if previous is not None and (
            0 <= edge.device_time_us - previous < self.sim_config.min_trigger_interval_us
        ):
            return False, False  # the sensor is still busy with the previous frame
        self._last_accepted_us = edge.device_time_us
        degraded = self._frames_since_start < self.sim_config.degraded_first_frames
        return True, degraded

    def _exposure_window_us(self, edge: EdgeOnLine, config: CameraConfig) -> tuple[float, float]:
        start = edge.device_time_us + self.sim_config.trigger_latency_us
        return start, start + config.exposure_us

    def _render(self, edge: EdgeOnLine, config: CameraConfig, start_us: float) -> np.ndarray:
        end_us = start_us + config.exposure_us
        return render_gs(
            self.world.scene_at(start_us, end_us),
            self.world.trajectory,
            self.camera,
            start_us,
            config.exposure_us,
            self.sim_config.n_subframes,
            self._signal_scale(config),
        )
