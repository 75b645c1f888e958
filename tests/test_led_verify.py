"""The LED verification sees the GS side: a calibration whose GS latency is off fails it.

The verification (``verify_timing``, also run after every LED sweep) fires a short LED pulse
centred on the predicted start and end of the GS exposure window: a wrong GS latency moves
the true window under the pulse, and the GS frame's brightness, against that of a pulse
fully inside the window, shows by how much. The RS band alone cannot: the anchor delay
subtracts exactly the GS latency that the mid-exposure pulse adds back.
"""

from __future__ import annotations

from rig.daemon.control import request

PANEL = [  # a static rig looking at an LED diffuser panel that fills both views
    "sim.trajectory.kind=static",
    "sim.scene.led.centre_m=[0.0, 0.0, 1.0]",
    "sim.scene.led.radius_m=3.0",
]
TRUE_GS_LATENCY_US = 41.0


def _verify(sim_rig_factory, calibration_gs_latency_us: float) -> dict:
    truth = [*PANEL, f"sim.gs.trigger_latency_us={TRUE_GS_LATENCY_US}"]
    calibration = [*PANEL, f"sim.gs.trigger_latency_us={calibration_gs_latency_us}"]
    rig = sim_rig_factory(*truth, calibration_overrides=tuple(calibration))
    return request(rig.socket_path, "verify_timing", timeout_s=120.0, pulse_us=200.0)


def test_right_gs_latency_passes(sim_rig_factory) -> None:
    reply = _verify(sim_rig_factory, TRUE_GS_LATENCY_US)
    assert reply["verify_gs_ok"] is True
    assert abs(reply["verify_gs_latency_error_us"]) < 4.0
    assert abs(reply["verify_gs_exposure_error_us"]) < 4.0
    assert abs(reply["verify_measured_row"] - reply["verify_anchor_row"]) < 0.5
    assert reply["verify_gs_plateau_dn"] > 10.0


def test_gs_latency_wrong_by_20_us_fails(sim_rig_factory) -> None:
    reply = _verify(sim_rig_factory, TRUE_GS_LATENCY_US + 20.0)
    assert reply["verify_gs_ok"] is False
    # The calibration puts the window 20 us later than it is: the start pulse sees 60 %.
    assert abs(reply["verify_gs_latency_error_us"] - 20.0) < 4.0
    assert abs(reply["verify_gs_start_fraction"] - 0.6) < 0.02
    # The RS band is where it should be: only the GS measurement catches this.
    assert abs(reply["verify_measured_row"] - reply["verify_anchor_row"]) < 0.5
