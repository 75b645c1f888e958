"""Live preview in rerun: the daemon's frames, pairs and health streamed to viewers or files.

Capture never waits for the preview. Camera readers, the MCU event thread and sessions only
*offer* data: the hub drops it at once when no client is attached, decimates pairs to
``rate_hz`` and puts the rest in a bounded queue that drops its oldest item when full
(docs/hardware.md: the gRPC sink applies back-pressure). One worker thread registers,
measures (:mod:`rig.preview.metrics`), JPEG-compresses and logs to the rerun recording
stream of each client (a file sink for ``rig preview --save``, a gRPC server a viewer
connects to otherwise), in the layout of :mod:`rig.preview.paths`.

``rig preview --align`` without a session starts an
:class:`~rig.engine.alignment.AlignmentRun`: the MCU is armed with one GS offset at the
middle anchor and pairs are produced without recording.
"""

from __future__ import annotations

import socket
import threading
import time
import uuid
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from calibration.geometry import output_crop
from firmware_protocol.messages import Channel, TriggerEdge
from rig.backends.base import Frame
from rig.engine.alignment import AlignmentRun
from rig.engine.pairing import Pair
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
    GS_FPS,
    GS_RAW,
    GS_REGISTERED,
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
    RS_ESTIMATED_ANCHOR_ROW,
    RS_FPS,
    RS_IMAGE,
    STATUS_SCALARS,
    TRIGGER_INDEX_TIMELINE,
    TRIGGER_JITTER,
    TRIGGER_RATE,
    blueprint,
)

if TYPE_CHECKING:
    from calibration.registration import RegistrationMaps
    from rig.daemon.daemon import RigDaemon

QUEUE_LENGTH = 4
DEFAULT_RATE_HZ = 5.0
STATUS_INTERVAL_S = 0.5
LEASE_S = 15.0  # a client that has not called preview_status for this long is stopped
JPEG_QUALITY = 80
RATE_WINDOW_S = 2.0
JITTER_EDGES = 60
GRPC_MEMORY_LIMIT = "512MiB"


# -- the hub ------------------------------------------------------------------------------------


@dataclass
class _PairItem:
    pair: Pair
    trigger_index: int
    anchor_row_output: float
    registered: tuple[np.ndarray, np.ndarray] | None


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


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


