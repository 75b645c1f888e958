"""``rig doctor`` on the simulated rig: it passes on a healthy rig, names each wiring fault,
and names the host, not the wiring, when the host could not keep up.

The doctor looks for the LED by comparing lit and dark frames, so the rig stands still
(``sim.trajectory.kind=static``), as it would on the bench.
"""

from __future__ import annotations

import fcntl
import json
import os
import re
import struct
import subprocess
import sys
import termios
import threading

import pytest

from rig.backends.sim.cameras import SimGsConfig
from rig.daemon.doctor import LED_STEPS, PROBE_STEPS
from rig.engine.host_load import saturated
from rig.testing.cli import RIG, rig_env
from rig.testing.sim_rig import SimRig
from tests.support import ActivityWatch

# The simulator renders every frame however late a loaded host makes it (an unbounded host
# queue): no frame is lost, and the doctor waits for the backlog.
LOSSLESS = tuple(
    f"sim.{camera}.{key}=0"
    for camera in ("rs", "gs")
    for key in ("host_queue_frames", "host_queue_max_age_us")
)
# A still rig (the LED check compares lit and dark frames) with the mono simulated GS: probe A
# triggers the GS at twice the capture rate, which the colour GS renderer cannot do in real
# time on a 2-core machine (the GS is then late, not miswired).
STILL = ("sim.trajectory.kind=static", "sim.gs.colour=false", *LOSSLESS)
CHECKS = [
    "mcu", "rs_camera", "gs_camera", "rs_follows_fsin", "gs_follows_trigger",
    "lines_not_swapped", "strobes_wired", "led_in_view", "drops_and_throughput",
    "timing_calibration", "host_kept_up",
]  # fmt: skip
# The wiring diagnoses' fixes, each as the doctor words it.
WIRING_FIXES = (
    "check the FSIN wire", "the RS free-runs", "check the GS trigger wire", "check the wiring",
    "check the GS trigger wiring", "swap the two trigger wires", "wire each camera's STROBE",
)  # fmt: skip
BUSY_LOOP = [sys.executable, "-c", "while True: pass"]


def _doctor(rig: SimRig) -> tuple[int, dict]:
    result = rig.rig("doctor", "--json", timeout=180)
    assert result.stdout, result.stderr
    return result.returncode, json.loads(result.stdout)


def _failed(report: dict) -> dict[str, dict]:
    return {check["name"]: check for check in report["checks"] if not check["ok"]}


def _host_was_saturated(report: dict) -> bool:
    """Whether the doctor measured its host saturated during a probe (the test machine is
    shared: then a check may fail as the host's, ``[HOST]``, never as the wiring's)."""
    (host,) = [c["measured"] for c in report["checks"] if c["name"] == "host_kept_up"]
    return any(
        saturated(None if p["cpu_busy_percent"] is None else p["cpu_busy_percent"] / 100,
                  p["load_per_core"])
        for key, p in host.items() if key.startswith("probe_")
    )  # fmt: skip


def _rig_failures(report: dict) -> dict[str, dict]:
    """The failed checks, less those the doctor gave to a host it measured saturated."""
    failed = _failed(report)
    if not _host_was_saturated(report):
        return failed
    return {name: check for name, check in failed.items() if not check["host"]}


def test_doctor_passes_on_a_healthy_rig(sim_rig_factory) -> None:
    code, report = _doctor(sim_rig_factory(*STILL))
    assert [check["name"] for check in report["checks"]] == CHECKS
    assert _rig_failures(report) == {}
    if _host_was_saturated(report):  # what follows needs frames a loaded host held back
        return
    assert report["ok"] and code == 0
    by_name = {check["name"]: check for check in report["checks"]}
    # Its trigger train stopped, the RS free-runs on its own clock (not held against it).
    assert by_name["rs_follows_fsin"]["measured"]["frames_after_triggers_stopped"] >= 10
    measured = by_name["rs_follows_fsin"]["measured"]
    assert measured["changed_interval_us"] == pytest.approx(measured["changed_period_us"], rel=0.01)
    assert by_name["mcu"]["measured"]["clock_converged"]
    assert all(check["fix"] == "" for check in report["checks"])
    gs = by_name["gs_follows_trigger"]["measured"]
    # The simulated GS's true latency, seen through the clock model within its uncertainty.
    true_latency_us = SimGsConfig().trigger_latency_us
    assert abs(gs["latency_us"] - true_latency_us) <= -gs["plausible_latency_us"][0]


