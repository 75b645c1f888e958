"""``rig hardware check``: passes on a healthy simulated rig, names each wiring fault, writes a
report a lab can attach, measures the disk against the configured capture, and checks the
MCU alone on a simulated MCU's pty (``--port``).

The daemon tests run a short window (a few seconds of simulated capture) on a still rig
with the mono GS and an unbounded host queue (as the doctor tests do: a loaded 2-core host
then delivers every frame late instead of losing it).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from rig.backends.sim.cameras import SimGsConfig
from rig.cli import main
from rig.daemon.doctor import HostLoad
from rig.daemon.hardware_check import (
    DISK_MARGIN,
    JITTER_RMS_LIMIT_US,
    capture_write_rate,
    disk_write_check,
    interval_jitter,
    loopback_result,
    measure_disk_write,
    usb_result,
)
from rig.testing.cli import rig_sim_mcu, run_rig
from rig.testing.sim_rig import SimRig

STILL = (
    "sim.trajectory.kind=static",
    "sim.gs.colour=false",
    *(
        f"sim.{c}.{k}=0"
        for c in ("rs", "gs")
        for k in ("host_queue_frames", "host_queue_max_age_us")
    ),
)
WINDOW = ("--duration-s", "3")
CHECKS = [
    "mcu", "strobes_wired", "rs_fsin_lock", "rs_interval_jitter", "gs_snapshot_latency", "imu",
    "usb_round_trip", "disk_write_rate",
]  # fmt: skip
LOOPBACK_CHECKS = [("loopback_selftest" if c == "strobes_wired" else c) for c in CHECKS]
INJECTED = "<script>alert(1)</script>"


def _check(rig: SimRig, *args: str) -> tuple[int, dict]:
    result = rig.rig("hardware", "check", *WINDOW, "--json", *args, timeout=240)
    assert result.stdout, result.stderr
    return result.returncode, json.loads(result.stdout)


def _by_name(report: dict) -> dict[str, dict]:
    return {check["name"]: check for check in report["checks"]}


def _failed(report: dict) -> dict[str, dict]:
    return {c["name"]: c for c in report["checks"] if c["status"] == "fail"}


def test_a_healthy_rig_passes_and_the_report_escapes_what_it_shows(
    sim_rig_factory, tmp_path: Path
) -> None:
    rig = sim_rig_factory(*STILL, f'rig.name="{INJECTED}"')
    report_dir = tmp_path / "report"
    code, report = _check(rig, "--disk-mb", "8", "--report", str(report_dir))
    checks = _by_name(report)
    assert [c["name"] for c in report["checks"]] == CHECKS
    failed = _failed(report)
    # Every check passes; on a saturated host (two other simulated rigs on two cores) the
    # ping round trips may be slow, and the check then names the host, not the link.
    assert set(failed) <= {"usb_round_trip"} and all(c["host"] for c in failed.values()), failed
    assert code == int(bool(failed)) and report["ok"] == (not failed)
    assert not [n for n, c in checks.items() if c["status"] == "skip"]
    imu = checks["imu"]["measured"]  # the simulated board's IMU at its rate, nothing lost
    assert imu["name"] == "sim-imu" and imu["reports_lost"] == 0
    assert imu["gyro_rate_hz"] == pytest.approx(imu["gyro_rate_asked_hz"], rel=0.05)
    assert 0 < imu["timestamp_scatter_us"] < 10  # the simulated stamp jitter (5 us uniform)
    assert report["strobe_inputs"].startswith("camera strobes (strobes_wired)")
    # The figures are measured: the RS interval is the configured period, its jitter is the
    # simulated timestamp noise seen through the clock model; the GS latency is the
    # simulator's within the clock model's uncertainty.
    period_us = 1e6 / report["config"]["capture"]["fps"]
    jitter = checks["rs_interval_jitter"]["measured"]
    assert jitter["mean_interval_us"] == pytest.approx(period_us, rel=0.001)
    assert 0 < jitter["rms_us"] < JITTER_RMS_LIMIT_US
    uncertainty_us = checks["mcu"]["measured"]["clock_uncertainty_us"]
    gs = checks["gs_snapshot_latency"]["measured"]
    true_latency_us = SimGsConfig().trigger_latency_us
    assert abs(gs["latency_median_us"] - true_latency_us) <= uncertainty_us
    assert gs["frames"] == gs["edges"] > 60
    lock = checks["rs_fsin_lock"]["measured"]
    assert lock["frames_on_gs_line"] == 0 and lock["phase_spread_us"] < 2_000
    usb = checks["usb_round_trip"]["measured"]
    assert usb["answered"] == usb["pings"] == 200 and 0 < usb["median_us"] <= usb["p99_us"]
    disk = checks["disk_write_rate"]["measured"]
    assert disk["written_mb"] == 8 and disk["measured_mb_per_s"] > 0
    assert Path(disk["path"]) == rig.data_root and not list(rig.data_root.glob(".rig-*"))
    # What the capture needs, from the config: fps x (pairs per RS frame) x the two
    # 300x300 outputs (colour RS, mono GS), no raw frames.
    capture = report["config"]["capture"]
    needs = report["capture_write"]
    per_frame = len(capture["anchors"]) if needs["mode"] == "per_frame" else 1
    assert needs["bytes_per_s"] == capture["fps"] * per_frame * capture["output_size"] ** 2 * 4
    assert report["software"]["rsgs_rig"] and report["software"]["depthai"]
    assert report["mcu"]["firmware_version"] == checks["mcu"]["measured"]["firmware_version"]
    # The report: result.json is what --json printed; report.html shows it all, escaped.
    assert json.loads((report_dir / "result.json").read_text())["checks"] == report["checks"]
    page = (report_dir / "report.html").read_text()
    assert report["config"]["rig"]["name"] == INJECTED
    assert "<script" not in page.lower() and "&lt;script&gt;alert(1)&lt;/script&gt;" in page
    assert "http://" not in page and "https://" not in page and "<link" not in page
    for name in CHECKS:
        assert name in page

    # The same rig with --loopback: the strobe inputs carry the camera strobes, not
    # loopback wires, and the check says so (text output).
    result = rig.rig("hardware", "check", *WINDOW, "--disk-mb", "0", "--loopback", timeout=240)
    assert result.returncode == 1, result.stdout + result.stderr
    lines = result.stdout.splitlines()
    assert lines[1].startswith("strobe inputs: loopback self-test (loopback_selftest)")
    marks = {line.split(":")[0].split()[-1]: line.split()[0] for line in lines[2:-1] if ":" in line}
    marks = {name: mark for name, mark in marks.items() if name in LOOPBACK_CHECKS}
    assert set(marks) == set(LOOPBACK_CHECKS), result.stdout
    assert marks["loopback_selftest"] == "FAIL" and marks["disk_write_rate"] == "SKIP"
    assert "these are the camera strobes, not loopback wires" in result.stdout
    failing = {name for name, mark in marks.items() if mark == "FAIL"}
    # (on a saturated host the round trips may fail too, marked FAIL [HOST])
    assert failing - {"usb_round_trip"} == {"loopback_selftest"}, result.stdout
    assert "usb_round_trip" not in failing or "FAIL [HOST] usb_round_trip:" in result.stdout
    assert "loopback_selftest" in lines[-1] and lines[-1].endswith("failed")


@pytest.mark.parametrize(
    ("fault", "expected"),
    [
        (
            "sim.wiring.rs_fsin_connected=false",
            {"rs_fsin_lock": "the RS FSIN wire is not connected"},
        ),
        (
            "sim.wiring.gs_trigger_connected=false",
            {"gs_snapshot_latency": "check the GS trigger wire"},
        ),
        (
            "sim.wiring.triggers_swapped=true",
            {
                "rs_fsin_lock": "the trigger lines are swapped",
                "gs_snapshot_latency": "the trigger lines are swapped",
            },
        ),
        ("sim.wiring.strobes_connected=false", {"strobes_wired": "wire each camera's STROBE"}),
    ],
)
def test_each_wiring_fault_fails_its_check_with_the_fix(
    sim_rig_factory, fault: str, expected: dict[str, str]
) -> None:
    code, report = _check(sim_rig_factory(*STILL, fault), "--disk-mb", "0")
    failed = _failed(report)
    assert code == 1 and not report["ok"]
    for name, fix in expected.items():
        assert name in failed and fix in failed[name]["fix"], failed
        assert not failed[name]["host"]
    # Nothing else fails, unless the host could not keep up (and says so).
    others = {name: c["fix"] for name, c in failed.items() if name not in expected}
    assert all(c["host"] for n, c in failed.items() if n in others), others
    assert _by_name(report)["mcu"]["status"] == "pass"
    if "rs_fsin_lock" in expected and "swapped" not in fault:
        assert _by_name(report)["rs_interval_jitter"]["status"] == "skip"


def test_loopback_wires_on_the_strobe_inputs_pass_the_self_test(sim_rig_factory) -> None:
    rig = sim_rig_factory(
        *STILL, "sim.wiring.strobes_connected=false", "sim.mcu.strobe_loopback={rs=0,gs=1}"
    )
    code, report = _check(rig, "--disk-mb", "0", "--loopback")
    checks = _by_name(report)
    assert [c["name"] for c in report["checks"]] == LOOPBACK_CHECKS
    failed = _failed(report)
    assert set(failed) <= {"usb_round_trip"} and all(c["host"] for c in failed.values()), failed
    assert code == int(bool(failed))
    loopback = checks["loopback_selftest"]["measured"]
    rs_edges = checks["rs_fsin_lock"]["measured"]["rs_edges"]
    assert loopback["lines"]["rs"]["back"] == loopback["lines"]["rs"]["edges"] == rs_edges
    assert loopback["edges_unpaired"] == 0 and loopback["capture_delay_median_us"] < 5


# -- --port: the MCU alone on a simulated MCU's pty ------------------------------------------


def _port_check(port: str, *args: str) -> tuple[int, dict]:
    result = run_rig("hardware", "check", "--port", port, "--json", *args, timeout=120)
    assert result.stdout, result.stderr
    return result.returncode, json.loads(result.stdout)


def test_port_mode_checks_the_mcu_alone(tmp_path: Path) -> None:
    with rig_sim_mcu("--loopback", "rs=0", "--loopback", "gs=1") as port:
        code, report = _port_check(
            port, "--loopback", "--duration-s", "1", "--pings", "50", "--report", str(tmp_path)
        )
        idle_code, idle = _port_check(port, "--pings", "20")
    checks = _by_name(report)
    assert code == 0 and report["ok"] and report["mode"] == "port"
    assert [c["name"] for c in report["checks"]] == LOOPBACK_CHECKS
    assert {n for n, c in checks.items() if c["status"] == "pass"} == {
        "mcu", "loopback_selftest", "usb_round_trip",
    }  # fmt: skip
    assert checks["mcu"]["measured"]["firmware_version"] == report["mcu"]["firmware_version"]
    loopback = checks["loopback_selftest"]["measured"]
    assert loopback["edges_paired"] >= 40 and loopback["edges_unpaired"] == 0
    assert loopback["offset_error_max_us"] == pytest.approx(0, abs=1e-3)
    assert checks["usb_round_trip"]["measured"]["answered"] == 50
    assert report["config"] is None and (tmp_path / "report.html").exists()
    assert idle_code == 0 and _by_name(idle)["strobes_wired"]["status"] == "skip"
    assert _by_name(idle)["usb_round_trip"]["measured"]["answered"] == 20


def test_port_commands_stop_what_an_earlier_host_left_running() -> None:
    """A host that closed the port mid-run leaves the outputs going (the MCU cannot tell):
    the self-test and the port-mode check STOP first, and the MCU loads their schedules."""
    from firmware_protocol.link import open_link
    from firmware_protocol.messages import Arm, GsMode, SetSchedule, Start

    with rig_sim_mcu("--loopback", "rs=0", "--loopback", "gs=1") as port:
        earlier = open_link(port)
        period = earlier.info.capabilities.tick_hz // 30
        earlier.request(SetSchedule(period, 1000, 1000, 0, GsMode.PER_FRAME, 1, 0, 0, (0,), ()))
        earlier.request(Arm())
        earlier.request(Start(0))
        earlier.close()  # gone without a STOP: the run goes on
        selftest = run_rig("mcu", "selftest", "--port", port, "--duration-s", "0.5", "--json")
        code, report = _port_check(port, "--loopback", "--duration-s", "1", "--pings", "10")
    assert selftest.returncode == 0, selftest.stdout + selftest.stderr
    assert json.loads(selftest.stdout)["edges_paired"] > 0
    assert code == 0 and _by_name(report)["loopback_selftest"]["status"] == "pass", report


def test_port_mode_without_loopback_wires_names_them() -> None:
    with rig_sim_mcu() as port:
        code, report = _port_check(port, "--loopback", "--duration-s", "1", "--pings", "10")
    failed = _failed(report)
    assert code == 1 and set(failed) == {"loopback_selftest"}
    assert "no trigger edge came back" in failed["loopback_selftest"]["fix"]
    assert failed["loopback_selftest"]["measured"]["lines"]["gs"]["back"] == 0


def test_a_port_that_does_not_answer_fails_the_mcu_check(tmp_path: Path) -> None:
    code, report = _port_check(str(tmp_path / "no-such-port"), "--pings", "1")
    assert code == 1 and set(_failed(report)) == {"mcu"}
    assert "cannot open serial port" in _by_name(report)["mcu"]["fix"]


@pytest.mark.parametrize(
    "args",
    [
        ("--port", "/dev/null", "--socket", "/tmp/x.sock"),
        ("--loopback", "--rs-input", "1", "--gs-input", "1"),
        ("--duration-s", "0"),
    ],
)
def test_usage_errors_exit_2(args: tuple[str, ...]) -> None:
    result = CliRunner().invoke(main, ["hardware", "check", *args])
    assert result.exit_code == 2, result.output


# -- the analysis ------------------------------------------------------------------------------


def test_the_disk_check_against_a_measured_rate(tmp_path: Path) -> None:
    measured = measure_disk_write(tmp_path, 4, chunk_bytes=1 << 20)
    assert measured.bytes_written == 4_000_000 and measured.seconds > 0 and not measured.error
    assert list(tmp_path.iterdir()) == []  # the temporary file is gone
    needs = capture_write_rate(
        fps=30.0, pairs_per_frame=3, output_size=300, gs_channels=1, raw=True,
        rs_size=(640, 400), gs_size=(640, 400),
    )  # fmt: skip
    # 3 pairs of a colour and a mono 300x300 output, the raw colour RS once, 3 raw mono GS.
    frame_bytes = 3 * 300 * 300 * (3 + 1) + 640 * 400 * 3 + 3 * 640 * 400
    assert needs["bytes_per_frame"] == frame_bytes and needs["bytes_per_s"] == 30 * frame_bytes
    rate = measured.mb_per_s * 1e6  # bytes per second, as measured

    def needs_at(fraction: float) -> dict:
        """The capture's needs at ``fraction`` of what the disk wrote, margin included."""
        fps = fraction * rate / DISK_MARGIN / frame_bytes
        return {**needs, "fps": fps, "bytes_per_s": fps * frame_bytes}

    fast = disk_write_check(measured, needs_at(0.9))
    slow = disk_write_check(measured, needs_at(1.1))
    assert fast.status == "pass" and not fast.fix
    assert slow.status == "fail" and "record to a faster disk" in slow.fix
    assert slow.measured["required_mb_per_s"] == pytest.approx(1.1 * measured.mb_per_s, rel=0.01)
    full = measure_disk_write(tmp_path, 10**12)
    assert full.error and disk_write_check(full, needs).status == "fail"
    assert "free space" in disk_write_check(full, needs).fix


