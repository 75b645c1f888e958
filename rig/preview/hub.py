"""Live preview in rerun: the daemon's frames, pairs and health streamed to viewers or files.

Capture never waits for the preview. The hub is a *lossy* consumer of the frame bus: with
no client attached it takes nothing; with one, its quick bus filter notes trigger edges
and decimates pairs to ``rate_hz``, and its subscription holds at most ``QUEUE_LENGTH``
pairs, dropping the oldest when full, so a publisher never blocks on it
(docs/hardware.md: the gRPC sink applies back-pressure). One worker thread registers,
measures (:mod:`rig.preview.metrics`), JPEG-compresses and logs to the rerun recording
stream of each client (a file sink for ``rig preview --save``, a gRPC server a viewer
connects to otherwise), in the layout of :mod:`rig.preview.paths`.

``rig preview --align`` without a session starts an
:class:`~rig.engine.alignment.AlignmentRun`: the MCU is armed with one GS offset at the
middle anchor and pairs are produced without recording.
"""

from __future__ import annotations

import contextlib
import ctypes
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from calibration.registration import RegistrationMaps
from firmware_protocol.messages import Channel
from rig.engine.alignment import AlignmentRun
from rig.engine.bus import PairEvent, Topic
from rig.engine.lease import McuLease
from rig.engine.schedule_run import RunPorts
from rig.preview.exposure import exposure_stats
from rig.preview.metrics import DEFAULT_MARKER_DICTIONARY, luma, measure_pair, trigger_jitter_us
from rig.preview.overlays import checkerboard, edge_overlay, false_colour
from rig.preview.paths import (
    ALIGNMENT_RESIDUAL,
    ANCHOR_ROW,
    ANCHOR_ROW_ESTIMATED,
    APPLICATION_ID,
    BOARD_MARKERS,
    BOARD_RESIDUAL,
    CLOCK_OFFSET,
    CLOCK_UNCERTAINTY,
    DISPLACEMENT_PER_ROW,
    EXPOSURE_SCALARS,
    GS_DARK,
    GS_FPS,
    GS_HISTOGRAM,
    GS_RAW,
    GS_REGISTERED,
    GS_SATURATED,
    IMU_GYRO,
    IMU_SCALARS,
    MCU_TIME_TIMELINE,
    OVERLAY_CHECKERBOARD,
    OVERLAY_EDGES,
    OVERLAY_FALSE_COLOUR,
    PAIR_DROPS,
    PAIRS_PER_S,
    PARALLAX,
    PREVIEW_DROPS,
    PREVIEW_ERRORS,
    RS_ANCHOR_ROW,
    RS_DARK,
    RS_ESTIMATED_ANCHOR_ROW,
    RS_FPS,
    RS_HISTOGRAM,
    RS_IMAGE,
    RS_SATURATED,
    STATUS_SCALARS,
    TRIGGER_INDEX_TIMELINE,
    TRIGGER_JITTER,
    TRIGGER_RATE,
    blueprint,
    free_port,
)

QUEUE_LENGTH = 4
DEFAULT_RATE_HZ = 5.0
STATUS_INTERVAL_S = 0.5
LEASE_S = 15.0  # a client that has not called preview_status for this long is stopped
JPEG_QUALITY = 80
RATE_WINDOW_S = 2.0
JITTER_EDGES = 60
GRPC_MEMORY_LIMIT = "512MiB"


# -- the hub ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PreviewStarted:
    """Reply to ``preview_start``."""

    preview_id: str
    kind: str  # "save" | "serve"
    target: str  # file path or gRPC URL


@dataclass(frozen=True)
class PreviewStatus:
    """Reply to ``preview_status``."""

    preview_id: str
    images: int
    scalars: int
    queue_drops: int
    error: str
    aligning: bool
    session: bool
    latest: dict[str, float]


@dataclass(frozen=True)
class PreviewStopped:
    """Reply to ``preview_stop``."""

    preview_id: str
    kind: str
    target: str
    images: int
    scalars: int
    queue_drops: int
    error: str


@dataclass
class _Client:
    """One preview client: its rerun stream and what has been logged to it."""

    preview_id: str
    recording: Any  # rerun.RecordingStream
    align: bool
    kind: str  # "save" | "serve"
    target: str  # file path or gRPC URL
    rate_hz: float  # pairs per second this client wants at most
    last_seen_s: float = field(default_factory=time.monotonic)
    images: int = 0
    scalars: int = 0
    error: str = ""


