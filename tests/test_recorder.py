"""Session recorder and store: round trip, crash safety, disk full, names, verify, repair."""

from __future__ import annotations

import dataclasses
import json
import os
import random
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import OpenImageIO as oiio
import pytest

from capture_sessions import (
    PAIR_RECORD_KEYS,
    BadNameError,
    DiskFullError,
    PairTiming,
    RecorderError,
    SessionRecorder,
    list_sessions,
    open_session,
    repair,
    verify,
)
from capture_sessions.store import CRASHED, SessionInUseError, SessionNotFoundError

REPO = Path(__file__).resolve().parent.parent


def timing(i: int) -> PairTiming:
    """A plausible pair timing for pair ``i`` (distinct values so mix-ups show)."""
    t_rs_us = 1_000_000.0 + i * 33_333.25
    return PairTiming(
        anchor_fraction=(0.0, 0.25, 0.5)[i % 3],
        anchor_row_output=(0.0, 74.75, 149.5)[i % 3] + 0.01 * i,
        anchor_row_sensor=540.125 + i,
        gs_delay_us_commanded=5000.0 + i,
        gs_delay_us_achieved=5000.1 + i,
        rs_trigger_time_us=t_rs_us,
        gs_trigger_time_us=t_rs_us + 5000.1 + i,
        rs_exposure_us=2000.0,
        gs_exposure_us=1000.0,
        line_time_us=9.259259,
        rs_frame_seq=100 + i,
        gs_frame_seq=200 + i,
        host_time_ns=1_797_222_993_766_335_089 + i,  # > 2**53: must survive exactly
        rs_trigger_index=i,
        anchor_slot=i % 3,
    )


def shared_timing(i: int, anchors_per_trigger: int = 3) -> PairTiming:
    """``timing(i)`` with ``anchors_per_trigger`` pairs (GS slots) per RS trigger."""
    return dataclasses.replace(
        timing(i), rs_trigger_index=i // anchors_per_trigger, anchor_slot=i % anchors_per_trigger
    )


