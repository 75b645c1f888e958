"""Recorder benchmarks: the dataset and raw write paths against a naive loop and the disk.

Prints one `name: value unit` line per figure. The baseline (cv2.imwrite PNG in a loop, no
fsync, no manifest) and the disk's sequential fsync'ed write speed (buffered and O_DIRECT)
are measured in the same run, in a temporary directory on the same disk as the data root,
which is removed after. `recorder_raw_over_disk` is the raw path's MB/s over the faster of
the two disk figures; `raw_rig_rate_headroom` the raw pairs/s at three anchors per RS frame
(one raw RS file per trigger) over the rig's full rate, 30 fps x 3 anchors = 90 pairs/s.
The `format_*` lines are the per-image encode+write costs behind docs/decisions/0005.

    python benchmarks/bench_recorder.py [--data-root DIR] [--seconds S]
"""

from __future__ import annotations

import argparse
import mmap
import os
import shutil
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from capture_sessions import PairTiming, SessionRecorder
from capture_sessions.tiff import encode_tiff

REPO = Path(__file__).resolve().parent.parent
# Real photos compress like real data: RIG_RS_GS_PAIRS names a folder of public RS/GS pairs.
PUBLIC_PAIRS = os.environ.get("RIG_RS_GS_PAIRS")
OUTPUT_HW = (300, 300)
RAW_RS_HW = (1080, 1920)
RAW_GS_HW = (800, 1280)
N_DISTINCT_FRAMES = 4
RIG_FPS = 30
RIG_ANCHORS = 3


def source_images() -> list[np.ndarray]:
    """RGB photos to resize (real texture compresses like real data); synthetic if absent."""
    samples = Path(PUBLIC_PAIRS) / "Fastec" if PUBLIC_PAIRS else None
    photos = sorted(samples.glob("seq_*/rs_1.png"))[:N_DISTINCT_FRAMES] if samples else []
    if photos:
        return [cv2.imread(str(p))[:, :, ::-1] for p in photos]
    rng = np.random.default_rng(0)
    y, x = np.mgrid[0:480, 0:640]
    base = (np.sin(x / 37.0) + np.cos(y / 23.0)) * 60 + 128
    return [
        np.clip(base[:, :, None] + rng.normal(0, 6, (480, 640, 3)), 0, 255).astype(np.uint8)
        for _ in range(N_DISTINCT_FRAMES)
    ]


def frame_set(raw: bool) -> list[tuple[np.ndarray, ...]]:
    """Per pair: RS output RGB, GS output mono, and with ``raw`` the two full-size frames."""
    frames = []
    for photo in source_images():
        gray = cv2.cvtColor(photo, cv2.COLOR_RGB2GRAY)
        pair = [
            cv2.resize(photo, OUTPUT_HW[::-1], interpolation=cv2.INTER_AREA),
            cv2.resize(gray, OUTPUT_HW[::-1], interpolation=cv2.INTER_AREA),
        ]
        if raw:
            pair.append(cv2.resize(photo, RAW_RS_HW[::-1], interpolation=cv2.INTER_LINEAR))
            pair.append(cv2.resize(gray, RAW_GS_HW[::-1], interpolation=cv2.INTER_LINEAR))
        frames.append(tuple(pair))
    return frames


def timing(i: int, anchors_per_trigger: int = 1) -> PairTiming:
    """A fixed, valid pair timing; pair ``i`` is slot ``i % anchors_per_trigger`` of its trigger."""
    return PairTiming(
        anchor_fraction=0.5,
        anchor_row_output=149.5,
        anchor_row_sensor=540.0,
        gs_delay_us_commanded=5000.0,
        gs_delay_us_achieved=5000.0,
        rs_trigger_time_us=33_333.3 * i,
        gs_trigger_time_us=33_333.3 * i + 5000.0,
        rs_exposure_us=2000.0,
        gs_exposure_us=1000.0,
        line_time_us=9.26,
        rs_frame_seq=i,
        gs_frame_seq=i,
        host_time_ns=time.time_ns(),
        rs_trigger_index=i // anchors_per_trigger,
        anchor_slot=i % anchors_per_trigger,
    )


