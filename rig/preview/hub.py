"""Live preview in rerun: the daemon's frames, pairs and health streamed to viewers or files.

Capture never waits for the preview. Camera readers, the MCU event thread and sessions only
*offer* data: the hub drops it at once when no client is attached, decimates pairs to
``rate_hz`` and puts the rest in a bounded queue that drops its oldest item when full
(docs/hardware.md: the gRPC sink applies back-pressure). One worker thread registers,
measures, JPEG-compresses and logs to the rerun recording stream of each client (a file
sink for ``rig preview --save``, a gRPC server a viewer connects to otherwise).

Per pair the worker measures (all in output pixels, the dataset image):

- the per-row displacement between RS and the registered GS: texture-masked dense flow,
  median per row, projected on the direction it varies along. Under motion it crosses zero
  at the anchor row (docs/timing-model.md, "Checking an anchor from the pixels"); the row of
  least displacement estimates it;
- the alignment residual: median flow magnitude over textured pixels. With the rig still
  it is what the calibration fails to register (stale homography, parallax);
- with ArUco markers in view (a ChArUco board), the marker-corner residual and the parallax:
  what the board moves beyond an affine model of the background's flow. A homography error
  moves every depth alike, a baseline ``b`` moves them by ``f*b/Z`` (docs/timing-model.md,
  "Registration through the mirror").

The entity paths below are stable (docs/preview.md). Pair data is logged on the timelines
``trigger_index`` (the session's RS trigger index) and ``mcu_time`` (RS trigger time on the
MCU clock); health samples on the latest trigger index and the MCU time of the sample.

``rig preview --align`` without a session starts an :class:`AlignmentRun`: the MCU is armed
with one GS offset at the middle anchor and pairs are produced without recording.
"""

from __future__ import annotations

import socket
import threading
import time
import uuid
from collections import deque
from dataclasses import dataclass, field
from itertools import pairwise
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from calibration.geometry import output_crop, output_geometry
from calibration.timing_model import anchor_from_trigger_times
from capture_sessions.timing import SessionTiming, plan_timing
from firmware_protocol.messages import Channel, TriggerEdge
from rig.backends.base import Frame
from rig.engine.pairing import Drop, Pair, Pairer

if TYPE_CHECKING:
    from calibration.registration import RegistrationMaps
    from rig.daemon.daemon import RigDaemon

# -- entity paths (stable: documented in docs/preview.md) -------------------------------------
RS_IMAGE = "rs/image"
RS_ANCHOR_ROW = "rs/image/anchor_row"
RS_ESTIMATED_ANCHOR_ROW = "rs/image/estimated_anchor_row"
GS_RAW = "gs/raw"
GS_REGISTERED = "gs/registered"
OVERLAY_FALSE_COLOUR = "overlay/false_colour"
OVERLAY_CHECKERBOARD = "overlay/checkerboard"
OVERLAY_EDGES = "overlay/edges"
DISPLACEMENT_PER_ROW = "displacement/per_row_px"
ANCHOR_ROW = "metrics/anchor/row"
ANCHOR_ROW_ESTIMATED = "metrics/anchor/estimated_row"
ALIGNMENT_RESIDUAL = "metrics/alignment/residual_px"
BOARD_RESIDUAL = "metrics/alignment/board_residual_px"
PARALLAX = "metrics/alignment/parallax_px"
BOARD_MARKERS = "metrics/board/markers"
RS_FPS = "metrics/rate/rs_fps"
GS_FPS = "metrics/rate/gs_fps"
PAIRS_PER_S = "metrics/rate/pairs_per_s"
TRIGGER_RATE = "metrics/rate/trigger_hz"
PAIR_DROPS = "metrics/drops/pairs"
PREVIEW_DROPS = "metrics/drops/preview"
CLOCK_OFFSET = "metrics/clock/offset_us"
CLOCK_UNCERTAINTY = "metrics/clock/uncertainty_us"
TRIGGER_JITTER = "metrics/trigger/jitter_us"
PREVIEW_ERRORS = "preview/errors"

IMAGE_ENTITIES = (
    RS_IMAGE,
    GS_RAW,
    GS_REGISTERED,
    OVERLAY_FALSE_COLOUR,
    OVERLAY_CHECKERBOARD,
    OVERLAY_EDGES,
)
PAIR_SCALARS = (ALIGNMENT_RESIDUAL, ANCHOR_ROW)
BOARD_SCALARS = (BOARD_RESIDUAL, PARALLAX, BOARD_MARKERS)
STATUS_SCALARS = (
    RS_FPS,
    GS_FPS,
    PAIRS_PER_S,
    TRIGGER_RATE,
    PAIR_DROPS,
    PREVIEW_DROPS,
    CLOCK_OFFSET,
    CLOCK_UNCERTAINTY,
    TRIGGER_JITTER,
)
TRIGGER_INDEX_TIMELINE = "trigger_index"
MCU_TIME_TIMELINE = "mcu_time"

