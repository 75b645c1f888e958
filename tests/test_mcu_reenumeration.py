"""The MCU re-enumerates on reset: the daemon finds it again, re-handshakes and resumes."""

from __future__ import annotations

import itertools
import json
from types import SimpleNamespace

from capture_sessions.export.layouts import export_sessions
from rig.daemon.sync import usb_port_finder
from rig.testing.cli import run_rig
from tests.test_daemon_e2e import STAMPS, _check_against_stamps, _events, _pairs
from tests.test_export import _index, check_anchor_rates


def _ports(*ports: tuple[str, str | None, int | None, int | None]):
    return [SimpleNamespace(device=d, serial_number=s, vid=v, pid=p) for d, s, v, p in ports]


def test_usb_port_finder_follows_the_serial_number(monkeypatch) -> None:
    import serial.tools.list_ports as list_ports

    listing = _ports(("/dev/ttyACM0", "E6614C", 0x2E8A, 0x000A), ("/dev/ttyS0", None, None, None))
    monkeypatch.setattr(list_ports, "comports", lambda: listing)
    find = usb_port_finder("/dev/ttyACM0")
    listing[:] = _ports(("/dev/ttyS0", None, None, None))  # unplugged
    assert find() is None
    listing[:] = _ports(
        ("/dev/ttyACM1", "OTHER", 0x2E8A, 0x000A), ("/dev/ttyACM2", "E6614C", 0x2E8A, 0x000A)
    )
    assert find() == "/dev/ttyACM2"


def test_usb_port_finder_without_serial_number_uses_a_unique_vid_pid(monkeypatch) -> None:
    import serial.tools.list_ports as list_ports

    listing = _ports(("/dev/ttyUSB0", None, 0x1A86, 0x7523))
    monkeypatch.setattr(list_ports, "comports", lambda: listing)
    find = usb_port_finder("/dev/ttyUSB0")
    listing[:] = _ports(("/dev/ttyUSB3", None, 0x1A86, 0x7523))
    assert find() == "/dev/ttyUSB3"
    listing[:] = _ports(
        ("/dev/ttyUSB3", None, 0x1A86, 0x7523), ("/dev/ttyUSB4", None, 0x1A86, 0x7523)
    )
    assert find() is None  # two candidates: not guessed
    assert usb_port_finder("/dev/pts/7")() == "/dev/pts/7"  # not a USB port: where it was


def test_session_survives_the_mcu_reenumerating(sim_rig_factory, tmp_path) -> None:
    rig = sim_rig_factory(*STAMPS, "sim.mcu.reset_after_s=4.0", "sim.mcu.reenumerate_on_reset=true")
    port_before = json.loads(rig.rig("status", "--json").stdout)["mcu"]["port"]
    # At most about 110 pairs fit before the reset (4 s after the MCU started at 30 fps):
    # 150 pairs hold some after it, however slowly a loaded host resumes.
    session_dir = rig.record("--scene", "reenumerate", "--pairs", "150")
    port_after = json.loads(rig.rig("status", "--json").stdout)["mcu"]["port"]
    assert port_after != port_before
    events = _events(session_dir)
    kinds = [e["kind"] for e in events]
    assert "pause" in kinds and "resume" in kinds, kinds
    pause = next(e for e in events if e["kind"] == "pause")
    assert "mcu reset" in pause["reason"]
    boots = {e["boot_id"] for e in events if e["kind"] == "schedule_started"}
    assert len(boots) == 2  # the schedule ran before and after the reset
    records = _pairs(session_dir)
    times_us = [r["rs_trigger_time_us"] for r in records]
    # Pairs after the reset too: the new boot's clock restarted, so its trigger times are lower.
    assert any(later < earlier for earlier, later in itertools.pairwise(times_us)), times_us
    segments = [e for e in events if e["kind"] == "segment_end"]
    session = json.loads((session_dir / "session.json").read_text())
    drops = session["stop"]["drops_by_reason"]
    # Every slot of every RS trigger is exactly one pair, one drop or not needed.
    not_needed = session["stop"]["slots_not_needed"]
    assert sum(s["slot_results"] for s in segments) == len(records) + sum(drops.values()) + (
        not_needed
    )
    _check_against_stamps(session_dir, records)
    assert run_rig("session", "verify", str(session_dir)).returncode == 0
    # The export gives each pair the angular velocity of its own clock epoch's IMU samples
    # (before the reset and after it), and each image sequence one epoch's.
    export_sessions([session_dir], "bsrsc", tmp_path / "export")
    rows = _index(tmp_path / "export")
    covered = [r for r in rows if "imu_gyro_anchor_rad_s" in r]
    reset_pair = next(b["pair_index"] for a, b in itertools.pairwise(records)
                      if b["rs_trigger_time_us"] < a["rs_trigger_time_us"] - 1e6)  # fmt: skip
    assert {r["pair_index"] >= reset_pair for r in covered} == {False, True}
    assert len(covered) >= 0.8 * len(rows)
    check_anchor_rates(session_dir, covered)