def _frames(times_us: list[float], sequences: list[int] | None = None) -> list:
    """Frames (no pixels) at ``times_us`` numbered ``sequences`` (default: one after another)."""
    from calibration.timing_model import ReadoutDirection
    from rig.backends.base import Frame, SensorInfo, ShutterType

    sensor = SensorInfo("test", ShutterType.ROLLING, 4, 4, 4, ReadoutDirection.TOP_DOWN, False)
    numbers = range(len(times_us)) if sequences is None else sequences
    return [
        (t, Frame(np.zeros((0, 0), np.uint8), i, 0, 0, 1000.0, sensor))
        for i, t in zip(numbers, times_us, strict=True)
    ]


def test_interval_jitter_against_the_trigger_period() -> None:
    period, d = 33_333.3, 40.0
    times = [i * period + (d if i % 2 else 0.0) for i in range(20)]  # intervals P +- d
    figures = interval_jitter(_frames(times), period)
    assert figures["rms_us"] == pytest.approx(d, abs=0.01)
    assert figures["peak_to_peak_us"] == pytest.approx(2 * d, abs=0.01)
    gapped = interval_jitter(_frames(times[::2], list(range(0, 20, 2))), period)
    assert gapped["rms_us"] == pytest.approx(0.0, abs=0.01)  # per sequence step