def _doctor_on_a_terminal(rig: SimRig) -> tuple[int, str, str]:
    """``rig doctor`` with its stderr on a terminal (a pty, 200 columns): exit status,
    stdout and everything the terminal got (the progress bar too)."""
    master, slave = os.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 50, 200, 0, 0))
    process = subprocess.Popen(
        [*RIG, "doctor", "--socket", str(rig.socket_path)],
        stdout=subprocess.PIPE, stderr=slave, text=True, env=rig_env(),
    )  # fmt: skip
    os.close(slave)
    terminal = bytearray()

    def read_terminal() -> None:
        while True:
            try:
                data = os.read(master, 4096)
            except OSError:  # the command closed the terminal
                return
            if not data:
                return
            terminal.extend(data)

    reader = threading.Thread(target=read_terminal, daemon=True)
    reader.start()
    try:
        stdout, _ = process.communicate(timeout=180)
    finally:
        if process.poll() is None:
            process.kill()
        reader.join(timeout=10)
        os.close(master)
    return process.returncode, stdout, terminal.decode(errors="replace")


def test_doctor_prints_a_checklist_and_its_progress(sim_rig_factory) -> None:
    rig = sim_rig_factory(*STILL, "sim.wiring.strobes_connected=false")
    with ActivityWatch(rig.socket_path) as watch:
        code, stdout, terminal = _doctor_on_a_terminal(rig)
    assert code == 1
    assert "[pass] mcu:" in stdout
    assert "[FAIL] strobes_wired:" in stdout
    assert "fix: RS: 0 exposure windows on strobe input 0" in stdout
    assert "{" not in stdout  # the figures as "name value", not JSON
    assert "probing the rig" in terminal
    steps = len(PROBE_STEPS) + len(LED_STEPS)
    # rig status shows the doctor's steps as they go, and the terminal a bar of them
    doctor = watch.of("rig doctor")
    assert {(activity["total"], activity["unit"]) for activity in doctor} == {(steps, "step")}
    done = [activity["done"] for activity in doctor]
    assert done == sorted(done) and len(set(done)) > 1, done
    assert {activity["step"] for activity in doctor} <= {*PROBE_STEPS, *LED_STEPS}
    assert re.search(rf"rig doctor: .* [1-{steps}]/{steps} steps .*probe", terminal), terminal


def test_measured_figures_read_as_names_and_values() -> None:
    from rig.cli.doctor import measured_text

    text = measured_text({"frames": 43, "host": {"cpu_busy": 0.5}, "latency_us": [-40, 40]})
    assert text == "frames 43, host.cpu_busy 0.5, latency_us -40/40"


@pytest.mark.parametrize(
    ("fault", "check", "fix"),
    [
        ("sim.wiring.rs_fsin_connected=false", "rs_follows_fsin", "the RS free-runs"),
        ("sim.wiring.gs_trigger_connected=false", "gs_follows_trigger", "no GS frames for"),
        ("sim.wiring.triggers_swapped=true", "lines_not_swapped", "the trigger lines are swapped"),
        ("sim.wiring.strobes_connected=false", "strobes_wired", "wire each camera's STROBE"),
        ("sim.scene.led.centre_m=[0.0, 0.0, -5.0]", "led_in_view", "the LED is not seen"),
    ],
)
def test_doctor_names_each_wiring_fault(sim_rig_factory, fault: str, check: str, fix: str) -> None:
    code, report = _doctor(sim_rig_factory(*STILL, fault))
    failed = _failed(report)
    assert code == 1 and not report["ok"]
    assert check in failed and fix in failed[check]["fix"]
    assert {"mcu", "rs_camera", "gs_camera"}.isdisjoint(failed)


