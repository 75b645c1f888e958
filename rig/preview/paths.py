"""The preview's rerun layout: stable entity paths, timelines and the default blueprint
(and the free port a gRPC server of it takes).

The entity paths are part of the preview's interface (docs/preview.md): analysis scripts and
saved recordings rely on them. Pair data is logged on the timelines ``trigger_index`` (the
session's RS trigger index) and ``mcu_time`` (RS trigger time on the MCU clock); health
samples on the latest trigger index and the MCU time of the sample.
"""

from __future__ import annotations

import socket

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
RS_HISTOGRAM = "exposure/rs/histogram"
GS_HISTOGRAM = "exposure/gs/histogram"
RS_SATURATED = "metrics/exposure/rs_saturated_pct"
RS_DARK = "metrics/exposure/rs_dark_pct"
GS_SATURATED = "metrics/exposure/gs_saturated_pct"
GS_DARK = "metrics/exposure/gs_dark_pct"
IMU_GYRO = tuple(f"metrics/imu/gyro_{axis}_deg_s" for axis in "xyz")  # IMU axes

IMAGE_ENTITIES = (
    RS_IMAGE,
    GS_RAW,
    GS_REGISTERED,
    OVERLAY_FALSE_COLOUR,
    OVERLAY_CHECKERBOARD,
    OVERLAY_EDGES,
)
PAIR_SCALARS = (ALIGNMENT_RESIDUAL, ANCHOR_ROW)
EXPOSURE_SCALARS = (RS_SATURATED, RS_DARK, GS_SATURATED, GS_DARK)
IMU_SCALARS = IMU_GYRO  # sampled with the health, while the board's IMU reports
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
        rrb.Tabs(
            rrb.BarChartView(origin=DISPLACEMENT_PER_ROW, name="per-row displacement (px)"),
            rrb.BarChartView(origin=RS_HISTOGRAM, name="RS histogram"),
            rrb.BarChartView(origin=GS_HISTOGRAM, name="GS histogram"),
        ),
    )
    plots = rrb.Vertical(
        series("metrics/alignment", "alignment residual / parallax (px)"),
        series("metrics/board", "board markers matched"),
        series("metrics/anchor", "anchor row (output rows)"),
        series("metrics/exposure", "clipped pixels (%): saturated / dark"),
        series("metrics/imu", "gyroscope (deg/s, IMU axes)"),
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


def free_port() -> int:
    """A TCP port free on the loopback interface now (for a viewer's server)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]