APPLICATION_ID = "rsgs-rig-preview"
QUEUE_LENGTH = 4
DEFAULT_RATE_HZ = 5.0
STATUS_INTERVAL_S = 0.5
LEASE_S = 15.0  # a client that has not called preview_status for this long is stopped
JPEG_QUALITY = 80
CHECKER_TILE_PX = 25
RATE_WINDOW_S = 2.0
JITTER_EDGES = 60
MIN_MOTION_PX = 1.0  # displacement spread over the image needed to estimate the anchor row
MIN_ROW_SAMPLES = 8
PARALLAX_SAMPLES = 4000  # background pixels the affine background model is fitted to
ANCHOR_SMOOTHING_ROWS = 15
DEFAULT_MARKER_DICTIONARY = "DICT_5X5_100"
ALIGNMENT_ANCHOR = 0.5
GRPC_MEMORY_LIMIT = "512MiB"


# -- measurements -------------------------------------------------------------------------------


def luma(image: np.ndarray) -> np.ndarray:
    """uint8 (H, W) luma of a mono or RGB image."""
    if image.ndim == 2:
        return image
    return cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)


def dense_flow_px(rs_luma: np.ndarray, gs_luma: np.ndarray) -> np.ndarray:
    """(H, W, 2) displacement in pixels from each RS pixel to the same content in GS."""
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_FAST)
    return dis.calc(rs_luma, gs_luma, None)