def test_doctor_measures_a_latency_the_calibration_does_not_know(sim_rig_factory) -> None:
    rig = sim_rig_factory(*STILL, "sim.rs.trigger_latency_us=2060", calibration_overrides=())
    code, report = _doctor(rig)
    failed = _rig_failures(report)
    assert code == 1 and set(failed) == {"timing_calibration"}, failed
    measured = failed["timing_calibration"]["measured"]
    assert measured["rs"]["offset_us"] == pytest.approx(2000, abs=150)
    assert abs(measured["gs"]["offset_us"]) < 150
    assert "rig calibrate timing" in failed["timing_calibration"]["fix"]


def test_a_loaded_host_is_named_not_the_wiring(sim_rig_factory) -> None:
    """Two busy processes next to a healthy rig: every check passes or names the host.

    The rig runs as configs/sim.toml sets it up (the colour GS; a simulator that cannot render
    in time loses frames), so the loaded host may deliver fewer GS frames than GS edges: what
    the doctor called swapped trigger wires before it looked at the host.
    """
    rig = sim_rig_factory("sim.trajectory.kind=static")
    busy = [subprocess.Popen(BUSY_LOOP) for _ in range(2)]
    try:
        code, report = _doctor(rig)
    finally:
        for process in busy:
            process.kill()
            process.wait()
    failed = _failed(report)
    assert {name: c["fix"] for name, c in failed.items() if not c["host"]} == {}
    for check in failed.values():
        assert check["fix"].startswith("the host could not keep up"), check
        assert not any(fix in check["fix"] for fix in WIRING_FIXES), check
    assert (code == 0) == report["ok"] == (not failed)
    by_name = {check["name"]: check for check in report["checks"]}
    assert [check["name"] for check in report["checks"]] == CHECKS
    assert by_name["host_kept_up"]["ok"] == (not failed)  # it sums up the host's failures
    # The two busy loops keep (up to) two cores busy, and the doctor measured it.
    cores = len(os.sched_getaffinity(0))
    cpu_percent = by_name["host_kept_up"]["measured"]["probe_A"]["cpu_busy_percent"]
    assert cpu_percent >= 80 * min(1.0, 2 / cores)


# -- the analysis on synthetic probes ---------------------------------------------------------


def _frames(times_us: list[float], sequences: list[int] | None = None) -> list:
    """Frames at ``times_us`` numbered ``sequences`` (default: one after the other)."""
    import numpy as np

    from rig.backends.base import Frame
    from tests.test_pairing import SENSOR

    image = np.zeros((4, 4), np.uint8)
    numbers = range(len(times_us)) if sequences is None else sequences
    return [
        (t, Frame(image, i, 0, 0, 1000.0, SENSOR)) for i, t in zip(numbers, times_us, strict=True)
    ]


def _probe(rs_times_us: list[float], gs_times_us: list[float], period_us: float = 33_333.3):
    from firmware_protocol.messages import Channel
    from rig.daemon.doctor import Probe

    frames = _frames
    n = 30
    probe = Probe(period_us, 0.0, n * period_us)
    probe.edges[Channel.RS] = [f * period_us for f in range(n)]
    probe.edges[Channel.GS] = sorted(
        f * period_us + o for f in range(n) for o in (0.25 * period_us, 0.75 * period_us)
    )
    probe.frames = {"rs": frames(rs_times_us), "gs": frames(gs_times_us)}
    return probe


def test_lines_not_swapped_reads_the_rs_interval() -> None:
    from rig.daemon.doctor import gs_follows_trigger, lines_not_swapped

    period = 33_333.3
    healthy = _probe(
        [f * period + 60 for f in range(30)],
        [f * period / 2 + period / 4 + 25 for f in range(60)],
    )
    assert lines_not_swapped(healthy).ok and gs_follows_trigger(healthy, 0, 0.0).ok
    swapped = _probe(
        [f * period / 2 + period / 4 + 60 for f in range(60)], [f * period + 25 for f in range(30)]
    )
    check = lines_not_swapped(swapped)
    assert not check.ok and "the RS follows the GS line" in check.fix
    assert check.measured["rs_interval_us"] == pytest.approx(period / 2, abs=1)
    gs = gs_follows_trigger(swapped, 0, 0.0)
    assert not gs.ok and gs.measured["frames_per_edge"] == pytest.approx(0.5)