def test_loopback_analysis_tells_loopback_wires_from_camera_strobes() -> None:
    from firmware_protocol.messages import Channel, StrobeEdge, TriggerEdge

    tick_hz, period, offset = 1_000_000, 33_333, 8_333
    triggers = [
        TriggerEdge(channel, 0, 0, i, i, i * period + (offset if channel == Channel.GS else 0))
        for i in range(30)
        for channel in (Channel.RS, Channel.GS)
    ]

    wiring = {Channel.RS: 0, Channel.GS: 1}

    def strobes(delay: int, lines: tuple[int, ...]) -> list[StrobeEdge]:
        return [
            StrobeEdge(wiring[t.channel], 1, 0, i, t.device_time_ticks + delay)
            for i, t in enumerate(triggers)
            if t.channel in lines
        ]

    wires = loopback_result(triggers, strobes(0, (0, 1)), wiring, tick_hz, (offset,))
    camera = loopback_result(triggers, strobes(40, (0, 1)), wiring, tick_hz, (offset,))
    rs_only = loopback_result(triggers, strobes(0, (0,)), wiring, tick_hz, (offset,))
    assert wires.status == "pass" and wires.measured["edges_paired"] == 60
    assert camera.status == "fail" and "camera strobes" in camera.fix
    assert rs_only.status == "fail" and "GS line: 0 of 30 edges came back" in rs_only.fix