def images(seed: int, height: int = 24, width: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """A random RS (H, W, 3) and GS (H, W) output pair."""
    rng = np.random.default_rng(seed)
    rs = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
    gs = rng.integers(0, 256, (height, width), dtype=np.uint8)
    return rs, gs


def make_recorder(root: Path, scene: str = "kitchen", **kwargs) -> SessionRecorder:
    """A recorder with small, valid session metadata."""
    return SessionRecorder.create(
        root,
        scene=scene,
        tags={"motion": "handheld", "light": "indoor lamp"},
        rig_config={"rs_fps": 30, "output": [300, 300]},
        calibration={"line_time_us": 9.259259},
        calibration_id="cal-2026-12-01",
        plan={"anchors": [0.0, 0.25, 0.5]},
        software_version="0.1.0",
        **kwargs,
    )


def image_description(path: Path) -> dict:
    """The ImageDescription JSON as OpenImageIO's reader (not our writer) sees it."""
    image_in = oiio.ImageInput.open(str(path))
    assert image_in is not None, oiio.geterror()
    try:
        return json.loads(image_in.spec().getattribute("ImageDescription"))
    finally:
        image_in.close()


def test_round_trip_records_pixels_and_file_metadata(tmp_path: Path) -> None:
    rec = make_recorder(tmp_path)
    sent = [images(i) for i in range(6)]
    records = [rec.append(timing(i), rs, gs) for i, (rs, gs) in enumerate(sent)]
    stop = rec.close("pairs reached", normal=True)
    assert stop["pairs_recorded"] == 6 and stop["ended_normally"]

    session = open_session(rec.session_id, tmp_path)
    read_back = list(session.pairs())
    assert read_back == [r.as_json() for r in records]
    assert [p["pair_index"] for p in read_back] == list(range(6))
    assert tuple(read_back[0]) == PAIR_RECORD_KEYS
    assert read_back[0]["host_time_ns"] == 1_797_222_993_766_335_089
    assert session.record["tags"] == {"motion": "handheld", "light": "indoor lamp"}
    assert session.record["stop"]["end_reason"] == "pairs reached"
    assert int(session.record["start"]["host_time_ns"]) > 0

    for pair, (rs, gs) in zip(read_back, sent, strict=True):
        rs_path, gs_path = rec.session_dir / pair["rs_path"], rec.session_dir / pair["gs_path"]
        rs_bgr = cv2.imread(str(rs_path), cv2.IMREAD_UNCHANGED)  # libtiff via OpenCV
        assert np.array_equal(rs_bgr[:, :, ::-1], rs)
        assert np.array_equal(cv2.imread(str(gs_path), cv2.IMREAD_UNCHANGED), gs)
        meta = image_description(rs_path)
        assert meta["image_role"] == "rs"
        assert {k: meta[k] for k in pair} == pair  # the file alone says what it is
        assert image_description(gs_path)["image_role"] == "gs"
    assert verify(rec.session_dir).ok


def smooth_images(seed: int, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """A compressible RS (H, W, 3) and GS (H, W) pair: gradients plus a little noise."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:height, 0:width]
    base = np.stack([x * 255 // width, y * 255 // height, (x + y) % 256], axis=2)
    rs = (base + rng.integers(0, 4, base.shape)).clip(0, 255).astype(np.uint8)
    return rs, np.ascontiguousarray(rs[:, :, 1])


@pytest.mark.parametrize("gs_channels", [1, 3])
def test_deflate_pairs_read_back_pixel_exact(tmp_path: Path, gs_channels: int) -> None:
    rec = make_recorder(tmp_path, raw=True, compress_pairs=True)
    sent = []
    for i in range(3):
        rs, gs = smooth_images(i, 60, 80)
        gs = gs if gs_channels == 1 else np.ascontiguousarray(rs[:, :, ::-1])
        raw_rs, raw_gs = smooth_images(10 + i, 90, 120)
        sent.append((rec.append(timing(i), rs, gs, raw_rs, raw_gs), rs, gs, raw_gs))
    rec.close("pairs reached", normal=True)
    assert rec.session_dir.joinpath("session.json").read_text().count("deflate level 1") == 1

    for record, rs, gs, raw_gs in sent:
        for rel_path, image, compression in (
            (record.rs_path, rs, "zip"),
            (record.gs_path, gs, "zip"),
            (record.raw_gs_path, raw_gs, "none"),  # raw frames stay uncompressed
        ):
            path = rec.session_dir / rel_path
            image_in = oiio.ImageInput.open(str(path))
            assert image_in is not None, oiio.geterror()
            try:
                assert image_in.spec().get_string_attribute("compression") == compression
                pixels = image_in.read_image(oiio.UINT8)
            finally:
                image_in.close()
            assert np.array_equal(pixels.reshape(image.shape), image), rel_path
            from_cv2 = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)  # libtiff via OpenCV
            assert np.array_equal(from_cv2[..., ::-1] if image.ndim == 3 else from_cv2, image)
            if compression == "zip":  # the predictor makes the gradients compress
                assert path.stat().st_size < image.nbytes, rel_path  # header included
    assert verify(rec.session_dir, decode_images=True).ok


def test_raw_frames_at_full_size(tmp_path: Path) -> None:
    rec = make_recorder(tmp_path, raw=True)
    rng = np.random.default_rng(7)
    raw_rs = rng.integers(0, 256, (1080, 1920, 3), dtype=np.uint8)
    raw_gs = rng.integers(0, 256, (800, 1280), dtype=np.uint8)
    rs, gs = images(1, 300, 300)
    record = rec.append(timing(0), rs, gs, raw_rs, raw_gs)
    with pytest.raises(ValueError, match="raw=True"):
        rec.submit(timing(1), rs, gs)
    rec.close("stopped by user", normal=True)
    assert record.raw_rs_path == "raw/t000000_rs.tif"
    assert record.raw_gs_path == "raw/t000000_s0_gs.tif"
    image_in = oiio.ImageInput.open(str(rec.session_dir / record.raw_rs_path))
    assert np.array_equal(image_in.read_image(oiio.UINT8), raw_rs)
    image_in.close()
    raw_gs_back = cv2.imread(str(rec.session_dir / record.raw_gs_path), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(raw_gs_back, raw_gs)
    assert image_description(rec.session_dir / record.raw_gs_path)["image_role"] == "raw_gs"
    assert verify(rec.session_dir, decode_images=True).ok


def test_pairs_of_one_rs_trigger_share_its_raw_rs_file(tmp_path: Path) -> None:
    rec = make_recorder(tmp_path, raw=True)
    raw_rs = [smooth_images(20 + t, 90, 120)[0] for t in range(3)]
    records = []
    for i in range(9):  # three triggers, three anchors each
        rs, gs = images(i)
        raw_gs = smooth_images(40 + i, 80, 100)[1]
        records.append(rec.append(shared_timing(i), rs, gs, raw_rs[i // 3], raw_gs))
    with pytest.raises(ValueError, match="trigger order"):
        rec.submit(shared_timing(0), *images(0), raw_rs[0], raw_gs)
    rec.close("pairs reached", normal=True)
    raw_files = sorted(p.name for p in (rec.session_dir / "raw").iterdir())
    assert [name for name in raw_files if name.endswith("_rs.tif")] == [
        "t000000_rs.tif",
        "t000001_rs.tif",
        "t000002_rs.tif",
    ]
    assert len([name for name in raw_files if name.endswith("_gs.tif")]) == 9
    for record in records:
        path = rec.session_dir / record.raw_rs_path
        assert np.array_equal(cv2.imread(str(path))[..., ::-1], raw_rs[record.rs_trigger_index])
    rows = list(
        sqlite3.connect(rec.session_dir / "manifest.sqlite").execute(
            "SELECT raw_rs_path, raw_rs_bytes, raw_rs_crc32 FROM pairs ORDER BY pair_index"
        )
    )
    assert rows[0] == rows[1] == rows[2] != rows[3]
    report = verify(rec.session_dir, decode_images=True)
    assert report.ok and not report.problems, report.problems
    assert repair(rec.session_dir) == []


def test_raw_session_needs_the_trigger_of_each_pair(tmp_path: Path) -> None:
    rec = make_recorder(tmp_path, raw=True)
    rs, gs = images(0)
    with pytest.raises(ValueError, match="rs_trigger_index"):
        rec.submit(dataclasses.replace(timing(0), rs_trigger_index=None), rs, gs, rs, gs)
    rec.close("stopped by user", normal=True)


def test_a_version_1_session_still_verifies_and_reads(tmp_path: Path) -> None:
    """Version 1: one raw RS and one raw GS file per pair, named by pair index."""
    rec = make_recorder(tmp_path, raw=True)
    raw_rs, raw_gs = smooth_images(3, 90, 120)
    for i in range(3):
        rec.append(timing(i), *images(i), raw_rs, raw_gs)
    rec.close("pairs reached", normal=True)
    session_dir = rec.session_dir
    db = sqlite3.connect(session_dir / "manifest.sqlite")
    for i in range(3):  # the version 1 names
        for role in ("rs", "gs"):
            old = db.execute(f"SELECT raw_{role}_path FROM pairs WHERE pair_index={i}").fetchone()
            new = f"raw/{i:06d}_{role}.tif"
            os.rename(session_dir / old[0], session_dir / new)
            db.execute(f"UPDATE pairs SET raw_{role}_path=? WHERE pair_index={i}", (new,))
    db.execute("PRAGMA user_version = 1")
    db.commit()
    db.close()
    document = json.loads((session_dir / "session.json").read_text())
    document["schema_version"] = 1
    (session_dir / "session.json").write_text(json.dumps(document))
    report = verify(session_dir, decode_images=True)
    assert report.ok and not report.problems, report.problems
    assert [p["raw_rs_path"] for p in open_session(session_dir).pairs()] == [
        f"raw/{i:06d}_rs.tif" for i in range(3)
    ]
    document["schema_version"] = 99
    (session_dir / "session.json").write_text(json.dumps(document))
    assert not verify(session_dir).ok


def test_submit_from_two_threads_keeps_indices_dense(tmp_path: Path) -> None:
    rec = make_recorder(tmp_path)
    futures = []
    lock = threading.Lock()

    def producer(offset: int) -> None:
        for i in range(10):
            future = rec.submit(timing(offset + i), *images(offset + i))
            with lock:
                futures.append(future)

    threads = [threading.Thread(target=producer, args=(k * 100,)) for k in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    rec.flush()
    indices = sorted(f.result().pair_index for f in futures)
    assert indices == list(range(20))
    rec.close("stopped by user", normal=True)
    report = verify(rec.session_dir, decode_images=True)
    assert report.ok and report.pairs_checked == 20 and not report.orphans


def test_close_is_idempotent_and_refuses_later_pairs(tmp_path: Path) -> None:
    rec = make_recorder(tmp_path)
    rec.append(timing(0), *images(0))
    rec.note_drop(5, 1, "gs_frame_missing", "no GS frame within 2 ms")
    rec.note_drop(6, None, "rs_frame_missing")
    rec.note_drop(7, 0, "pairs_reached")  # after the --pairs target: not a drop
    rec.log_event("pause", {"by": "operator"})
    first = rec.close("stopped by user", normal=True)
    assert rec.close("duration reached", normal=True) == first
    assert first["drops_by_reason"] == {"gs_frame_missing": 1, "rs_frame_missing": 1}
    assert (first["drops_total"], first["slots_not_needed"]) == (2, 1)
    with pytest.raises(RecorderError, match="closed"):
        rec.append(timing(1), *images(1))
    session = open_session(rec.session_dir)
    assert [d["anchor_slot"] for d in session.drops()] == [1, None, 0]  # every slot kept
    assert [e["kind"] for e in session.events()] == ["pause", "stop"]
    assert sorted(os.listdir(rec.session_dir)) == ["manifest.sqlite", "pairs", "session.json"]


def test_pair_timing_refuses_bad_values() -> None:
    good = timing(0)
    fields = {k: getattr(good, k) for k in good.__dataclass_fields__}
    with pytest.raises(ValueError, match="finite"):
        PairTiming(**{**fields, "gs_delay_us_achieved": float("nan")})
    with pytest.raises(ValueError, match="anchor_fraction"):
        PairTiming(**{**fields, "anchor_fraction": 1.5})
    with pytest.raises(TypeError, match="rs_frame_seq"):
        PairTiming(**{**fields, "rs_frame_seq": 1.0})
    numpy = PairTiming(**{**fields, "line_time_us": np.float32(9.5), "anchor_slot": np.int64(2)})
    assert type(numpy.line_time_us) is float and type(numpy.anchor_slot) is int  # JSON-safe


def test_image_shapes_are_checked(tmp_path: Path) -> None:
    rec = make_recorder(tmp_path)
    rs, gs = images(0)
    with pytest.raises(ValueError, match="gs_image"):
        rec.submit(timing(0), rs, gs[:-1])
    with pytest.raises(ValueError, match="uint8"):
        rec.submit(timing(0), rs.astype(np.float32), gs)
    record = rec.append(timing(0), rs, np.dstack([gs] * 3))  # colour GS is allowed
    rec.close("stopped by user", normal=True)
    assert cv2.imread(str(rec.session_dir / record.gs_path), cv2.IMREAD_UNCHANGED).shape[2] == 3


CRASH_CHILD = """
import sys
import numpy as np
from capture_sessions import SessionRecorder
from tests.test_recorder import images, shared_timing

rec = SessionRecorder.create(
    sys.argv[1], scene="crash", calibration_id="cal", software_version="test", raw=True
)
raw_rs = np.random.default_rng(1).integers(0, 256, (240, 320, 3), dtype=np.uint8)
raw_gs = raw_rs[:200, :256, 0]
rs, gs = images(int(sys.argv[2]), 120, 160)
print(rec.session_dir, flush=True)
i = 0
while True:
    rec.submit(shared_timing(i), rs, gs, raw_rs, raw_gs)
    i += 1
"""


def test_sigkill_at_random_instants_leaves_committed_pairs_intact(tmp_path: Path) -> None:
    seed = random.randrange(1 << 30)
    rng = random.Random(seed)
    kill_after_s = [rng.uniform(0.2, 1.5) for _ in range(5)]
    children = [
        subprocess.Popen(
            [sys.executable, "-c", CRASH_CHILD, str(tmp_path / f"root{k}"), str(k)],
            stdout=subprocess.PIPE,
            text=True,
            cwd=REPO,
        )
        for k in range(5)
    ]
    session_dirs = [Path(child.stdout.readline().strip()) for child in children]
    started = time.monotonic()
    for child, delay in sorted(zip(children, kill_after_s, strict=True), key=lambda c: c[1]):
        time.sleep(max(0.0, started + delay - time.monotonic()))
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=10)
    for session_dir, delay in zip(session_dirs, kill_after_s, strict=True):
        context = f"seed {seed}, killed after {delay:.2f} s"
        report = verify(session_dir)
        assert report.ok, (context, report.problems)
        assert report.pairs_checked > 0, context
        assert report.status == CRASHED, context
        last = list(open_session(session_dir).pairs())[-1]
        assert last["pair_index"] == report.pairs_checked - 1
        for key in ("rs_path", "gs_path", "raw_rs_path", "raw_gs_path"):
            assert cv2.imread(str(session_dir / last[key]), cv2.IMREAD_UNCHANGED) is not None
        moved = repair(session_dir)
        assert sorted(moved) == sorted(report.orphans), context
        after = verify(session_dir)
        assert after.ok and after.pairs_checked == report.pairs_checked and not after.orphans


def test_repair_moves_orphans_and_keeps_pairs(tmp_path: Path) -> None:
    rec = make_recorder(tmp_path)
    for i in range(3):
        rec.append(timing(i), *images(i))
    with pytest.raises(SessionInUseError):
        repair(rec.session_dir)
    rec.close("stopped by user", normal=True)
    strays = ["pairs/000003_rs.tif.tmp", "pairs/000007_gs.tif", "notes.txt"]
    for rel_path in strays:
        (rec.session_dir / rel_path).write_bytes(b"partial")
    report = verify(rec.session_dir)
    assert report.ok and sorted(report.orphans) == sorted(strays)
    assert any(p.startswith("orphan: pairs/000007_gs.tif") for p in report.problems)

    assert sorted(repair(rec.session_dir)) == sorted(strays)
    for rel_path in strays:
        assert (rec.session_dir / "orphans" / rel_path).read_bytes() == b"partial"
    after = verify(rec.session_dir, decode_images=True)
    assert after.ok and after.pairs_checked == 3 and after.orphans == []
    assert repair(rec.session_dir) == []


@pytest.fixture
def small_disk(tmp_path: Path):
    """A real 2 MB tmpfs (needs root), unmounted afterwards."""
    mount_point = tmp_path / "small"
    mount_point.mkdir()
    result = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=2M", "tmpfs", str(mount_point)],
        capture_output=True,
        text=True,
    )
    if result.returncode != 0:
        pytest.skip(f"cannot mount a 2 MB tmpfs for a real ENOSPC (needs root): {result.stderr}")
    try:
        yield mount_point
    finally:
        subprocess.run(["umount", str(mount_point)], check=True)


def test_disk_full_stops_cleanly_and_keeps_committed_pairs(small_disk: Path) -> None:
    rec = make_recorder(small_disk)
    rs, gs = images(3, 200, 200)  # random pixels: ~160 kB per pair even compressed
    futures = []
    with pytest.raises(DiskFullError) as raised:
        for i in range(100):
            futures.append(rec.submit(timing(i), rs, gs))
            time.sleep(0.001)
    message = str(raised.value)
    assert "disk full" in message and "MB free" in message and "Free space" in message
    assert "needs" in message and raised.value.free_bytes is not None
    with pytest.raises(DiskFullError):
        rec.flush()
    committed = [f.result() for f in futures if f.exception() is None]
    assert 0 < len(committed) == rec.pairs_committed
    assert [r.pair_index for r in committed] == list(range(len(committed)))

    stop = rec.close("stopped by user", normal=True)
    assert stop["end_reason"].startswith("disk full") and not stop["ended_normally"]
    on_disk = json.loads((rec.session_dir / "session.json").read_text())
    assert on_disk["stop"]["end_reason"].startswith("disk full")
    assert not [p for p in (rec.session_dir / "pairs").iterdir() if p.suffix == ".tmp"]
    report = verify(rec.session_dir)
    assert report.ok, report.problems
    assert report.pairs_checked == len(committed) and report.orphans == []
    assert list_sessions(small_disk)[0].status.startswith("disk full")


@pytest.mark.parametrize("bad", ["../x", "a/b", "\x07", ".hidden", "", "a" * 65, "a b"])
def test_bad_scene_names_refused_before_anything_is_created(tmp_path: Path, bad: str) -> None:
    root = tmp_path / "root"
    with pytest.raises(BadNameError) as raised:
        make_recorder(root, scene=bad)
    assert repr(bad)[:40] in str(raised.value) and "allowed" in str(raised.value)
    assert not root.exists()


@pytest.mark.parametrize(
    "tags", [{"../x": "a"}, {"k": "a/b"}, {"k": "bell\x07"}, {".k": "v"}, {"k": ""}, {"k": 3}]
)
def test_bad_tags_refused(tmp_path: Path, tags: dict) -> None:
    with pytest.raises(BadNameError, match="allowed"):
        SessionRecorder.create(
            tmp_path / "root", scene="s", tags=tags, calibration_id="c", software_version="v"
        )
    assert not (tmp_path / "root").exists()


def test_verify_detects_truncated_deleted_and_corrupt_files(tmp_path: Path) -> None:
    rec = make_recorder(tmp_path)
    for i in range(4):
        rec.append(timing(i), *images(i))
    rec.close("stopped by user", normal=True)
    pairs = rec.session_dir / "pairs"
    truncated = pairs / "000001_rs.tif"
    truncated.write_bytes(truncated.read_bytes()[: truncated.stat().st_size // 2])
    (pairs / "000002_gs.tif").unlink()
    corrupt = pairs / "000003_rs.tif"
    data = bytearray(corrupt.read_bytes())
    data[-10] ^= 0xFF
    corrupt.write_bytes(bytes(data))

    report = verify(rec.session_dir)
    assert not report.ok
    assert any(p.startswith("size: pairs/000001_rs.tif") for p in report.problems)
    assert any(p.startswith("missing: pairs/000002_gs.tif") for p in report.problems)
    assert any(p.startswith("checksum: pairs/000003_rs.tif") for p in report.problems)
    assert len(report.problems) == 3, report.problems


def test_verify_reports_manifest_schema_errors(tmp_path: Path) -> None:
    rec = make_recorder(tmp_path)
    rec.append(timing(0), *images(0))
    rec.close("stopped by user", normal=True)
    db = sqlite3.connect(rec.session_dir / "manifest.sqlite")
    db.execute("ALTER TABLE pairs DROP COLUMN line_time_us")
    db.commit()
    db.close()
    report = verify(rec.session_dir)
    assert not report.ok
    assert any("line_time_us" in p and p.startswith("manifest:") for p in report.problems)


def test_list_and_open_by_id_and_by_path(tmp_path: Path) -> None:
    finished = make_recorder(tmp_path, scene="kitchen")
    finished.append(timing(0), *images(0))
    finished.close("duration reached", normal=True)
    running = make_recorder(tmp_path, scene="garden")
    running.append(timing(0), *images(0))
    running.append(timing(1), *images(1))
    try:
        summaries = {s.scene: s for s in list_sessions(tmp_path)}
        assert summaries["kitchen"].status == "duration reached"
        assert summaries["kitchen"].pairs == 1
        assert summaries["garden"].status == "running" and summaries["garden"].pairs == 2
        assert summaries["kitchen"].session_id.endswith(
            "-kitchen-" + summaries["kitchen"].session_id[-4:]
        )
        by_id = open_session(running.session_id, tmp_path)
        by_path = open_session(str(running.session_dir))
        assert by_id.session_dir == by_path.session_dir == running.session_dir
        assert len(list(by_path.pairs())) == 2
        assert verify(running.session_dir).ok
    finally:
        running.close("stopped by user", normal=True)
    with pytest.raises(SessionNotFoundError) as raised:
        open_session("20990101T000000Z-nope-0000", tmp_path)
    assert "20990101T000000Z-nope-0000" in str(raised.value) and str(tmp_path) in str(raised.value)
    with pytest.raises(BadNameError):
        open_session("..", tmp_path)
