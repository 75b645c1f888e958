"""RS/GS pairs synthesised from a high-frame-rate GS video by row-wise stitching.

The GS video's frame ``i`` shows the scene at ``i / fps_hz`` (seconds from the first
frame). An RS frame ``k`` starts its readout at ``t_k = k / rs_fps_hz`` and reads
``height`` rows in ``readout_s = readout_ratio / rs_fps_hz`` (the readout ratio gamma is
the readout time over the RS frame interval, as in the export's index); row ``r`` shows
the scene at ``t_k + r * readout_s / (H - 1)``: it is that row of the video interpolated
linearly between the two nearest frames. The GS image of anchor ``a`` is the video
interpolated in the same way at ``t_k + a * readout_s``: the instant at which row
``a * (H - 1)`` of the RS frame was read, so the pair's anchor row is ``a * (H - 1)``.

Each (RS frame, anchor) is one pair record (``capture_sessions.format.PairRecord``,
written to ``pairs.jsonl`` like ``rig sim render``), with:

- times on the video's clock in microseconds: ``rs_trigger_time_us`` = ``t_k``,
  ``gs_trigger_time_us`` = ``t_k + a * readout``, ``gs_delay_us_commanded`` and
  ``_achieved`` = their difference, ``line_time_us`` = ``readout / (H - 1)``;
- ``rs_exposure_us`` and ``gs_exposure_us`` 0: rows and GS images are instants of the
  video (its own exposure is not known here);
- ``anchor_row_sensor`` = ``anchor_row_output`` (top-down readout, no crop);
  ``rs_frame_seq`` = ``k``, ``gs_frame_seq`` the video frame nearest the GS instant,
  ``rs_trigger_index`` = ``k``, ``anchor_slot`` the anchor's index in the list;
- ``host_time_ns`` 0 (no host clock), ``calibration_id`` ``"none"`` (both images come
  from one camera: nothing to register), no raw frames.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from capture_sessions.format import PairRecord

FRAME_SUFFIXES = (".png", ".tif", ".tiff")
PAIRS_FILE = "pairs.jsonl"
NO_CALIBRATION = "none"


@dataclass(frozen=True)
class StitchTiming:
    """The clocks of a stitch: the video's rate, the RS frame rate and the readout ratio."""

    fps_hz: float  # GS video frames per second
    rs_fps_hz: float  # RS frames per second
    readout_ratio: float  # gamma: RS readout time / RS frame interval, (0, 1]

    def __post_init__(self) -> None:
        """Refuse rates that are not positive and a ratio outside (0, 1]."""
        if self.fps_hz <= 0 or self.rs_fps_hz <= 0:
            raise ValueError("frame rates must be positive")
        if not 0 < self.readout_ratio <= 1:
            raise ValueError(f"readout ratio {self.readout_ratio} is outside (0, 1]")

    @property
    def readout_s(self) -> float:
        """RS readout time, first row to last."""
        return self.readout_ratio / self.rs_fps_hz


class FrameVideo:
    """A folder of video frames (sorted by name), read on demand with a small cache."""

    def __init__(self, frames_dir: Path, cache_frames: int = 8) -> None:
        """The frames of ``frames_dir`` (PNG or TIFF); ``ValueError`` without any."""
        self.paths = sorted(p for p in frames_dir.iterdir() if p.suffix.lower() in FRAME_SUFFIXES)
        if len(self.paths) < 2:
            raise ValueError(f"{frames_dir} holds {len(self.paths)} frames; 2 at least needed")
        self._cache: dict[int, np.ndarray] = {}
        self._cache_frames = cache_frames
        self.shape: tuple[int, ...] | None = None
        first = self.frame(0)
        self.shape, self.dtype = first.shape, first.dtype

    def __len__(self) -> int:
        """Number of frames."""
        return len(self.paths)

    def frame(self, index: int) -> np.ndarray:
        """Frame ``index`` as stored (mono, or BGR channel order as OpenCV reads it)."""
        if index not in self._cache:
            image = cv2.imread(str(self.paths[index]), cv2.IMREAD_UNCHANGED)
            if image is None:
                raise OSError(f"cannot read {self.paths[index]}")
            if self.shape is not None and image.shape != self.shape:
                raise ValueError(f"{self.paths[index]} is {image.shape}, not {self.shape}")
            if len(self._cache) >= self._cache_frames:
                self._cache.pop(min(self._cache))
            self._cache[index] = image
        return self._cache[index]


def _blend_indices(t_s: np.ndarray, fps_hz: float, frames: int) -> tuple[np.ndarray, np.ndarray]:
    """The earlier frame (int) and the later one's weight (0..1) at each time ``t_s``."""
    position = np.asarray(t_s, float) * fps_hz
    if position.min() < -1e-9 or position.max() > frames - 1 + 1e-9:
        raise ValueError("the RS frame's readout runs past the video")
    position = np.clip(position, 0.0, frames - 1)
    earlier = np.minimum(np.floor(position + 1e-9).astype(int), frames - 2)
    return earlier, position - earlier


