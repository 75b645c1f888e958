"""Simulated cameras driven by the simulated MCU's trigger lines, through the real protocol."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import time

import numpy as np
import pytest

from firmware_protocol.link import EventRecord, open_link
from firmware_protocol.messages import (
    Arm,
    GsMode,
    SetSchedule,
    Start,
    Stop,
    StopFlags,
    StrobeEdge,
)
from rig.backends.base import (
    CameraConfig,
    ConfigurationRefusedError,
    DisconnectedError,
    NoFramesError,
    TriggerMode,
)
from rig.backends.sim.cameras import CameraFaults, SimWiringConfig
from rig.backends.sim.rig import SimRig, SimRigConfig

FPS = 30.0
PERIOD_TICKS = 333_333
RS_CONFIG = CameraConfig(640, 400, FPS, 2_000.0, trigger_mode=TriggerMode.CONTINUOUS_SYNC)
GS_CONFIG = CameraConfig(640, 400, FPS, 1_000.0, trigger_mode=TriggerMode.SNAPSHOT)
QUIET_S = 0.5  # no frame for this long after the stop: every frame has come


def _rig(**overrides) -> SimRig:
    data = {"trajectory": {"kind": "handheld"}, **overrides}
    return SimRig(SimRigConfig.from_dict(data))


def _run(
    rig: SimRig,
    gs_offsets: tuple[int, ...],
    duration_s: float,
    *,
    period=PERIOD_TICKS,
    mode=GsMode.PER_FRAME,
):
    """Run a schedule; return (frames per camera, events, stop counts, start ticks)."""
    link = open_link(rig.port)
    try:
        for camera, config in ((rig.rs_camera, RS_CONFIG), (rig.gs_camera, GS_CONFIG)):
            camera.open()
            camera.configure(config)
            camera.start()
        link.request(
            SetSchedule(period, 1000, 1000, 0, mode, len(gs_offsets), 0, 0, gs_offsets, ())
        )
        link.request(Arm())
        start = link.request(Start(0)).message.start_time_ticks
        frames = {"rs": [], "gs": []}
        deadline = time.monotonic() + duration_s
        while time.monotonic() < deadline:
            for name, camera in (("rs", rig.rs_camera), ("gs", rig.gs_camera)):
                if (frame := camera.get_frame(0.002)) is not None:
                    frames[name].append(frame)
        counts = link.request(Stop()).message
        stop_ns = rig.mcu.host_ns_at(counts.stop_time_ticks * 1e6 / rig.mcu.config.tick_hz)
        # The frames of the last edges, however late a loaded host renders them: until none
        # has come for QUIET_S (at most 30 s). The RS free-runs once its pulses stopped: its
        # frames starting after the stop are not the schedule's.
        last_frame_s = time.monotonic()
        give_up_s = last_frame_s + 30.0
        while time.monotonic() - last_frame_s < QUIET_S and time.monotonic() < give_up_s:
            for name, camera in (("rs", rig.rs_camera), ("gs", rig.gs_camera)):
                frame = camera.get_frame(0.01)
                if frame is not None and frame.host_time_ns <= stop_ns:
                    frames[name].append(frame)
                    last_frame_s = time.monotonic()
        events = []
        while (item := link.get_event(0.05)) is not None:
            events.append(item)
    finally:
        link.close()
    return frames, events, counts, start


def test_frames_follow_edges_with_matching_timestamps() -> None:
    with _rig() as rig:
        frames, events, counts, start = _run(rig, (0, 100_000), 1.5)
        mcu = rig.mcu
    assert counts.rs_edges >= 40 and len(frames["rs"]) == counts.rs_edges
    assert len(frames["gs"]) == counts.gs_edges
    assert [f.sequence for f in frames["rs"]] == list(range(len(frames["rs"])))
    # Each frame's host timestamp is its exposure start: edge + latency, within the jitter.
    stop_us = counts.stop_time_ticks / 10
    rs_truth = [t for t in rig.rs_camera.truth if t.exposure_start_us <= stop_us]  # not free
    for frame, truth in zip(frames["rs"], rs_truth, strict=True):
        assert truth.edge_time_us == pytest.approx(
            (start + truth.frame_index * PERIOD_TICKS) / 10,
            abs=1e-3,  # the tick, to 1 ns
        )
        expected_ns = mcu.host_ns_at(truth.edge_time_us + rig.config.rs.trigger_latency_us)
        assert abs(frame.host_time_ns - expected_ns) <= 21_000
        assert not frame.bad
    gs_slots = [t.slot for t in rig.gs_camera.truth]
    assert gs_slots[:6] == [0, 1, 0, 1, 0, 1]
    # Both cameras reported their exposure windows on the MCU's strobe inputs.
    strobes = [
        e.message
        for e in events
        if isinstance(e, EventRecord) and isinstance(e.message, StrobeEdge)
    ]
    assert {(s.input, s.rising) for s in strobes} == {(0, 1), (0, 0), (1, 1), (1, 0)}


def test_dropped_frames_leave_sequence_gaps() -> None:
    faults = {"drop_rate": 0.2, "seed": 3}
    with _rig(gs={"faults": faults}) as rig:
        frames, _, counts, _ = _run(rig, (50_000,), 1.5)
    truth = rig.gs_camera.truth
    dropped = sum(1 for t in truth if not t.delivered)
    assert dropped > 0
    assert len(frames["gs"]) == counts.gs_edges - dropped
    delivered = [t.sequence for t in truth if t.delivered]
    assert [f.sequence for f in frames["gs"]] == delivered  # gaps where frames were dropped


def test_gs_ignores_triggers_while_busy() -> None:
    # Two GS edges 2 ms apart: the sensor (4 ms minimum interval) takes only the first.
    with _rig() as rig:
        frames, _, counts, _ = _run(rig, (0, 20_000), 1.0)
    assert counts.gs_edges == 2 * counts.rs_edges
    assert len(frames["gs"]) == counts.rs_edges
    assert {t.slot for t in rig.gs_camera.truth} == {0}


def test_gs_takes_triggers_again_after_an_mcu_reset() -> None:
    # A reset restarts the MCU's clock: the GS sensor must not count the earlier time of the
    # new clock as "busy since the last trigger" (it then refused every trigger after it).
    with _rig() as rig:
        _run(rig, (0,), 0.5)
        taken_before = len(rig.gs_camera.truth)
        before_us = rig.gs_camera.truth[-1].edge_time_us
        boot_id = rig.mcu.boot_id
        rig.mcu.reset()
        deadline = time.monotonic() + 5.0
        while rig.mcu.boot_id == boot_id and time.monotonic() < deadline:
            time.sleep(0.01)
        frames, _, counts, _ = _run(rig, (0,), 0.5)
    taken_after = list(rig.gs_camera.truth)[taken_before:]
    assert all(t.edge_time_us < before_us for t in taken_after)  # the clock restarted
    assert counts.gs_edges >= 10 and len(frames["gs"]) == counts.gs_edges == len(taken_after)


def test_irregular_fsin_gives_bad_rs_frames() -> None:
    # Triggering at 25 fps a sensor configured for 30 fps: every frame after the first is bad.
    with _rig() as rig:
        frames, _, _, _ = _run(rig, (0,), 1.0, period=400_000)
    assert len(frames["rs"]) >= 15
    assert not frames["rs"][0].bad and all(f.bad for f in frames["rs"][1:])


def test_armed_without_triggers_raises_no_frames() -> None:
    with _rig() as rig:
        camera = rig.rs_camera
        camera.open()
        camera.configure(RS_CONFIG)
        camera.start()
        started = time.monotonic()
        with pytest.raises(NoFramesError, match="no frame for"):
            while time.monotonic() - started < 3.0:
                camera.get_frame(0.1)
        assert time.monotonic() - started < 2.5


def test_disconnect_and_reconnect() -> None:
    faults = {"disconnect_after_frames": 5, "reconnect_after_s": 0.5}
    with _rig(rs={"faults": faults}) as rig:
        link = open_link(rig.port)
        camera = rig.rs_camera
        camera.open()
        camera.configure(RS_CONFIG)
        camera.start()
        link.request(SetSchedule(PERIOD_TICKS, 1000, 1000, 0, 0, 0, 0, 0, (), ()))
        link.request(Arm())
        link.request(Start(0))
        seen, errors = [], []
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:
            try:
                if (frame := camera.get_frame(0.01)) is not None:
                    seen.append(frame.sequence)
            except DisconnectedError as error:
                errors.append(error)
                time.sleep(0.05)
        link.request(Stop())
        link.close()
    assert errors, "the camera never reported the disconnect"
    assert seen[:4] == [0, 1, 2, 3] and max(seen) > 10  # frames resumed after reconnecting


def test_configuration_refusals_name_the_value() -> None:
    with _rig() as rig:
        camera = rig.rs_camera
        with pytest.raises(ConfigurationRefusedError, match="1920x1080 is not"):
            camera.configure(dataclasses.replace(RS_CONFIG, width=1920, height=1080))
        with pytest.raises(ConfigurationRefusedError, match="snapshot is not supported"):
            camera.configure(dataclasses.replace(RS_CONFIG, trigger_mode=TriggerMode.SNAPSHOT))
        with pytest.raises(ConfigurationRefusedError, match="exposure 40000 us"):
            camera.configure(dataclasses.replace(RS_CONFIG, exposure_us=40_000.0))


def test_rs_frame_rows_follow_their_own_times() -> None:
    """The delivered RS frame equals the renderer's output at the edge's true times."""
    from rig.backends.sim.render import render_rs

    with _rig(rs={"noise_sigma_dn": 0.0}) as rig:
        frames, _, _, _ = _run(rig, (0,), 0.5)
        truth = rig.rs_camera.truth[3]
        expected = render_rs(
            rig.world.scene,
            rig.world.trajectory,
            rig.rs_camera.camera,
            truth.exposure_start_us,
            rig.config.rs.line_time_us,
            RS_CONFIG.exposure_us,
        )
        shifted = render_rs(
            rig.world.scene,
            rig.world.trajectory,
            rig.rs_camera.camera,
            truth.exposure_start_us + 3_000,
            rig.config.rs.line_time_us,
            RS_CONFIG.exposure_us,
        )
    image = frames["rs"][3].image
    assert np.array_equal(image, expected)
    assert np.abs(image.astype(int) - shifted).mean() > 1.0  # 3 ms later is visibly different


def test_faults_config_rejects_unknown_keys() -> None:
    with pytest.raises(ValueError, match="unknown key sim.gs.faults.drop_rat"):
        SimRigConfig.from_dict({"gs": {"faults": {"drop_rat": 0.1}}})
    assert CameraFaults().drop_rate == 0.0


def test_first_gs_frames_are_degraded_and_delayed_frames_keep_timestamps() -> None:
    overrides = {"degraded_first_frames": 3, "faults": {"delay_rate": 1.0, "delay_ms": 40.0}}
    with _rig(gs=overrides) as rig:
        frames, _, _, _ = _run(rig, (50_000,), 1.0)
        mcu = rig.mcu
    gs = frames["gs"]
    assert [f.bad for f in gs[:5]] == [True, True, True, False, False]
    # Every frame was held back 40 ms, yet its timestamp still says when it was exposed.
    truth = {t.sequence: t for t in rig.gs_camera.truth}
    for frame in gs:
        exposed_ns = mcu.host_ns_at(truth[frame.sequence].exposure_start_us)
        assert abs(frame.host_time_ns - exposed_ns) <= 21_000


def test_sim_backend_opens_through_the_registry_without_depthai() -> None:
    code = (
        "import sys\n"
        "from rig.backends.base import CameraBackend\n"
        "from rig.backends.registry import open_devices\n"
        "from rig.config_file import rig_config_from_dict\n"
        "devices = open_devices(rig_config_from_dict({'rig': {'backend': 'sim'}}))\n"
        "try:\n"
        "    info = devices.rs_camera.open()\n"
        "    ok = isinstance(devices.gs_camera, CameraBackend) and devices.mcu_port != ''\n"
        "finally:\n"
        "    devices.close()\n"
        "print(devices.backend, info.shutter.value, ok, 'depthai' in sys.modules)\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120
    )
    assert result.stdout.split() == ["sim", "rolling", "True", "False"]


def test_a_host_too_slow_to_render_loses_frames_only_in_its_queue_and_says_so() -> None:
    # The sensor exposes on every trigger; a renderer 4x too slow for 60 GS frames/s fills
    # the one-frame host queue, and each frame that finds it full comes as a notice.
    with _rig(gs={"host_queue_frames": 1}) as rig:
        render = rig.gs_camera._render

        def slow_render(*args):
            time.sleep(0.065)
            return render(*args)

        rig.gs_camera._render = slow_render
        frames, _, counts, _ = _run(rig, (0, 100_000), 1.5)
    gs = sorted(frames["gs"], key=lambda f: f.sequence)  # a notice comes before the renders
    lost = [f for f in gs if f.lost]
    assert len(gs) == counts.gs_edges  # every trigger: a frame, or a notice of its loss
    assert [f.sequence for f in gs] == list(range(counts.gs_edges))
    assert len(lost) == rig.gs_camera.host_behind_drops >= counts.gs_edges // 2
    assert {f.lost for f in lost} == {"host_behind"} and all(f.image.size == 0 for f in lost)
    assert all(f.image.shape == (400, 640) for f in gs if not f.lost)
    # Late or lost, each keeps the true exposure start of its trigger.
    for frame, truth in zip(gs, rig.gs_camera.truth, strict=True):
        expected_ns = rig.mcu.host_ns_at(truth.exposure_start_us)
        assert abs(frame.host_time_ns - expected_ns) <= 21_000


def _rs_frames_of_runs(rig: SimRig, runs: list[int], seconds: float) -> tuple[list, float]:
    """RS frames over runs of one schedule, each stopped with its flags; the last stop (us)."""
    link = open_link(rig.port)
    frames = []
    try:
        rig.rs_camera.open()
        rig.rs_camera.configure(RS_CONFIG)
        rig.rs_camera.start()
        schedule = SetSchedule(PERIOD_TICKS, 1000, 1000, 0, GsMode.PER_FRAME, 0, 0, 0, (), ())
        for stop_flags in runs:
            link.request(schedule)
            link.request(Arm())
            link.request(Start(0))
            deadline = time.monotonic() + seconds
            while time.monotonic() < deadline:
                if (frame := rig.rs_camera.get_frame(0.01)) is not None:
                    frames.append(frame)
            stop_us = link.request(Stop(stop_flags)).message.stop_time_ticks / 10
            time.sleep(0.3)  # the gap between runs
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline:
            if (frame := rig.rs_camera.get_frame(0.01)) is not None:
                frames.append(frame)
    finally:
        link.close()
    return frames, stop_us


def test_a_kept_rs_train_keeps_the_sensor_locked_across_runs() -> None:
    with _rig() as rig:
        frames, stop_us = _rs_frames_of_runs(rig, [StopFlags.KEEP_RS_TRAIN] * 3 + [0], 0.5)
        truth = [t for t in rig.rs_camera.truth if t.exposure_start_us <= stop_us]
    assert rig.rs_camera.relocks == 0
    assert not any(frame.bad for frame in frames)
    latency_us = rig.config.rs.trigger_latency_us
    assert [t.exposure_start_us - t.edge_time_us for t in truth] == pytest.approx(
        [latency_us] * len(truth)
    )
    assert len(truth) >= 3 * 0.5 * FPS
    # One train through the runs and the gaps between them: no gap, no phase jump.
    assert np.diff([t.exposure_start_us for t in truth]) == pytest.approx(PERIOD_TICKS / 10)


def test_a_stopped_rs_train_makes_the_sensor_free_run_then_relock() -> None:
    with _rig() as rig:
        frames, _ = _rs_frames_of_runs(rig, [0, 0], 0.6)
        truth = list(rig.rs_camera.truth)
    relock = rig.config.rs.relock_frames
    assert rig.rs_camera.relocks == 1
    assert sum(frame.bad for frame in frames) == relock  # the first frames of the second run
    latency_us = rig.config.rs.trigger_latency_us
    off = [t for t in truth if abs(t.exposure_start_us - t.edge_time_us - latency_us) > 1.0]
    assert len(off) == relock  # re-locking frames start off their edges
    own_period_us = (1 + SimWiringConfig().rs_free_run_period_error) * 1e6 / RS_CONFIG.fps
    intervals = np.diff([t.exposure_start_us for t in truth])
    assert np.sum(np.isclose(intervals, own_period_us, atol=1e-3)) >= 4  # free-run in the gap
