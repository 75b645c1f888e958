"""A session's GS frames and gyroscope, as ``rig calibrate imu`` compares them.

A session's GS images are registered onto the undistorted RS view, a pinhole in the RS
camera's axes (``OutputCrop.camera_matrix``), so the rotation between two of them is the RS
camera's, free of rolling-shutter shear. Each GS frame is taken at its mid-exposure on the
MCU clock (its trigger edge, plus the session's GS latency and half its exposure). The
intervals are each GS frame to the next few (``SHORT_INTERVALS``, within
``MAX_INTERVAL_US``), which the time offset and the rotation rest on, and each GS frame to
one ``LONG_INTERVAL_US`` later, over which the gyro's bias integrates to an angle the
images can see: of the frames then, the one the gyro says the camera is turned least from
(hand-held, the camera comes back near where it was). Frames the gyro says are turned more
than ``MAX_ANGLE_DEG`` apart make no interval: they share little and match poorly. The
gyroscope samples are the session's, on the MCU clock.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from calibration.frame_rotation import frame_rotation
from calibration.geometry import output_crop
from calibration.imu import CameraIntervals, GyroAttitude, GyroSamples, ImuCalibrationError
from calibration.model import RigCalibration
from calibration.rotations import rotation_angle_deg
from capture_sessions.export.imu import SessionImu
from capture_sessions.qa.anchor import to_luma
from capture_sessions.qa.images import decode_image
from capture_sessions.store import RecordedFile, SessionReader, read_recorded

SHORT_INTERVALS = 3  # each GS frame to this many next ones
MAX_INTERVAL_US = 300_000.0  # within this time (frames a loaded host dropped leave gaps)
LONG_INTERVAL_US = (300_000.0, 1_000_000.0)  # the second frame of a long interval: this later
MAX_ANGLE_DEG = 12.0  # an interval's frames turned no more than this apart (the gyro says)
MIN_GS_FRAMES = 40  # 3 s at 15 fps


@dataclass(frozen=True)
class _GsFrame:
    mid_exposure_us: float
    file: RecordedFile


def session_gyro(reader: SessionReader) -> tuple[GyroSamples, str]:
    """The session's gyroscope samples on the MCU clock and the IMU's name;
    ImuCalibrationError if it has none."""
    imu = SessionImu.of(reader, calibrated=False)  # the offset is what is measured
    recorded = len(reader.imu("gyro").report)
    if imu is None and recorded:
        raise ImuCalibrationError(
            f"session {reader.session_id} has {recorded} gyroscope samples but none on the MCU "
            "clock (the session was too short to fit the board's clock): record 10 s or more"
        )
    if imu is None:
        raise ImuCalibrationError(
            f"session {reader.session_id} has no gyroscope samples on the MCU clock: record "
            "it on a rig whose board has an IMU (rig status shows it; sessions recorded "
            "before the IMU was recorded have none)"
        )
    if len(imu.epochs) > 1:  # the frames' and samples' MCU times would mix two clocks
        raise ImuCalibrationError(
            f"session {reader.session_id}: the MCU reset during it ({len(imu.epochs) - 1} "
            "times; its clock restarted): record a session without a reset"
        )
    gyro = imu.epochs[0].gyro
    return GyroSamples(gyro.mcu_time_us, gyro.values), str(imu.info.get("name", ""))


def session_intervals(
    reader: SessionReader,
    gyro: GyroSamples,
    progress: Callable[[int], object] = lambda n: None,
    on_total: Callable[[int], object] = lambda n: None,
) -> CameraIntervals:
    """The RS camera's rotation between the session's GS frames, measured from the images;
    ``on_total(n)`` once the intervals are chosen, ``progress(1)`` after each. Raises
    ImuCalibrationError with too few GS frames."""
    calibration = RigCalibration.from_data(reader.record["calibration"])
    frames = _gs_frames(reader, calibration)
    capture = reader.record["rig_config"]["capture"]
    crop = output_crop(calibration, capture["output_size"], tuple(capture["crop"]))
    camera_matrix = crop.camera_matrix(calibration.rs)
    times = np.array([frame.mid_exposure_us for frame in frames])
    attitude = GyroAttitude(gyro, np.zeros(3))
    images: dict[int, np.ndarray] = {}

    def image(index: int) -> np.ndarray:
        if index not in images:
            recorded = frames[index].file
            images[index] = to_luma(
                decode_image(read_recorded(reader.session_dir, recorded), recorded.rel_path)
            )
        return images[index]

    intervals = interval_frames(times, attitude)
    on_total(len(intervals))
    start, end, rotations = [], [], []
    for first, second in intervals:
        measured = frame_rotation(image(first), image(second), camera_matrix)
        if measured is not None:
            start.append(times[first])
            end.append(times[second])
            rotations.append(measured.rotation)
        progress(1)
        for done in [i for i in images if i < first]:  # keep the images still to come
            del images[done]
    return CameraIntervals(np.array(start), np.array(end), np.array(rotations).reshape(-1, 3, 3))


def _gs_frames(reader: SessionReader, calibration: RigCalibration) -> list[_GsFrame]:
    """The session's GS frames, one per GS trigger, in time order."""
    if calibration.timing is None:
        raise ImuCalibrationError(f"session {reader.session_id} was recorded without a timing")
    files = reader.files()
    frames: dict[float, _GsFrame] = {}
    for record in reader.pairs():
        trigger_us = record["gs_trigger_time_us"]
        mid_us = trigger_us + calibration.timing.gs_latency_us + record["gs_exposure_us"] / 2
        frames.setdefault(trigger_us, _GsFrame(mid_us, files[record["pair_index"]]["gs"]))
    if len(frames) < MIN_GS_FRAMES:
        raise ImuCalibrationError(
            f"session {reader.session_id} has {len(frames)} GS frames (needs "
            f"{MIN_GS_FRAMES} and more): record a longer session, 10 s or more"
        )
    return sorted(frames.values(), key=lambda frame: frame.mid_exposure_us)


def interval_frames(times_us: np.ndarray, attitude: GyroAttitude) -> list[tuple[int, int]]:
    """Index pairs of the intervals of frames at ``times_us``, in order of their first frame:
    each frame with the next ``SHORT_INTERVALS`` frames of the following ``MAX_INTERVAL_US``
    and with its long-interval partner, among the frames the gyro says the camera is turned
    no more than ``MAX_ANGLE_DEG`` from."""
    pairs = []
    for first, time_us in enumerate(times_us):
        later = np.flatnonzero((times_us > time_us) & (times_us <= time_us + LONG_INTERVAL_US[1]))
        starts = np.full(len(later), time_us)
        later = later[attitude.covers(starts, times_us[later])]
        starts = starts[: len(later)]
        angles = rotation_angle_deg(attitude.between(starts, times_us[later]))
        later, angles = later[angles <= MAX_ANGLE_DEG], angles[angles <= MAX_ANGLE_DEG]
        short = later[times_us[later] <= time_us + MAX_INTERVAL_US][:SHORT_INTERVALS]
        pairs += [(first, int(second)) for second in short]
        long = times_us[later] >= time_us + LONG_INTERVAL_US[0]
        if long.any():
            pairs.append((first, int(later[long][np.argmin(angles[long])])))
    return pairs