def test_a_free_running_rs_is_named_by_its_interval_at_a_changed_period() -> None:
    from rig.daemon.doctor import rs_follows_fsin

    period = 33_333.3
    free = [f * period * 1.003 + 5_000 for f in range(45)]  # 15 frames past the last edge
    changed = _probe([f * period * 1.003 for f in range(30)], [], period_us=period * 1.25)
    check = rs_follows_fsin(_probe(free, []), changed, 60.0)
    assert not check.ok and "the RS free-runs" in check.fix
    assert check.measured["frames_after_triggers_stopped"] >= 10


def test_frames_the_clock_could_not_place_are_named_not_called_missing() -> None:
    from rig.daemon.doctor import gs_follows_trigger, rs_follows_fsin

    probe = _probe([], [])
    probe.unplaced = {"rs": 44, "gs": 88}
    gs = gs_follows_trigger(probe, 0, 25.0)
    assert not gs.ok and "88 GS frames came but none could be placed" in gs.fix
    rs = rs_follows_fsin(probe, probe, 60.0)
    assert not rs.ok and "44 RS frames came but none could be placed" in rs.fix


def test_the_probe_waits_for_frames_a_loaded_host_delivers_late() -> None:
    """Frames exposed before the stop hold the probe open; a free-running RS's do not."""
    import numpy as np

    from rig.backends.base import Frame
    from rig.daemon.doctor import _collect_backlog
    from rig.engine.bus import CameraFrame, Topic
    from tests.test_pairing import SENSOR

    class Clock:  # host ns is device us x 1000
        def device_us_at(self, host_ns: int) -> float:
            return host_ns / 1000

    def frame(device_us: float) -> tuple[Topic, CameraFrame]:
        image = np.zeros((4, 4), np.uint8)
        return Topic.FRAME, CameraFrame(
            "gs", Frame(image, 0, 0, int(device_us * 1000), 1e3, SENSOR)
        )

    stop_us = 1_000_000.0
    late = [[frame(900_000.0)], [frame(950_000.0)], [], [frame(990_000.0)]]
    drains: list[float] = []

    def drain(timeout_s: float) -> list:
        drains.append(timeout_s)
        return late.pop(0) if late else []

    collected: list = []
    _collect_backlog(drain, collected, Clock(), stop_us)
    assert len(collected) == 2 and len(drains) == 3  # a quiet drain ends it
    free_running = [[frame(stop_us + 33_000 * i)] for i in range(1, 50)]
    collected = []
    _collect_backlog(lambda _s: free_running.pop(0), collected, Clock(), stop_us)
    assert len(collected) == 1 and len(free_running) == 48


# -- a host that could not keep up, against the wiring -----------------------------------------

PERIOD_US = 33_333.3
KEPT_GS_SLOTS = [k for k in range(60) if k % 7 in (0, 2, 4, 6)]  # 34 of probe A's 60 GS edges


def _gs_shortfall(*, sequence_gaps: bool):
    """A probe whose GS delivered 34 frames for 60 GS edges, each on its own GS edge.

    With ``sequence_gaps`` the frames keep the numbers of their slots (the others were lost on
    the way), else they are numbered one after the other (the sensor never made the others).
    As many GS frames as RS edges, give or take: the count alone looks like swapped lines.
    """
    gs_us = [k * PERIOD_US / 2 + PERIOD_US / 4 + 25 for k in KEPT_GS_SLOTS]
    probe = _probe([f * PERIOD_US + 60 for f in range(30)], gs_us)
    if sequence_gaps:
        probe.frames["gs"] = _frames(gs_us, KEPT_GS_SLOTS)
    return probe