class PreviewHub:
    """Owns the preview clients, the drop-oldest queue and the worker that logs to rerun."""

    def __init__(self, daemon: RigDaemon) -> None:
        self._daemon = daemon
        self._clients: dict[str, _Client] = {}
        self._clients_lock = threading.Lock()
        self._log_lock = threading.Lock()  # held by the worker while it logs
        self._queue: deque[_PairItem] = deque(maxlen=QUEUE_LENGTH)
        self._queue_ready = threading.Condition()
        self._closing = threading.Event()
        self._worker: threading.Thread | None = None
        self._alignment: AlignmentRun | None = None
        self._maps: RegistrationMaps | None = None
        self.rate_hz = DEFAULT_RATE_HZ
        self.marker_dictionary = DEFAULT_MARKER_DICTIONARY
        self.queue_drops = 0
        self._last_accept_s = 0.0
        self._pair_times: deque[float] = deque(maxlen=1000)
        self._rs_edges: deque[tuple[int, float, float]] = deque(maxlen=JITTER_EDGES)
        self._last_trigger_index = 0
        self._latest: dict[str, float] = {}

    # -- offered by capture threads (cheap, never block) ----------------------------------------

    @property
    def active(self) -> bool:
        """True while at least one client is attached."""
        return bool(self._clients)

    def offer_frame(self, camera: str, frame: Frame) -> None:
        """A camera frame (reader thread); only an alignment run needs it, for pairing."""
        alignment = self._alignment
        if alignment is not None:
            alignment.add_frame(camera, frame)

    def offer_edge(self, edge: TriggerEdge) -> None:
        """An MCU trigger edge event (event thread): trigger rate and jitter, alignment pairing."""
        alignment = self._alignment
        if alignment is not None:
            alignment.add_edge(edge)
        if self.active and edge.channel == Channel.RS:
            tick_hz = self._daemon.sync.info.capabilities.tick_hz
            self._rs_edges.append(
                (edge.frame_index, edge.device_time_ticks * 1e6 / tick_hz, time.monotonic())
            )

    def offer_pair(
        self,
        pair: Pair,
        trigger_index: int,
        anchor_row_output: float,
        registered: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> None:
        """A matched pair (session or alignment thread): decimated, then queued drop-oldest.

        ``registered`` is (RS output, GS registered) when the caller has them already;
        otherwise the worker registers the raw frames.
        """
        if not self.active:
            return
        now = time.monotonic()
        self._pair_times.append(now)
        self._last_trigger_index = trigger_index
        if now - self._last_accept_s < 1.0 / self.rate_hz:
            return
        self._last_accept_s = now
        with self._queue_ready:
            if len(self._queue) == self._queue.maxlen:
                self.queue_drops += 1
            self._queue.append(_PairItem(pair, trigger_index, anchor_row_output, registered))
            self._queue_ready.notify()

    # -- control ----------------------------------------------------------------------------

    def handle(self, command: str, args: dict) -> dict:
        """Serve ``preview_start``, ``preview_status`` and ``preview_stop``."""
        if command == "preview_start":
            return self.start_client(
                save_path=args.get("save_path"),
                align=bool(args.get("align", False)),
                rate_hz=float(args.get("rate_hz") or DEFAULT_RATE_HZ),
                grpc_port=args.get("grpc_port"),
                marker_dictionary=args.get("marker_dictionary") or DEFAULT_MARKER_DICTIONARY,
            )
        if command == "preview_status":
            return self.client_status(args["preview_id"])
        if command == "preview_stop":
            return self.stop_client(args["preview_id"])
        raise ValueError(f"unknown command {command!r}")

    def start_client(
        self,
        save_path: str | None = None,
        align: bool = False,
        rate_hz: float = DEFAULT_RATE_HZ,
        grpc_port: int | None = None,
        marker_dictionary: str = DEFAULT_MARKER_DICTIONARY,
    ) -> dict:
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
            port = int(grpc_port) if grpc_port else _free_port()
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
        return {"preview_id": preview_id, "kind": kind, "target": target}

    def client_status(self, preview_id: str) -> dict:
        """What a client received so far and the latest metrics; renews its lease."""
        client = self._client(preview_id)
        client.last_seen_s = time.monotonic()
        alignment = self._alignment
        return {
            "preview_id": preview_id,
            "images": client.images,
            "scalars": client.scalars,
            "queue_drops": self.queue_drops,
            "error": client.error,
            "aligning": alignment is not None and alignment.armed,
            "session": self._daemon.session is not None,
            "latest": dict(self._latest),
        }

    def stop_client(self, preview_id: str) -> dict:
        """Detach a client, flush and close its sink; returns what it received."""
        client = self._client(preview_id)
        with self._log_lock, self._clients_lock:
            self._clients.pop(preview_id, None)
            self.rate_hz = max((c.rate_hz for c in self._clients.values()), default=DEFAULT_RATE_HZ)
        self._update_alignment()
        self._close_client(client)
        return {
            "preview_id": preview_id,
            "kind": client.kind,
            "target": client.target,
            "images": client.images,
            "scalars": client.scalars,
            "queue_drops": self.queue_drops,
            "error": client.error,
        }

    def pause_alignment(self) -> None:
        """A session is taking the MCU over: wait until the alignment run has stopped arming."""
        alignment = self._alignment
        if alignment is not None:
            alignment.wait_idle()

    def close(self) -> None:
        """Stop the alignment run, the worker, and every client's sink."""
        self._closing.set()
        with self._queue_ready:
            self._queue_ready.notify_all()
        alignment, self._alignment = self._alignment, None
        if alignment is not None:
            alignment.stop()
        if self._worker is not None:
            self._worker.join(timeout=5.0)
        with self._clients_lock:
            clients, self._clients = list(self._clients.values()), {}
        for client in clients:
            self._close_client(client)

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

    def _ensure_worker(self) -> None:
        if self._worker is None or not self._worker.is_alive():
            self._worker = threading.Thread(target=self._work, name="preview", daemon=True)
            self._worker.start()

    def _update_alignment(self) -> None:
        """Run an alignment run while an aligning client is attached."""
        wanted = any(client.align for client in list(self._clients.values()))
        if wanted and self._alignment is None:
            self._alignment = AlignmentRun(self._daemon, self)
        elif not wanted and self._alignment is not None:
            alignment, self._alignment = self._alignment, None
            alignment.stop()

    def registration_maps(self) -> RegistrationMaps:
        """The session's registration (the config's crop and output size), built once."""
        if self._maps is None:
            from calibration.registration import build_maps

            config = self._daemon.config
            crop = output_crop(
                self._daemon.calibration, config.capture.output_size, config.capture.crop
            )
            self._maps = build_maps(self._daemon.calibration, crop)
        return self._maps

    def _take(self, timeout_s: float) -> _PairItem | None:
        with self._queue_ready:
            if not self._queue and not self._closing.is_set():
                self._queue_ready.wait(timeout_s)
            return self._queue.popleft() if self._queue else None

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
        for path in STATUS_SCALARS:
            names.setdefault(path, path.rsplit("/", 1)[1])
        for path, name in names.items():
            recording.log(path, rr.SeriesLines(names=name), static=True)

    def _pair_logs(self, item: _PairItem) -> list[tuple[dict, str, Any]]:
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

        daemon = self._daemon
        now = time.monotonic()
        estimate = daemon.sync.estimate()
        rates = {reader.name: reader.fps() for reader in daemon.readers}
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
        self._latest.update(values)
        times: dict[str, int | float] = {TRIGGER_INDEX_TIMELINE: self._last_trigger_index}
        device_us = daemon.sync.device_us_at(time.monotonic_ns())
        if device_us is not None:
            times[MCU_TIME_TIMELINE] = device_us / 1e6
        return [(times, path, rr.Scalars(value)) for path, value in values.items()]

    def _pair_drops(self) -> int:
        session = self._daemon.session
        if session is not None:
            return session.drops
        alignment = self._alignment
        return alignment.drops if alignment is not None else 0


def _text(message: str):
    import rerun as rr

    return rr.TextLog(message, level="ERROR")