def texture_mask(rs_luma: np.ndarray, gs_luma: np.ndarray) -> np.ndarray:
    """Pixels where flow is measurable: textured in RS and inside the registered GS image."""
    gx = cv2.Sobel(rs_luma, cv2.CV_32F, 1, 0)
    gy = cv2.Sobel(rs_luma, cv2.CV_32F, 0, 1)
    gradient = cv2.magnitude(gx, gy)
    inside = cv2.erode((gs_luma > 0).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    if not inside.any():
        return inside
    return inside & (gradient > np.median(gradient[inside]))


def row_medians(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Median of ``values`` (H, W) over ``mask`` per row; NaN for rows with too few samples."""
    masked = np.where(mask, values, np.inf)
    ordered = np.sort(masked, axis=1)
    counts = mask.sum(axis=1)
    rows = np.arange(values.shape[0])
    low = ordered[rows, np.maximum(counts - 1, 0) // 2]
    high = ordered[rows, np.minimum(counts // 2, values.shape[1] - 1)]
    return np.where(counts >= MIN_ROW_SAMPLES, 0.5 * (low + high), np.nan)


def row_displacement_px(flow: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(H, 2) texture-masked median displacement (x, y) per row; NaN rows without texture."""
    return np.stack([row_medians(flow[..., 0], mask), row_medians(flow[..., 1], mask)], axis=1)


def signed_row_displacement_px(rows_xy_px: np.ndarray) -> np.ndarray:
    """Per-row displacement (H,) in px along the direction it varies, increasing downwards.

    The per-row (x, y) medians are projected on their principal direction of variation
    across rows (the motion; a constant misregistration offsets the curve), with the sign
    chosen so the curve rises from top to bottom: under roughly constant motion it crosses
    zero at the anchor row (docs/timing-model.md, Checking an anchor from the pixels).
    """
    valid = np.isfinite(rows_xy_px).all(axis=1)
    if valid.sum() < 2:
        return np.full(len(rows_xy_px), np.nan)
    centred = rows_xy_px[valid] - rows_xy_px[valid].mean(axis=0)
    direction = np.linalg.svd(centred, full_matrices=False)[2][0]
    projected = rows_xy_px @ direction
    if np.polyfit(np.flatnonzero(valid), projected[valid], 1)[0] < 0:
        projected = -projected
    return projected


def estimate_anchor_row(rows_xy_px: np.ndarray) -> float | None:
    """Output row of least displacement: the anchor row estimated from the pixels alone.

    The per-row displacement vectors are interpolated over rows without texture and
    smoothed over ``ANCHOR_SMOOTHING_ROWS``; the minimum of their length is refined by a
    parabola. None when too few rows have texture or the displacement hardly changes over
    the image (no motion to measure: the rig is still).
    """
    height = len(rows_xy_px)
    valid = np.isfinite(rows_xy_px).all(axis=1)
    if valid.sum() < height // 4:
        return None
    rows = np.arange(height)
    kernel = np.ones(ANCHOR_SMOOTHING_ROWS) / ANCHOR_SMOOTHING_ROWS
    half = ANCHOR_SMOOTHING_ROWS // 2
    smooth = [
        np.convolve(
            np.pad(np.interp(rows, rows[valid], rows_xy_px[valid, axis]), half, mode="edge"),
            kernel,
            mode="valid",
        )
        for axis in (0, 1)
    ]
    length = np.hypot(*smooth)
    if length.max() - length.min() < MIN_MOTION_PX:
        return None
    best = int(np.argmin(length))
    if 0 < best < height - 1:
        before, here, after = length[best - 1 : best + 2]
        curvature = before - 2 * here + after
        if curvature > 0:
            return best + 0.5 * (before - after) / curvature
    return float(best)


@dataclass(frozen=True)
class BoardMeasurement:
    """ArUco markers found in both RS and registered GS, and what they say about alignment."""

    markers: int
    residual_px: float  # RMS distance between matching marker corners
    rs_corners_px: np.ndarray  # (N, 2) marker corners in RS
    displacement_px: np.ndarray  # (N, 2) GS-minus-RS displacement of each corner
    hull_mask: np.ndarray  # (H, W) bool: the markers' convex hull, dilated


def _subpixel_parameters() -> cv2.aruco.DetectorParameters:
    parameters = cv2.aruco.DetectorParameters()
    parameters.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    return parameters


def measure_board(
    rs_luma: np.ndarray, gs_luma: np.ndarray, dictionary: str
) -> BoardMeasurement | None:
    """Match ArUco markers between RS and registered GS by id; None if none is in both.

    The registered GS is no longer mirrored, so markers decode in it directly
    (docs/hardware.md: they would not in the raw GS image).
    """
    detector = cv2.aruco.ArucoDetector(
        cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary)),
        _subpixel_parameters(),
    )
    found = []
    for image in (rs_luma, gs_luma):
        corners, ids, _ = detector.detectMarkers(image)
        ids = [] if ids is None else np.asarray(ids).reshape(-1).tolist()
        found.append(
            {
                i: np.asarray(c, dtype=np.float64).reshape(-1, 2)
                for i, c in zip(ids, corners, strict=True)
            }
        )
    common = sorted(set(found[0]) & set(found[1]))
    if not common:
        return None
    rs_corners = np.concatenate([found[0][i] for i in common])
    gs_corners = np.concatenate([found[1][i] for i in common])
    difference = gs_corners - rs_corners
    hull = np.zeros(rs_luma.shape, np.uint8)
    cv2.fillConvexPoly(hull, cv2.convexHull(rs_corners.astype(np.int32)), 1)
    hull = cv2.dilate(hull, np.ones((15, 15), np.uint8)) > 0
    return BoardMeasurement(
        markers=len(common),
        residual_px=float(np.sqrt((difference**2).sum(axis=1).mean())),
        rs_corners_px=rs_corners,
        displacement_px=difference,
        hull_mask=hull,
    )


