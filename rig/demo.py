"""`make demo`: drive the simulated sync MCU through the real protocol and report.

Starts the simulated MCU on a pseudo-terminal with a noisy USB link and clock drift,
handshakes, fits the clock model, runs a three-anchor trigger schedule for two seconds,
and writes what it saw (device info, clock fit, every trigger event) to a JSON file
under ``data/demo/``. Later issues grow this into a full capture session.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from firmware_protocol.clock import ClockModel
from firmware_protocol.link import EventRecord, open_link
from firmware_protocol.messages import Arm, Channel, GsMode, SetSchedule, Start, Stop, TriggerEdge
from rig.sim.mcu import SimMcu, SimMcuConfig

OUT_DIR = Path(__file__).resolve().parent.parent / "data" / "demo"
FPS = 30.0
ANCHOR_DELAYS_US = (0.0, 5_000.0, 10_000.0)  # GS delays for three anchors per RS frame


def main() -> None:
    """Run the demo and print where its result is."""
    config = SimMcuConfig(corrupt_rate=0.01, drift_ppm=150.0, seed=7)
    with SimMcu(config) as sim:
        print(f"simulated MCU on {sim.port} (1 % of bytes corrupted, 150 ppm drift)")
        link = open_link(sim.port)
        try:
            info = link.info
            print(
                f"handshake: protocol {info.protocol_version}, firmware "
                f"{info.firmware_version}, boot id {info.boot_id:08x}"
            )
            clock = ClockModel(info.capabilities.tick_hz)
            started = time.monotonic()
            while not clock.estimate().converged and time.monotonic() - started < 5.0:
                sample = link.ping()
                clock.add_sample(sample.host_send_ns, sample.host_recv_ns, sample.device_ticks)
                time.sleep(0.02)
            estimate = clock.estimate()
            truth_error = abs(estimate.offset_us - sim.true_offset_us(time.monotonic_ns()))
            print(
                f"clock: {estimate.reason} after {estimate.n_samples} pings, drift "
                f"{estimate.drift_ppm:.1f} ppm, uncertainty {estimate.uncertainty_us:.1f} us "
                f"(true error {truth_error:.1f} us)"
            )
            ticks_per_us = info.capabilities.tick_hz / 1e6
            offsets = tuple(round(d * ticks_per_us) for d in ANCHOR_DELAYS_US)
            schedule = SetSchedule(
                round(1e6 / FPS * ticks_per_us),
                round(100 * ticks_per_us),
                round(100 * ticks_per_us),
                0,
                GsMode.PER_FRAME,
                len(offsets),
                0,
                0,
                offsets,
                (),
            )
            link.request(schedule)
            link.request(Arm())
            link.request(Start(0))
            time.sleep(2.0)
            counts = link.request(Stop()).message
            time.sleep(0.2)
            events = []
            while (item := link.get_event(0.05)) is not None:
                if isinstance(item, EventRecord) and isinstance(item.message, TriggerEdge):
                    events.append(item.message.fields_dict())
            stats = link.stats
        finally:
            link.close()
    rs = sum(1 for e in events if e["channel"] == Channel.RS)
    gs = len(events) - rs
    print(
        f"schedule: {counts.rs_edges} RS and {counts.gs_edges} GS edges produced; "
        f"{rs} RS and {gs} GS edge events received, {stats.events_lost} lost, "
        f"{stats.retransmits} command retransmits"
    )
    OUT_DIR.mkdir(parents=True, exist_ok=True)
    out = OUT_DIR / "mcu_demo.json"
    out.write_text(
        json.dumps(
            {
                "device": info.as_dict(),
                "clock": estimate.as_dict(),
                "edges_produced": counts.fields_dict(),
                "link": stats.__dict__,
                "trigger_events": events,
            },
            indent=1,
            default=float,
        )
    )
    print(f"result: {out}")


if __name__ == "__main__":
    main()
