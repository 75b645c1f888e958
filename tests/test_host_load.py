"""The host's load as the checks read it: saturated by CPU share or by load average, and a
session whose RS camera is silent blaming the host only when the host was saturated."""

from __future__ import annotations

from rig.engine.host_load import CpuMeter, saturated
from rig.engine.session import FIRST_FRAMES_TIMEOUT_BUSY_S, no_rs_frames_reason


def test_a_host_is_saturated_by_its_cpu_share_or_its_load_average() -> None:
    assert saturated(0.95, 0.4)  # the CPU over the measurement
    assert saturated(0.6, 3.0)  # a lull in the measurement of an oversubscribed host
    assert not saturated(0.6, 1.2) and not saturated(None, None)
    assert saturated(None, 2.0) and not saturated(None, 0.9)


def test_the_meter_reads_this_hosts_cpu() -> None:
    busy = CpuMeter().busy_fraction()
    assert busy is None or 0.0 <= busy <= 1.0


def test_a_silent_rs_camera_on_an_idle_host_is_the_wiring_after_3_s() -> None:
    assert no_rs_frames_reason(2.5, 0.2, 0.3) == ""
    reason = no_rs_frames_reason(3.5, 0.2, 0.3)
    assert reason.startswith("armed but no RS frames for 3 s: check the RS trigger wiring")
    assert "host" not in reason


def test_a_silent_rs_camera_on_a_saturated_host_waits_and_names_the_host() -> None:
    assert no_rs_frames_reason(10.0, 0.99, 0.5) == ""  # its frames may only be late
    reason = no_rs_frames_reason(FIRST_FRAMES_TIMEOUT_BUSY_S + 0.5, 0.99, 0.5)
    assert "while the host was saturated (its CPU 99 % busy)" in reason
    assert "close what loads it" in reason and "check the RS trigger wiring" in reason
    by_load = no_rs_frames_reason(FIRST_FRAMES_TIMEOUT_BUSY_S + 0.5, None, 4.0)
    assert "load average 4 per core" in by_load