class PreviewHub:
    """Owns the preview clients, the lossy bus subscription and the worker that logs to rerun.

    ``camera_rates`` gives each camera's frame rate; ``session_drops`` the running
    session's drop count (None: no session).
    """

    def __init__(
        self,
        ports: RunPorts,
        lease: McuLease,
        camera_rates: Callable[[], dict[str, float]],
        session_drops: Callable[[], int | None],
    ) -> None:
        self._ports = ports
        self._lease = lease
        self._camera_rates = camera_rates
        self._session_drops = session_drops
        self._clients: dict[str, _Client] = {}
        self._clients_lock = threading.Lock()
        self._log_lock = threading.Lock()  # held by the worker while it logs
        self._subscription = ports.bus.subscribe(
            {Topic.PAIR, Topic.EDGE, Topic.IMU},
            {Topic.PAIR: QUEUE_LENGTH, Topic.EDGE: 1, Topic.IMU: 1},
            self._admit,
        )
        self._gyro_deg_s: np.ndarray | None = None  # the newest IMU report's mean rate
        self._closing = threading.Event()
        self._worker: threading.Thread | None = None
        self._alignment: AlignmentRun | None = None
        self._maps: RegistrationMaps | None = None
        self.rate_hz = DEFAULT_RATE_HZ
        self.marker_dictionary = DEFAULT_MARKER_DICTIONARY
        self._last_accept_s = 0.0
        self._pair_times: deque[float] = deque(maxlen=1000)
        self._rs_edges: deque[tuple[int, float, float]] = deque(maxlen=JITTER_EDGES)
        self._last_trigger_index = 0
        self._latest: dict[str, float] = {}

    @property
    def active(self) -> bool:
        """True while at least one client is attached."""
        return bool(self._clients)

    @property
    def queue_drops(self) -> int:
        """Pairs the bus dropped because the worker was busy."""
        return self._subscription.dropped[Topic.PAIR]

    # -- control ----------------------------------------------------------------------------

    def start_client(
        self,
        save_path: str | None = None,
        align: bool = False,
        rate_hz: float = DEFAULT_RATE_HZ,
        grpc_port: int | None = None,
        marker_dictionary: str = DEFAULT_MARKER_DICTIONARY,
    ) -> PreviewStarted:
        """Attach a client: a file sink at ``save_path``, else a gRPC server; returns its id."""
        import rerun as rr

        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be positive, got {rate_hz}")
        if not hasattr(cv2.aruco, marker_dictionary):
            raise ValueError(f"unknown ArUco dictionary {marker_dictionary!r} (e.g. DICT_5X5_100)")
        preview_id = uuid.uuid4().hex[:12]
        recording = rr.RecordingStream(APPLICATION_ID, recording_id=preview_id)
        if save_path:
            path = Path(save_path)
            if not path.parent.is_dir():
                raise ValueError(f"cannot save the preview to {path}: no directory {path.parent}")
            recording.save(path, default_blueprint=blueprint())
            kind, target = "save", str(path)
        else:
            port = int(grpc_port) if grpc_port else free_port()
            target = recording.serve_grpc(
                grpc_port=port,
                default_blueprint=blueprint(),
                server_memory_limit=GRPC_MEMORY_LIMIT,
            )
            kind = "serve"
        self._log_static(recording)
        client = _Client(preview_id, recording, align, kind, target, rate_hz)
        with self._clients_lock:
            self._clients[preview_id] = client
            self.rate_hz = max(c.rate_hz for c in self._clients.values())
            self.marker_dictionary = marker_dictionary
        self._ensure_worker()
        try:
            self._update_alignment()
        except Exception:  # e.g. a schedule the rig cannot run: detach before reporting
            self.stop_client(preview_id)
            raise
        return PreviewStarted(preview_id, kind, target)

    def client_status(self, preview_id: str) -> PreviewStatus:
        """What a client received so far and the latest metrics; renews its lease."""
        client = self._client(preview_id)
        client.last_seen_s = time.monotonic()
        alignment = self._alignment
        return PreviewStatus(
            preview_id=preview_id,
            images=client.images,
            scalars=client.scalars,
            queue_drops=self.queue_drops,
            error=client.error,
            aligning=alignment is not None and alignment.armed,
            session=self._session_drops() is not None,
            latest=dict(self._latest),
        )

    def stop_client(self, preview_id: str) -> PreviewStopped:
        """Detach a client, flush and close its sink; returns what it received."""
        client = self._client(preview_id)
        with self._log_lock, self._clients_lock:
            self._clients.pop(preview_id, None)
            self.rate_hz = max((c.rate_hz for c in self._clients.values()), default=DEFAULT_RATE_HZ)
        self._update_alignment()
        self._close_client(client)
        return PreviewStopped(
            preview_id=preview_id,
            kind=client.kind,
            target=client.target,
            images=client.images,
            scalars=client.scalars,
            queue_drops=self.queue_drops,
            error=client.error,
        )

    def close(self) -> None:
        """Stop the alignment run, the worker, and every client's sink."""
        self._closing.set()
        self._subscription.wake()
        alignment, self._alignment = self._alignment, None
        if alignment is not None:
            alignment.stop()
        if self._worker is not None:
            self._worker.join(timeout=5.0)
        with self._clients_lock:
            clients, self._clients = list(self._clients.values()), {}
        for client in clients:
            self._close_client(client)
        self._subscription.close()

    # -- internals --------------------------------------------------------------------------

    def _client(self, preview_id: str) -> _Client:
        client = self._clients.get(preview_id)
        if client is None:
            raise ValueError(f"no preview {preview_id!r} (it was stopped, or its lease expired)")
        return client

    def _close_client(self, client: _Client) -> None:
        try:
            client.recording.flush(timeout_sec=10.0)
            client.recording.disconnect()
        except Exception as error:  # report, the daemon goes on
            client.error = client.error or f"closing the preview failed: {error}"
        return_freed_memory()

    def _ensure_worker(self) -> None:
        if self._worker is None or not self._worker.is_alive():
            self._worker = threading.Thread(target=self._work, name="preview", daemon=True)
            self._worker.start()

    def use_ports(self, ports: RunPorts) -> None:
        """Plan later alignment runs on ``ports`` (new camera settings); a running one is
        restarted on them."""
        with self._clients_lock:
            self._ports = ports
            alignment, self._alignment = self._alignment, None
            if alignment is not None:
                alignment.stop()
            self._update_alignment()

    def _update_alignment(self) -> None:
        """Run an alignment run while an aligning client is attached."""
        wanted = any(client.align for client in list(self._clients.values()))
        if wanted and self._alignment is None:
            self._alignment = AlignmentRun(self._ports, self._lease)
        elif not wanted and self._alignment is not None:
            alignment, self._alignment = self._alignment, None
            alignment.stop()

    def registration_maps(self) -> RegistrationMaps:
        """The session's registration (the config's crop and output size), built once."""
        if self._maps is None:
            self._maps = self._ports.context.session_geometry().maps
        return self._maps

    def _admit(self, topic: Topic, item: Any) -> bool:
        """Bus filter (publisher threads, never blocks): note edges, decimate pairs."""
        if not self.active:
            return False
        now = time.monotonic()
        if topic is Topic.EDGE:
            if item.channel == Channel.RS:
                tick_hz = self._ports.sync.info.capabilities.tick_hz
                self._rs_edges.append(
                    (item.frame_index, item.device_time_ticks * 1e6 / tick_hz, now)
                )
            return False  # edges are measured here, never queued
        if topic is Topic.IMU:
            if len(item.gyro_rad_s):
                self._gyro_deg_s = np.rad2deg(item.gyro_rad_s.mean(axis=0))
            return False  # the health samples show it, never queued
        self._pair_times.append(now)
        self._last_trigger_index = item.trigger_index
        if now - self._last_accept_s < 1.0 / self.rate_hz:
            return False
        self._last_accept_s = now
        return True

    def _take(self, timeout_s: float) -> PairEvent | None:
        taken = self._subscription.take(timeout_s)
        return taken[1] if taken is not None else None

    def _work(self) -> None:
        next_status_s = 0.0
        while not self._closing.is_set():
            item = self._take(STATUS_INTERVAL_S)
            if not self._clients:
                continue
            logs: list[tuple[dict[str, int | float], str, Any]] = []
            try:
                if item is not None:
                    logs += self._pair_logs(item)
                if time.monotonic() >= next_status_s:
                    next_status_s = time.monotonic() + STATUS_INTERVAL_S
                    logs += self._status_logs()
            except Exception as error:  # a bug in a measurement must not stop the preview
                logs = [({}, PREVIEW_ERRORS, _text(f"preview worker: {error}"))]
            with self._log_lock:
                for client in list(self._clients.values()):
                    self._send(client, logs)
            self._expire_leases()

    def _send(self, client: _Client, logs: list[tuple[dict[str, int | float], str, Any]]) -> None:
        import rerun as rr

        recording = client.recording
        try:
            for times, path, archetype in logs:
                recording.reset_time()
                if TRIGGER_INDEX_TIMELINE in times:
                    recording.set_time(
                        TRIGGER_INDEX_TIMELINE, sequence=times[TRIGGER_INDEX_TIMELINE]
                    )
                if MCU_TIME_TIMELINE in times:
                    recording.set_time(MCU_TIME_TIMELINE, duration=times[MCU_TIME_TIMELINE])
                recording.log(path, archetype)
                if isinstance(archetype, rr.Scalars):
                    client.scalars += 1
                elif isinstance(archetype, (rr.EncodedImage, rr.Image)):
                    client.images += 1
        except Exception as error:  # e.g. the disk of a --save file is full
            client.error = f"logging failed: {error}"

    def _expire_leases(self) -> None:
        now = time.monotonic()
        for client in list(self._clients.values()):
            if now - client.last_seen_s > LEASE_S:
                client.error = client.error or "lease expired: the client went away"
                self.stop_client(client.preview_id)

    def _log_static(self, recording) -> None:
        """Legend names of the scalar series, once per client."""
        import rerun as rr

        names = {
            ALIGNMENT_RESIDUAL: "residual (flow)",
            BOARD_RESIDUAL: "board residual",
            PARALLAX: "parallax",
            BOARD_MARKERS: "markers matched",
            ANCHOR_ROW: "anchor row (timing)",
            ANCHOR_ROW_ESTIMATED: "anchor row (images)",
        }
        for path in (*STATUS_SCALARS, *EXPOSURE_SCALARS, *IMU_SCALARS):
            names.setdefault(path, path.rsplit("/", 1)[1])
        for path, name in names.items():
            recording.log(path, rr.SeriesLines(names=name), static=True)

    def _pair_logs(self, item: PairEvent) -> list[tuple[dict, str, Any]]:
        """Register (if needed), measure and encode one pair."""
        import rerun as rr

        pair = item.pair
        if item.registered is None:
            rs_out, gs_out = self.registration_maps().register(
                pair.rs_frame.image, pair.gs_frame.image
            )
        else:
            rs_out, gs_out = item.registered
        metrics = measure_pair(rs_out, gs_out, self.marker_dictionary)
        rs_luma, gs_luma = luma(rs_out), luma(gs_out)
        height, width = rs_luma.shape
        times = {
            TRIGGER_INDEX_TIMELINE: item.trigger_index,
            MCU_TIME_TIMELINE: pair.rs_trigger_time_us / 1e6,
        }

        def jpeg(image: np.ndarray):
            return rr.Image(np.ascontiguousarray(image)).compress(jpeg_quality=JPEG_QUALITY)

        def row_line(row: float, colour: tuple[int, int, int], label: str):
            return rr.LineStrips2D(
                [[[0, row], [width - 1, row]]], colors=[colour], labels=[label], radii=0.6
            )

        logs = [
            (times, RS_IMAGE, jpeg(rs_out)),
            (times, GS_RAW, jpeg(pair.gs_frame.image)),
            (times, GS_REGISTERED, jpeg(gs_out)),
            (times, OVERLAY_FALSE_COLOUR, jpeg(false_colour(rs_luma, gs_luma))),
            (times, OVERLAY_CHECKERBOARD, jpeg(checkerboard(rs_luma, gs_luma))),
            (times, OVERLAY_EDGES, jpeg(edge_overlay(rs_luma, gs_luma))),
            (times, RS_ANCHOR_ROW, row_line(item.anchor_row_output, (255, 40, 40), "anchor")),
            (times, ANCHOR_ROW, rr.Scalars(item.anchor_row_output)),
            (times, ALIGNMENT_RESIDUAL, rr.Scalars(metrics.residual_px)),
        ]
        self._latest[ALIGNMENT_RESIDUAL] = metrics.residual_px
        self._latest[ANCHOR_ROW] = item.anchor_row_output
        for frame, histogram, saturated, dark in (
            (pair.rs_frame, RS_HISTOGRAM, RS_SATURATED, RS_DARK),
            (pair.gs_frame, GS_HISTOGRAM, GS_SATURATED, GS_DARK),
        ):
            stats = exposure_stats(frame.image)
            logs.append((times, histogram, rr.BarChart(stats.histogram)))
            for path, share in ((saturated, stats.saturated_share), (dark, stats.dark_share)):
                logs.append((times, path, rr.Scalars(100.0 * share)))
                self._latest[path] = 100.0 * share
        rows = np.flatnonzero(np.isfinite(metrics.displacement_px))
        if len(rows):
            logs.append(
                (
                    times,
                    DISPLACEMENT_PER_ROW,
                    rr.BarChart(metrics.displacement_px[rows], abscissa=rows),
                )
            )
        estimated = metrics.estimated_anchor_row
        if estimated is not None:
            logs.append((times, ANCHOR_ROW_ESTIMATED, rr.Scalars(estimated)))
            logs.append(
                (times, RS_ESTIMATED_ANCHOR_ROW, row_line(estimated, (255, 220, 0), "estimated"))
            )
            self._latest[ANCHOR_ROW_ESTIMATED] = estimated
        else:
            logs.append((times, RS_ESTIMATED_ANCHOR_ROW, rr.Clear(recursive=False)))
        if metrics.board is not None:
            logs.append((times, BOARD_RESIDUAL, rr.Scalars(metrics.board.residual_px)))
            logs.append((times, BOARD_MARKERS, rr.Scalars(float(metrics.board.markers))))
            self._latest[BOARD_RESIDUAL] = metrics.board.residual_px
            self._latest[BOARD_MARKERS] = metrics.board.markers
            if metrics.parallax_px is not None:
                logs.append((times, PARALLAX, rr.Scalars(metrics.parallax_px)))
                self._latest[PARALLAX] = metrics.parallax_px
        return logs

    def _status_logs(self) -> list[tuple[dict, str, Any]]:
        """Rates, drops, clock and trigger jitter, sampled now."""
        import rerun as rr

        sync = self._ports.sync
        now = time.monotonic()
        estimate = sync.estimate()
        rates = self._camera_rates()
        edges = list(self._rs_edges)
        values = {
            RS_FPS: rates.get("rs", 0.0),
            GS_FPS: rates.get("gs", 0.0),
            PAIRS_PER_S: sum(1 for t in list(self._pair_times) if now - t < RATE_WINDOW_S)
            / RATE_WINDOW_S,
            TRIGGER_RATE: sum(1 for _, _, t in edges if now - t < RATE_WINDOW_S) / RATE_WINDOW_S,
            PAIR_DROPS: float(self._pair_drops()),
            PREVIEW_DROPS: float(self.queue_drops),
            CLOCK_OFFSET: estimate.offset_us,
            CLOCK_UNCERTAINTY: estimate.uncertainty_us,
        }
        jitter = trigger_jitter_us([(index, time_us) for index, time_us, _ in edges])
        if jitter is not None:
            values[TRIGGER_JITTER] = jitter
        gyro = self._gyro_deg_s
        if gyro is not None:
            values.update(zip(IMU_GYRO, map(float, gyro), strict=True))
        self._latest.update(values)
        times: dict[str, int | float] = {TRIGGER_INDEX_TIMELINE: self._last_trigger_index}
        device_us = sync.device_us_at(time.monotonic_ns())
        if device_us is not None:
            times[MCU_TIME_TIMELINE] = device_us / 1e6
        return [(times, path, rr.Scalars(value)) for path, value in values.items()]

    def _pair_drops(self) -> int:
        drops = self._session_drops()
        if drops is not None:
            return drops
        alignment = self._alignment
        return alignment.drops if alignment is not None else 0


def return_freed_memory() -> None:
    """Hand the heap a client freed back to the OS (glibc keeps it in its arenas otherwise)."""
    with contextlib.suppress(OSError, AttributeError):  # not glibc: nothing to do
        ctypes.CDLL("libc.so.6").malloc_trim(0)


def _text(message: str):
    import rerun as rr

    return rr.TextLog(message, level="ERROR")