def _as_dtype(values: np.ndarray, dtype: np.dtype) -> np.ndarray:
    """Round float values back to the video's integer type."""
    info = np.iinfo(dtype)
    return np.clip(np.rint(values), info.min, info.max).astype(dtype)


def stitch_rs(video: FrameVideo, start_s: float, timing: StitchTiming) -> np.ndarray:
    """The RS frame whose readout starts at ``start_s``: row r at start + r readout/(H-1)."""
    height = video.shape[0]
    row_times = start_s + np.arange(height) * timing.readout_s / max(1, height - 1)
    earlier, weight = _blend_indices(row_times, timing.fps_hz, len(video))
    out = np.empty(video.shape, np.float32)
    for index in np.unique(earlier):
        rows = np.flatnonzero(earlier == index)
        w = weight[rows].reshape(-1, *([1] * (len(video.shape) - 1)))
        a = video.frame(int(index))[rows].astype(np.float32)
        b = video.frame(int(index) + 1)[rows].astype(np.float32)
        out[rows] = a + (b - a) * w
    return _as_dtype(out, video.dtype)


def gs_at(video: FrameVideo, t_s: float, timing: StitchTiming) -> np.ndarray:
    """The video interpolated at ``t_s``."""
    earlier, weight = _blend_indices(np.array([t_s]), timing.fps_hz, len(video))
    a = video.frame(int(earlier[0])).astype(np.float32)
    b = video.frame(int(earlier[0]) + 1).astype(np.float32)
    return _as_dtype(a + (b - a) * float(weight[0]), video.dtype)


def rs_frame_count(video: FrameVideo, timing: StitchTiming) -> int:
    """How many RS frames fit: each readout inside the video's time span."""
    span_s = (len(video) - 1) / timing.fps_hz
    return max(0, math.floor((span_s - timing.readout_s) * timing.rs_fps_hz + 1e-9) + 1)


def stitch_video(
    frames_dir: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    timing: StitchTiming,
    anchors: Sequence[float],
    scene: str | None = None,
    progress: Callable[[int], None] = lambda _: None,
) -> Path:
    """Write every RS frame that fits, its GS image per anchor and ``pairs.jsonl``.

    Files: ``pairs/NNNNNN_rs.png`` and ``pairs/NNNNNN_gs_<anchor index>.png`` (PNG, as the
    video stores them). Returns the ``pairs.jsonl`` path.
    """
    for a in anchors:
        if not 0.0 <= a <= 1.0:
            raise ValueError(f"anchor fraction {a} is outside [0, 1]")
    frames_path, out = Path(frames_dir), Path(out_dir)
    video = FrameVideo(frames_path)
    height, width = video.shape[:2]
    count = rs_frame_count(video, timing)
    if count == 0:
        raise ValueError("the video is shorter than one RS readout")
    (out / "pairs").mkdir(parents=True, exist_ok=True)
    readout_us = timing.readout_s * 1e6
    line_time_us = readout_us / max(1, height - 1)
    session_id = f"synth-{out.name}"
    pair_index = 0
    jsonl = out / PAIRS_FILE
    with jsonl.open("w") as records:
        for k in range(count):
            start_s = k / timing.rs_fps_hz
            rs_name = f"pairs/{k:06d}_rs.png"
            _write(out / rs_name, stitch_rs(video, start_s, timing))
            for slot, fraction in enumerate(anchors):
                gs_s = start_s + fraction * timing.readout_s
                gs_name = f"pairs/{k:06d}_gs_{slot}.png"
                _write(out / gs_name, gs_at(video, gs_s, timing))
                row = fraction * (height - 1)
                record = PairRecord(
                    session_id=session_id,
                    pair_index=pair_index,
                    rs_path=rs_name,
                    gs_path=gs_name,
                    width=width,
                    height=height,
                    anchor_fraction=fraction,
                    anchor_row_output=row,
                    anchor_row_sensor=row,
                    gs_delay_us_commanded=fraction * readout_us,
                    gs_delay_us_achieved=fraction * readout_us,
                    rs_trigger_time_us=start_s * 1e6,
                    gs_trigger_time_us=gs_s * 1e6,
                    rs_exposure_us=0.0,
                    gs_exposure_us=0.0,
                    line_time_us=line_time_us,
                    rs_frame_seq=k,
                    gs_frame_seq=round(gs_s * timing.fps_hz),
                    host_time_ns=0,
                    calibration_id=NO_CALIBRATION,
                    scene=scene or frames_path.name,
                    rs_trigger_index=k,
                    anchor_slot=slot,
                )
                records.write(json.dumps(record.as_json()) + "\n")
                pair_index += 1
            progress(1)
    return jsonl


def _write(path: Path, image: np.ndarray) -> None:
    """Write an image as stored (OpenCV channel order) to PNG."""
    if not cv2.imwrite(str(path), image):
        raise OSError(f"could not write {path}")