def parallax_px(flow: np.ndarray, background: np.ndarray, board: BoardMeasurement) -> float | None:
    """RMS of the board corners' displacement minus the background's, at the same pixels.

    An affine model of the background flow (fitted over ``background`` pixels) stands for
    the misregistration every depth shares (e.g. a rotation since calibration); what the
    board moves beyond it is parallax. None without enough background.
    """
    ys, xs = np.nonzero(background)
    if len(xs) < 3 * MIN_ROW_SAMPLES:
        return None
    step = max(1, len(xs) // PARALLAX_SAMPLES)
    design = np.column_stack([xs[::step], ys[::step], np.ones(len(xs[::step]))])
    model = np.linalg.lstsq(design, flow[ys[::step], xs[::step]], rcond=None)[0]
    corners = np.column_stack([board.rs_corners_px, np.ones(len(board.rs_corners_px))])
    excess = board.displacement_px - corners @ model
    return float(np.sqrt((excess**2).sum(axis=1).mean()))


@dataclass(frozen=True)
class PairMetrics:
    """What the worker measures on one registered pair (output pixels)."""

    displacement_px: np.ndarray  # (H,) signed per-row displacement, NaN without texture
    estimated_anchor_row: float | None
    residual_px: float  # median flow magnitude over textured pixels (NaN if none)
    board: BoardMeasurement | None
    parallax_px: float | None  # |board displacement - background displacement|


def measure_pair(
    rs_out: np.ndarray, gs_out: np.ndarray, marker_dictionary: str = DEFAULT_MARKER_DICTIONARY
) -> PairMetrics:
    """Per-row displacement, anchor estimate, residual and (with markers) parallax."""
    rs_luma, gs_luma = luma(rs_out), luma(gs_out)
    flow = dense_flow_px(rs_luma, gs_luma)
    mask = texture_mask(rs_luma, gs_luma)
    rows_xy = row_displacement_px(flow, mask)
    magnitude = np.hypot(flow[..., 0], flow[..., 1])
    residual = float(np.median(magnitude[mask])) if mask.any() else float("nan")
    board = measure_board(rs_luma, gs_luma, marker_dictionary)
    parallax = None
    if board is not None:
        parallax = parallax_px(flow, mask & ~board.hull_mask, board)
    return PairMetrics(
        signed_row_displacement_px(rows_xy), estimate_anchor_row(rows_xy), residual, board, parallax
    )


# -- preview images -----------------------------------------------------------------------------


def false_colour(rs_luma: np.ndarray, gs_luma: np.ndarray) -> np.ndarray:
    """RGB with RS in magenta and GS in green: grey where aligned, colour fringes where not."""
    return np.dstack([rs_luma, gs_luma, rs_luma])


def checkerboard(rs_luma: np.ndarray, gs_luma: np.ndarray, tile_px: int = CHECKER_TILE_PX):
    """Alternating tiles of RS and GS: edges break at tile borders where misaligned."""
    rows, cols = np.indices(rs_luma.shape) // tile_px
    return np.where((rows + cols) % 2 == 0, rs_luma, gs_luma)


def edge_overlay(rs_luma: np.ndarray, gs_luma: np.ndarray) -> np.ndarray:
    """RS edges in red and GS edges in cyan over a dimmed RS image (white where both agree)."""
    rs_edges = cv2.Canny(rs_luma, 60, 150) > 0
    gs_edges = cv2.Canny(gs_luma, 60, 150) > 0
    out = np.repeat((rs_luma // 3)[..., None], 3, axis=2)
    out[rs_edges] = (255, 40, 40)
    out[gs_edges] = (40, 220, 255)
    out[rs_edges & gs_edges] = (255, 255, 255)
    return out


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


def blueprint():
    """The default layout, made for aligning: images, overlays, displacement, time series."""
    import rerun.blueprint as rrb

    def series(origin: str, name: str) -> rrb.TimeSeriesView:
        return rrb.TimeSeriesView(origin=origin, name=name)

    images = rrb.Horizontal(
        rrb.Spatial2DView(origin="rs", name="RS + anchor row"),
        rrb.Spatial2DView(origin=GS_RAW, name="GS as captured (mirrored)"),
        rrb.Spatial2DView(origin=GS_REGISTERED, name="GS registered onto RS"),
    )
    alignment = rrb.Horizontal(
        rrb.Tabs(
            rrb.Spatial2DView(origin=OVERLAY_FALSE_COLOUR, name="RS magenta / GS green"),
            rrb.Spatial2DView(origin=OVERLAY_CHECKERBOARD, name="checkerboard"),
            rrb.Spatial2DView(origin=OVERLAY_EDGES, name="edges RS red / GS cyan"),
        ),
        rrb.BarChartView(origin=DISPLACEMENT_PER_ROW, name="per-row displacement (px)"),
    )
    plots = rrb.Vertical(
        series("metrics/alignment", "alignment residual / parallax (px)"),
        series("metrics/board", "board markers matched"),
        series("metrics/anchor", "anchor row (output rows)"),
        series("metrics/rate", "rates"),
        series("metrics/drops", "drops"),
        series("metrics/clock", "clock offset / uncertainty (us)"),
        series("metrics/trigger", "trigger jitter (us)"),
    )
    return rrb.Blueprint(
        rrb.Horizontal(rrb.Vertical(images, alignment), plots, column_shares=[3, 2]),
        rrb.TimePanel(timeline=TRIGGER_INDEX_TIMELINE),
        collapse_panels=True,
    )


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


def trigger_jitter_us(rs_edges: list[tuple[int, float]]) -> float | None:
    """Standard deviation of the RS trigger period (us) over (frame index, edge time) pairs.

    Consecutive edges of one schedule run only: a frame index that does not increase starts
    a new run. None with fewer than three periods.
    """
    periods = [(t1 - t0) / (f1 - f0) for (f0, t0), (f1, t1) in pairwise(rs_edges) if f1 > f0]
    return float(np.std(periods)) if len(periods) >= 3 else None


def _text(message: str):
    import rerun as rr

    return rr.TextLog(message, level="ERROR")


class AlignmentRun:
    """Triggers the rig without recording so an aligning preview has pairs to show.

    The MCU is armed with one GS offset at the middle anchor (per frame), planned like a
    session's. It yields to a session (stops its schedule and waits until the session has
    ended) and to device faults, and stops when the last aligning client goes.
    """

    def __init__(self, daemon: RigDaemon, hub: PreviewHub) -> None:
        self._daemon = daemon
        self._hub = hub
        config = daemon.config
        calibration = daemon.calibration
        crop = output_crop(calibration, config.capture.output_size, config.capture.crop)
        self._geometry = output_geometry(calibration, crop, daemon.rs_sensor.readout_direction)
        self._timing = SessionTiming(
            anchor_fractions=(ALIGNMENT_ANCHOR,),
            fps=config.capture.fps,
            rs_exposure_us=config.cameras.rs.exposure_us,
            gs_exposure_us=config.cameras.gs.exposure_us,
            gs_min_trigger_interval_us=config.cameras.gs.min_trigger_interval_us,
            mode="per_frame",
        )
        self._plan = plan_timing(
            self._timing,
            calibration.timing,
            self._geometry,
            daemon.sync.info.capabilities,
            calibration.calibration_id,
        )
        self.drops = 0
        self._trigger_base = 0
        self._pairer: Pairer | None = None
        self._lock = threading.Lock()
        self._idle = threading.Event()
        self._idle.set()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="preview-align", daemon=True)
        self._thread.start()

    @property
    def armed(self) -> bool:
        """True while the MCU runs the alignment schedule."""
        return not self._idle.is_set()

    def add_frame(self, camera: str, frame: Frame) -> None:
        """Feed the running schedule's pairer (reader threads)."""
        pairer = self._pairer
        if pairer is not None:
            pairer.add_frame(camera, frame)

    def add_edge(self, edge: TriggerEdge) -> None:
        """Feed an achieved edge time to the running schedule's pairer (event thread)."""
        pairer = self._pairer
        if pairer is not None:
            pairer.add_edge(edge.channel, edge.frame_index, edge.slot, edge.device_time_ticks)

    def wait_idle(self, timeout_s: float = 5.0) -> None:
        """Block until the alignment schedule is stopped (the caller already set a session)."""
        self._idle.wait(timeout_s)

    def stop(self) -> None:
        """End the run: stop the schedule and the thread."""
        self._stop.set()
        self._thread.join(timeout=5.0)

    def _may_arm(self) -> bool:
        daemon = self._daemon
        with self._lock:
            if daemon.session is not None or daemon.mcu_busy or self._stop.is_set():
                return False
            if daemon.fault and not daemon.recover_fault():
                return False
            self._idle.clear()
            return True

    def _run(self) -> None:
        sync = self._daemon.sync
        while not self._stop.is_set():
            if not sync.wait_converged(1.0).converged or not self._may_arm():
                self._stop.wait(0.2)
                continue
            try:
                self._segment()
            except Exception as error:  # the MCU failed: report it like a device fault
                self._daemon.report_fault(f"alignment run: {error}")
            finally:
                self._idle.set()

    def _segment(self) -> None:
        daemon = self._daemon
        sync = daemon.sync
        schedule = self._plan.schedule
        start_ticks = sync.run_schedule(schedule)
        cal = daemon.calibration.timing
        pairer = Pairer(
            schedule,
            start_ticks,
            sync.info.capabilities.tick_hz,
            cal.rs_latency_us,
            cal.gs_latency_us,
            sync.device_us_at,
            deadline_us=daemon.config.capture.pair_timeout_ms * 1000,
        )
        self._pairer = pairer
        try:
            while not (
                self._stop.is_set() or daemon.session is not None or daemon.mcu_busy or daemon.fault
            ):
                now_us = sync.device_us_at(time.monotonic_ns())
                if now_us is not None:
                    self._consume(pairer.poll(now_us))
                time.sleep(0.02)
        finally:
            self._pairer = None
            sync.stop()
            self._trigger_base += pairer.triggers_finalised

    def _consume(self, results: list[Pair | Drop]) -> None:
        cal = self._daemon.calibration.timing
        for result in results:
            if isinstance(result, Drop):
                self.drops += 1
                continue
            _, row_out = anchor_from_trigger_times(
                result.rs_trigger_time_us,
                result.gs_trigger_time_us,
                cal,
                result.rs_frame.exposure_us,
                result.gs_frame.exposure_us,
                self._geometry,
            )
            self._hub.offer_pair(result, self._trigger_base + result.frame_index, row_out)