def test_slow_pings_on_a_saturated_host_are_the_hosts() -> None:
    slow = [30_000.0] * 10
    busy = HostLoad(cpu_busy_fraction=0.97)
    idle = HostLoad(cpu_busy_fraction=0.1)
    assert usb_result(slow, 0, host=busy).host and not usb_result(slow, 0, host=idle).host
    assert usb_result(slow, 0, host=idle).status == "fail"
    lost = usb_result([500.0] * 9, 1, "timeout", host=busy)
    assert lost.status == "fail" and not lost.host and "lost" in lost.fix


def test_the_page_escapes_every_string() -> None:
    from rig.cli.hardware import render_html

    report = {
        "ok": False,
        "counts": {"pass": 0, "fail": 1, "skip": 0},
        "mode": "daemon",
        "target": f"/tmp/{INJECTED}.sock",
        "strobe_inputs": INJECTED,
        "started_utc": "2026-01-01T00:00:00+00:00",
        "finished_utc": "2026-01-01T00:00:01+00:00",
        "options": {"duration_s": 1.0},
        "software": {"host": INJECTED, "depthai": INJECTED},
        "backend": INJECTED,
        "calibration_id": INJECTED,
        "mcu": {"firmware_version": INJECTED},
        "window": {"note": INJECTED},
        "capture_write": {"note": INJECTED},
        "data_root": f"/data/{INJECTED}",
        "config": {"rig": {"data_root": f"/data/{INJECTED}"}},
        "checks": [
            {
                "name": INJECTED, "status": "fail", "ok": False, "summary": INJECTED,
                "measured": {INJECTED: INJECTED}, "fix": INJECTED, "host": False,
            }
        ],
    }  # fmt: skip
    page = render_html(report)
    assert "<script" not in page.lower()
    assert page.count("&lt;script&gt;alert(1)&lt;/script&gt;") >= 12


def test_the_imu_check_names_lost_reports_and_a_board_without_one() -> None:
    from rig.backends.imu import ImuBatch, ImuInfo
    from rig.daemon.hardware_check import imu_result

    info = ImuInfo("BNO086", 400.0, 250.0, 2.4e-4, 1.2e-3, 2e-5, 3e-4)

    def batch(sequence: int) -> ImuBatch:
        times = sequence * 20_000_000 + 2_500_000 * np.arange(8, dtype=np.int64)  # 400 Hz
        return ImuBatch(sequence, times, np.zeros((8, 3)), times[:5], np.zeros((5, 3)))

    whole = imu_result(info, "", [batch(i) for i in range(1, 51)])
    assert whole.status == "pass" and whole.measured["timestamp_scatter_us"] == 0.0
    assert whole.measured["gyro_rate_hz"] == pytest.approx(400.0, rel=0.02)
    gaps = imu_result(info, "", [batch(i) for i in range(1, 51) if i % 10])
    assert gaps.status == "fail" and gaps.measured["reports_lost"] == 4 and "USB" in gaps.fix
    absent = imu_result(None, "DD2090 has no IMU", [])
    assert absent.status == "skip" and absent.summary == "no IMU: DD2090 has no IMU"