def test_sequence_gaps_on_a_busy_host_name_the_host_not_the_wiring() -> None:
    from rig.daemon.doctor import (
        drops_and_throughput,
        gs_follows_trigger,
        host_kept_up,
        lines_not_swapped,
    )

    probe = _gs_shortfall(sequence_gaps=True)
    probe.host.cpu_busy_fraction = 0.97
    gs = gs_follows_trigger(probe, 0, 25.0)
    assert not gs.ok and gs.host
    assert gs.fix.startswith("the host could not keep up: 34 GS frames for 60 GS edges")
    assert "25 GS frames missing between sequence numbers" in gs.fix
    assert "CPU 97 % busy during the probe" in gs.fix and "re-run rig doctor" in gs.fix
    assert gs.measured["host"]["sequence_gaps"] == 25
    assert gs.measured["host"]["cpu_busy_percent"] == 97.0
    lines = lines_not_swapped(probe, 60.0, 25.0)
    assert not lines.ok and lines.host and "could not keep up" in lines.fix
    assert lines.measured["gs_frames_on_gs_rs_edges"] == [34, 0]
    drops = drops_and_throughput(probe)
    assert not drops.ok and drops.host and "USB3" not in drops.fix
    for check in (gs, lines, drops):
        assert not any(fix in check.fix for fix in WIRING_FIXES), check
    host = host_kept_up({"A": probe}, [gs, lines, drops])
    assert not host.ok and host.host
    assert "(gs_follows_trigger, lines_not_swapped, drops_and_throughput failed" in host.fix
    assert host.measured["probe_A"]["cpu_busy_percent"] == 97.0
    assert host.measured["probe_A"]["gs"]["sequence_gaps"] == 25


def test_the_same_shortfall_without_host_evidence_names_the_wiring() -> None:
    from rig.daemon.doctor import (
        drops_and_throughput,
        gs_follows_trigger,
        host_kept_up,
        lines_not_swapped,
    )

    probe = _gs_shortfall(sequence_gaps=False)  # no gaps, nothing late, nothing dropped
    probe.host.cpu_busy_fraction = 0.2
    gs = gs_follows_trigger(probe, 0, 25.0)
    assert not gs.ok and not gs.host and "not one per edge" in gs.fix
    assert "check the wiring" in gs.fix and "host" not in gs.measured
    lines = lines_not_swapped(probe, 60.0, 25.0)
    assert not lines.ok and not lines.host
    assert "the GS follows the RS line: swap the two trigger wires" in lines.fix
    drops = drops_and_throughput(probe)
    assert drops.ok
    host = host_kept_up({"A": probe}, [gs, lines, drops])
    assert host.ok and not host.host and host.measured["probe_A"]["cpu_busy_percent"] == 20.0


def test_sequence_gaps_on_an_idle_host_are_the_link_not_the_wiring() -> None:
    from rig.daemon.doctor import drops_and_throughput, gs_follows_trigger

    probe = _gs_shortfall(sequence_gaps=True)
    probe.host.cpu_busy_fraction = 0.2
    gs = gs_follows_trigger(probe, 0, 25.0)
    assert not gs.ok and not gs.host
    assert "lost on their way to the host, not at the trigger" in gs.fix
    assert not any(fix in gs.fix for fix in WIRING_FIXES)
    drops = drops_and_throughput(probe)
    assert not drops.ok and not drops.host and "use a USB3 port" in drops.fix


def test_frames_lost_in_the_host_queue_explain_a_shortfall() -> None:
    from rig.daemon.doctor import gs_follows_trigger, host_kept_up

    probe = _gs_shortfall(sequence_gaps=False)  # the queue dropped them before numbering
    probe.host.cpu_busy_fraction = 0.3
    probe.host.host_behind_drops["gs"] = 26
    gs = gs_follows_trigger(probe, 0, 25.0)
    assert not gs.ok and gs.host and "26 GS frames lost in the host's queue" in gs.fix
    assert gs.measured["host"]["host_queue_drops"] == 26
    probe.host.host_behind_drops["gs"] = 5  # 34 + 5 of 60: the queue does not explain it
    assert not gs_follows_trigger(probe, 0, 25.0).host
    quiet = host_kept_up({"A": _probe([], [])}, [])
    probe.host.host_behind_drops["gs"] = 2  # lost frames fail the host check on their own
    lost = host_kept_up({"A": probe}, [])
    assert quiet.ok and not lost.ok and lost.host and "2 GS frames lost" in lost.fix