def recorder_pairs_per_s(
    root: Path,
    raw: bool,
    seconds: float,
    compress_pairs: bool = False,
    anchors_per_trigger: int = 1,
) -> tuple[float, float]:
    """Pairs/s and MB/s through SessionRecorder.submit (all fsyncs and manifest commits).

    With ``anchors_per_trigger`` > 1 consecutive pairs share an RS trigger (and its raw RS file).
    """
    frames = frame_set(raw)
    rec = SessionRecorder.create(
        root,
        scene="bench",
        calibration_id="bench",
        software_version="bench",
        raw=raw,
        compress_pairs=compress_pairs,
    )
    started = time.perf_counter()
    n_pairs = 0
    while time.perf_counter() - started < seconds or n_pairs % anchors_per_trigger:
        trigger = n_pairs // anchors_per_trigger
        rec.submit(timing(n_pairs, anchors_per_trigger), *frames[trigger % len(frames)])
        n_pairs += 1
    rec.flush()
    elapsed = time.perf_counter() - started
    rec.close("duration reached", normal=True)
    n_bytes = sum(f.stat().st_size for f in rec.session_dir.rglob("*.tif"))
    shutil.rmtree(rec.session_dir)
    return n_pairs / elapsed, n_bytes / elapsed / 1e6


def naive_pairs_per_s(root: Path, raw: bool, seconds: float) -> float:
    """The same images written with cv2.imwrite PNG in a loop: no fsync, metadata, manifest."""
    frames = frame_set(raw)
    out = root / "naive"
    out.mkdir()
    started = time.perf_counter()
    n_pairs = 0
    while time.perf_counter() - started < seconds:
        for k, image in enumerate(frames[n_pairs % len(frames)]):
            bgr = image[:, :, ::-1] if image.ndim == 3 else image
            cv2.imwrite(str(out / f"{n_pairs:06d}_{k}.png"), bgr)
        n_pairs += 1
    elapsed = time.perf_counter() - started
    shutil.rmtree(out)
    return n_pairs / elapsed


def disk_write_mb_per_s(
    root: Path, seconds: float, direct: bool = False, chunk_bytes: int = 8 << 20
) -> float:
    """Sequential write speed with an fsync per 8 MB file (``direct``: O_DIRECT, no cache)."""
    buffer = mmap.mmap(-1, chunk_bytes)  # page-aligned, as O_DIRECT needs
    buffer[:] = np.random.default_rng(0).integers(0, 256, chunk_bytes, dtype=np.uint8).data
    flags = os.O_WRONLY | os.O_CREAT | os.O_TRUNC | (os.O_DIRECT if direct else 0)
    out = root / "disk"
    out.mkdir()
    started = time.perf_counter()
    n_files = 0
    while time.perf_counter() - started < seconds:
        fd = os.open(out / f"{n_files % 16}.bin", flags)
        os.write(fd, buffer)
        os.fsync(fd)
        os.close(fd)
        n_files += 1
    elapsed = time.perf_counter() - started
    shutil.rmtree(out)
    return n_files * chunk_bytes / elapsed / 1e6


