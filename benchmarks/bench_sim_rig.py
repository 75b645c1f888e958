"""Does the simulated rig keep up with its own frame rate on this machine?

Runs the simulated MCU and both simulated cameras at 30 fps with three GS triggers per
RS frame (the busiest schedule the default GS accepts) for a few seconds and prints the
delivered frame rates against the commanded ones (the baseline, from the same run), the
frames the host queue lost (``host_behind``), the latency from exposure start to delivery
(exposure, readout, render and queueing) and the CPU the whole rig used (cores: CPU
seconds of this process per wall second; the target is 0.5). ``--colour-gs`` runs the
colour GS of configs/sim.toml instead of the simulator's default mono one.
"""

from __future__ import annotations

import statistics
import sys
import time

from firmware_protocol.link import open_link
from firmware_protocol.messages import Arm, GsMode, SetSchedule, Start, Stop
from rig.backends.base import CameraConfig, TriggerMode
from rig.backends.sim.rig import SimRig, SimRigConfig

FPS = 30.0
DURATION_S = 5.0
GS_OFFSETS_TICKS = (0, 100_000, 200_000)  # 0, 10 and 20 ms after the RS edge


def main() -> None:
    """Run the rig for DURATION_S and print rates and latency."""
    colour = "--colour-gs" in sys.argv
    config = SimRigConfig.from_dict({"trajectory": {"kind": "handheld"}, "gs": {"colour": colour}})
    with SimRig(config) as rig:
        link = open_link(rig.port)
        rs, gs = rig.rs_camera, rig.gs_camera
        for camera, mode, exposure in (
            (rs, TriggerMode.CONTINUOUS_SYNC, 2000.0),
            (gs, TriggerMode.SNAPSHOT, 1000.0),
        ):
            camera.open()
            camera.configure(CameraConfig(640, 400, FPS, exposure, trigger_mode=mode))
            camera.start()
        period = round(10_000_000 / FPS)
        link.request(
            SetSchedule(period, 1000, 1000, 0, GsMode.PER_FRAME, 3, 0, 0, GS_OFFSETS_TICKS, ())
        )
        link.request(Arm())
        link.request(Start(0))
        counts = {"rs": 0, "gs": 0}
        lost = {"rs": 0, "gs": 0}
        latencies_ms = []
        started = time.monotonic()
        cpu_started = time.process_time()
        while time.monotonic() - started < DURATION_S:
            for name, camera in (("rs", rs), ("gs", gs)):
                frame = camera.get_frame(0.002)
                if frame is not None and frame.lost:
                    lost[name] += 1
                elif frame is not None:
                    counts[name] += 1
                    latencies_ms.append((time.monotonic_ns() - frame.host_time_ns) / 1e6)
        edges = link.request(Stop()).message
        link.close()
    elapsed = time.monotonic() - started
    cpu_cores = (time.process_time() - cpu_started) / elapsed
    print(f"sim_rig_configured_rs_fps: {FPS:.1f} frames/s")
    print(f"sim_rig_commanded_rs_fps: {edges.rs_edges / elapsed:.1f} frames/s")
    print(f"sim_rig_delivered_rs_fps: {counts['rs'] / elapsed:.1f} frames/s")
    print(f"sim_rig_commanded_gs_fps: {edges.gs_edges / elapsed:.1f} frames/s")
    print(f"sim_rig_delivered_gs_fps: {counts['gs'] / elapsed:.1f} frames/s")
    print(f"sim_rig_host_behind_rs: {lost['rs']} frames")
    print(f"sim_rig_host_behind_gs: {lost['gs']} frames")
    print(f"sim_rig_cpu_cores: {cpu_cores:.2f} cores")
    print(f"sim_rig_latency_ms_median: {statistics.median(latencies_ms):.1f} ms")
    print(f"sim_rig_latency_ms_max: {max(latencies_ms):.1f} ms")


if __name__ == "__main__":
    main()