def test_a_loaded_host_does_not_hide_a_wiring_fault() -> None:
    """Swapped lines, an unconnected GS trigger, a free-running RS: busy CPU, late frames and
    queue drops do not make them the host's, the frames themselves say it is the wiring."""
    from rig.daemon.doctor import gs_follows_trigger, lines_not_swapped, rs_follows_fsin

    def loaded(probe):
        host = probe.host
        host.cpu_busy_fraction = 1.0
        host.host_behind_drops = {"rs": 3, "gs": 3}
        host.received = {c: len(probe.frames[c]) for c in ("rs", "gs")}
        host.late = dict(host.received)  # every frame late
        return probe

    swapped = loaded(
        _probe([f * PERIOD_US / 2 + PERIOD_US / 4 + 60 for f in range(60)],
               [f * PERIOD_US + 25 for f in range(30)])
    )  # fmt: skip
    lines = lines_not_swapped(swapped, 60.0, 25.0)
    assert not lines.host and "the RS follows the GS line" in lines.fix
    gs = gs_follows_trigger(swapped, 0, 25.0)
    assert not gs.host and "not one per edge" in gs.fix
    assert lines.measured["gs_frames_on_gs_rs_edges"] == [0, 30]
    no_gs = loaded(_probe([f * PERIOD_US + 60 for f in range(30)], []))
    gs = gs_follows_trigger(no_gs, 0, 25.0)
    assert not gs.host and "no GS frames for 60 GS trigger edges" in gs.fix
    free = loaded(_probe([f * PERIOD_US * 1.003 + 5_000 for f in range(45)], []))
    changed = loaded(
        _probe([f * PERIOD_US * 1.003 for f in range(30)], [], period_us=PERIOD_US * 1.25)
    )
    rs = rs_follows_fsin(free, changed, 60.0)
    assert not rs.host and "the RS free-runs" in rs.fix


def test_the_host_meter_takes_queue_drops_over_the_probe(tmp_path) -> None:
    from types import SimpleNamespace

    from rig.daemon.doctor import HostMeter
    from rig.engine.host_load import busy_fraction, cpu_jiffies

    rs = SimpleNamespace(host_behind_drops=5)
    meter = HostMeter({"rs": rs, "gs": object()})  # the GS backend has no such counter (OAK)
    rs.host_behind_drops = 12
    load = meter.stop()
    assert load.host_behind_drops == {"rs": 7, "gs": 0}
    assert load.daemon_cpu_cores is not None and load.daemon_cpu_cores >= 0
    stat = tmp_path / "stat"
    stat.write_text("cpu  100 0 50 800 50 0 0 0 0 0\ncpu0 100 0 50 800 50 0 0 0 0 0\n")
    before = cpu_jiffies(str(stat))
    stat.write_text("cpu  400 0 100 900 100 0 0 0 0 0\n")
    assert before == (150, 1000) and busy_fraction(before, cpu_jiffies(str(stat))) == 0.7
    assert cpu_jiffies(str(tmp_path / "none")) is None and busy_fraction(None, before) is None