def format_costs(root: Path) -> list[tuple[str, float, str]]:
    """Encode+write time (ms) and size ratio per candidate format for one RS frame size."""
    import OpenImageIO as oiio

    def oiio_write(path: Path, image: np.ndarray, compression: str) -> None:
        spec = oiio.ImageSpec(image.shape[1], image.shape[0], image.shape[2], oiio.UINT8)
        spec.attribute("compression", compression)
        spec.attribute("ImageDescription", "{}")
        image_out = oiio.ImageOutput.create(str(path))
        image_out.open(str(path), spec)
        image_out.write_image(image)
        image_out.close()

    def ours(path: Path, image: np.ndarray, level: int | None) -> None:
        chunks, _ = encode_tiff(image, "{}", "bench", level)
        with path.open("wb") as f:
            for chunk in chunks:
                f.write(chunk)

    writers = {
        "tiff_none": lambda p, im: ours(p.with_suffix(".tif"), im, None),
        "tiff_deflate1": lambda p, im: ours(p.with_suffix(".tif"), im, 1),
        "cv2_png": lambda p, im: cv2.imwrite(str(p.with_suffix(".png")), im[:, :, ::-1]),
        "oiio_tiff_zip": lambda p, im: oiio_write(p.with_suffix(".tif"), im, "zip"),
        "oiio_exr_zip": lambda p, im: oiio_write(p.with_suffix(".exr"), im, "zip"),
    }
    photo = source_images()[0]
    results = []
    for label, hw in (("300", OUTPUT_HW), ("1080p", RAW_RS_HW)):
        image = np.ascontiguousarray(cv2.resize(photo, hw[::-1], interpolation=cv2.INTER_AREA))
        for name, write in writers.items():
            path = root / f"format_{name}"
            repeats = 20 if label == "300" else 3
            write(path, image)
            started = time.perf_counter()
            for _ in range(repeats):
                write(path, image)
            ms = (time.perf_counter() - started) / repeats * 1000
            written = next(root.glob(f"format_{name}.*"))
            ratio = written.stat().st_size / image.nbytes
            written.unlink()
            results.append((f"format_{name}_rgb{label}_ms", ms, "ms"))
            results.append((f"format_{name}_rgb{label}_size_ratio", ratio, "of raw bytes"))
    return results


def main() -> None:
    """Run every figure and print `name: value unit` lines."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data-root", type=Path, default=REPO / "data" / "bench")
    parser.add_argument("--seconds", type=float, default=3.0)
    args = parser.parse_args()
    args.data_root.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=args.data_root) as tmp:
        root = Path(tmp)
        disk = disk_write_mb_per_s(root, args.seconds)
        disk_direct = disk_write_mb_per_s(root, args.seconds, direct=True)
        figures = [
            ("disk_write_mb_per_s", disk, "MB/s"),
            ("disk_write_mb_per_s_direct", disk_direct, "MB/s"),
        ]
        dataset, dataset_mb = recorder_pairs_per_s(root, raw=False, seconds=args.seconds)
        figures.append(("recorder_pairs_per_s_dataset", dataset, "pairs/s"))
        figures.append(("recorder_mb_per_s_dataset", dataset_mb, "MB/s"))
        deflate, _ = recorder_pairs_per_s(root, False, args.seconds, compress_pairs=True)
        figures.append(("recorder_pairs_per_s_dataset_deflate", deflate, "pairs/s"))
        raw, raw_mb = recorder_pairs_per_s(root, raw=True, seconds=args.seconds)
        figures.append(("recorder_pairs_per_s_raw", raw, "pairs/s"))
        figures.append(("recorder_mb_per_s_raw", raw_mb, "MB/s"))
        figures.append(("recorder_raw_over_disk", raw_mb / max(disk, disk_direct), "x"))
        shared, shared_mb = recorder_pairs_per_s(
            root, True, args.seconds, anchors_per_trigger=RIG_ANCHORS
        )
        figures.append(("recorder_pairs_per_s_raw_3_anchors", shared, "pairs/s"))
        figures.append(("recorder_mb_per_s_raw_3_anchors", shared_mb, "MB/s"))
        figures.append(("raw_rig_rate_headroom", shared / (RIG_FPS * RIG_ANCHORS), "x"))
        figures.append(
            ("baseline_naive_pairs_per_s", naive_pairs_per_s(root, False, args.seconds), "pairs/s")
        )
        figures.append(
            (
                "baseline_naive_pairs_per_s_raw",
                naive_pairs_per_s(root, True, args.seconds),
                "pairs/s",
            )
        )
        figures += format_costs(root)
    if not any(args.data_root.iterdir()):
        args.data_root.rmdir()
    for name, value, unit in figures:
        print(f"{name}: {value:.3g} {unit}")


if __name__ == "__main__":
    main()