def test_the_probe_times_each_frame_from_its_exposure_end(monkeypatch) -> None:
    """A frame taken off the bus long after its exposure ended is late; a fresh one is not;
    the backend's queue drops count from the probe's start, and a lost-frame notice is a drop
    (the backend counted it too), not a frame."""
    import time
    from types import SimpleNamespace

    import numpy as np

    from rig.backends.base import Frame
    from rig.daemon import doctor
    from rig.engine.bus import CameraFrame, Topic
    from tests.test_pairing import SENSOR

    monkeypatch.setattr(doctor, "AFTER_STOP_S", 0.01)
    monkeypatch.setattr(doctor, "BACKLOG_QUIET_S", 0.01)
    gs_backend = SimpleNamespace(host_behind_drops=4)

    def frame(camera: str, exposed_ms_ago: float) -> tuple[Topic, CameraFrame]:
        host_ns = time.monotonic_ns() - int(exposed_ms_ago * 1e6)
        image = np.zeros((4, 4), np.uint8)
        return Topic.FRAME, CameraFrame(camera, Frame(image, 0, 0, host_ns, 1000.0, SENSOR))

    class Sync:  # the MCU clock is the host clock in microseconds
        info = SimpleNamespace(capabilities=SimpleNamespace(tick_hz=1_000_000))

        def run_schedule(self, _schedule) -> int:
            gs_backend.host_behind_drops += 3  # lost while the probe runs
            return time.monotonic_ns() // 1000

        def stop_rs_train(self) -> None:
            pass

        def device_us_at(self, host_ns: int) -> float:
            return host_ns / 1000

        def estimate(self):
            return SimpleNamespace(uncertainty_us=10.0)

    topic, notice = frame("gs", 50.0)
    notice.frame.lost = "host_behind"  # exposed, its pixels lost: a notice, not a frame
    lost = (Topic.LOST, notice)  # on the bus's topic for them
    # A 1 s period: frames exposed up to 0.5 s before the start are the probe's.
    queued = [[frame("rs", 20.0), frame("gs", 5.0), frame("gs", 600.0), lost]]
    subscription = SimpleNamespace(
        drain=lambda _timeout_s: queued.pop() if queued else [], close=lambda: None
    )
    timing = SimpleNamespace(rows_read_out=400, line_time_us=40.0)
    ports = SimpleNamespace(
        sync=Sync(),
        bus=SimpleNamespace(subscribe=lambda _topics: subscription),
        context=SimpleNamespace(calibration=SimpleNamespace(timing=timing)),
    )
    schedule = SimpleNamespace(rs_period_ticks=1_000_000)
    inputs = doctor.DoctorInputs(
        ports, doctor.StrobeTap(), {}, {}, "", backends={"rs": object(), "gs": gs_backend}
    )
    probe = doctor.run_probe(inputs, schedule, 0.02)
    host = probe.host
    assert host.received == {"rs": 1, "gs": 2} and host.late == {"rs": 0, "gs": 1}
    # The RS frame's exposure ended 2 ms after it started 20 ms ago (16 ms readout + 2 ms).
    assert host.max_delivery_lag_us["rs"] < 50_000
    assert 599_000 - 1_000 <= host.max_delivery_lag_us["gs"] < 700_000
    assert host.host_behind_drops == {"rs": 0, "gs": 3}  # the counter went from 4 to 7
    # The 600 ms old GS frame is an earlier run's; the notice is no frame.
    assert len(probe.frames["gs"]) == 1 and len(probe.frames["rs"]) == 1
    queued.append([lost])
    no_counter = doctor.DoctorInputs(ports, doctor.StrobeTap(), {}, {}, "", backends={})
    assert doctor.run_probe(no_counter, schedule, 0.02).host.host_behind_drops["gs"] == 1


def test_the_checklist_marks_the_host_apart_from_the_wiring(monkeypatch) -> None:
    import importlib

    from click.testing import CliRunner

    cli = importlib.import_module("rig.cli.doctor")  # the module (rig.cli.doctor is the command)
    checks = [
        {"name": "mcu", "ok": True, "measured": {}, "fix": "", "host": False},
        {
            "name": "gs_follows_trigger",
            "ok": False,
            "measured": {"frames": 34, "host": {"cpu_busy_percent": 97.0}},
            "fix": "the host could not keep up: 34 GS frames for 60 GS edges",
            "host": True,
        },
    ]
    monkeypatch.setattr(
        cli, "call_daemon_with_bar", lambda *_a, **_k: {"passed": False, "checks": checks}
    )
    result = CliRunner().invoke(cli.doctor, [])
    assert result.exit_code == 1
    assert "[pass] mcu:" in result.output and "[FAIL]" not in result.output
    assert "[HOST] gs_follows_trigger: frames 34, host.cpu_busy_percent 97.0" in result.output
    assert "fix: the host could not keep up" in result.output
    assert "no wiring fault found, but the host could not keep up" in result.output
    checks.append({"name": "strobes_wired", "ok": False, "measured": {}, "fix": "wire it"})
    result = CliRunner().invoke(cli.doctor, [])
    assert result.exit_code == 1 and "[FAIL] strobes_wired:" in result.output
    assert "some checks failed; 1 of them because the host could not keep up" in result.output
    assert "no wiring fault found" not in result.output
