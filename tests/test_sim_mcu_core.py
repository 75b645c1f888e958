"""The simulated MCU runs the firmware's own core: both engines, the PIO model, loopback."""

from __future__ import annotations

import json
import sys
import time

import pytest

from firmware_protocol.link import EventRecord, open_link
from firmware_protocol.messages import (
    Arm,
    Channel,
    GsMode,
    SetSchedule,
    Start,
    Stop,
    StrobeEdge,
    TriggerEdge,
)
from firmware_protocol.selftest import analyse_loopback
from rig.backends.sim.mcu import EdgeOnLine, SimMcu, SimMcuConfig
from rig.backends.sim.mcu_core import VM_PACKAGE, load_core_modules
from rig.testing.cli import rig_sim_mcu, run_rig


def _engine(name: str) -> str:
    if name == "micropython" and not VM_PACKAGE.is_dir():
        pytest.skip("MicroPython VM missing: run `make micropython-vm`")
    return name


@pytest.fixture(params=["cpython", "micropython"])
def engine(request) -> str:
    return _engine(request.param)


def _session(sim: SimMcu, period: int, gs_offsets: tuple[int, ...], run_s: float):
    link = open_link(sim.port)
    try:
        schedule = SetSchedule(
            period, 10 * sim.config.tick_hz // 1_000_000, 10 * sim.config.tick_hz // 1_000_000,
            0, GsMode.PER_FRAME, len(gs_offsets), 0, 0, gs_offsets, (),
        )  # fmt: skip
        link.request(schedule)
        link.request(Arm())
        start = link.request(Start(0)).message.start_time_ticks
        time.sleep(run_s)
        counts = link.request(Stop()).message
        events = []
        while (item := link.get_event(0.3)) is not None:
            if isinstance(item, EventRecord):
                events.append(item.message)
        return link.info, start, counts, events, link.stats.retransmits
    finally:
        link.close()


def test_both_engines_serve_the_firmware_at_the_boards_tick_rate(engine: str) -> None:
    config = SimMcuConfig(engine=engine, tick_hz=125_000_000, usb_jitter_us=0, seed=4)
    lines: list[EdgeOnLine] = []
    with SimMcu(config) as sim:
        sim.add_trigger_listener(lines.append)
        period = 1_250_000  # 10 ms at 125 MHz
        info, start, counts, events, retransmits = _session(sim, period, (0, 250_000), 0.3)
        truth = sim.truth
    assert (info.capabilities.tick_hz, info.capabilities.min_pulse_ticks) == (125_000_000, 125)
    assert info.firmware_version == "0.2.0"
    edges = [m for m in events if isinstance(m, TriggerEdge)]
    assert counts.rs_edges >= 10 and len(edges) == counts.rs_edges + counts.gs_edges
    rs = [e for e in edges if e.channel == Channel.RS]
    assert [e.device_time_ticks for e in rs] == [start + i * period for i in range(len(rs))]
    # The simulated trigger lines carried exactly the edges the firmware reported.
    seen = [
        (int(e.channel), e.slot, e.frame_index, e.edge_counter, e.device_time_ticks) for e in lines
    ]
    told = [(e.channel, e.slot, e.frame_index, e.edge_counter, e.device_time_ticks) for e in edges]
    # ... in order; the lines may carry one edge more, made as the session stopped, whose
    # event was still on its way when the host stopped reading (seen on a loaded machine).
    assert seen[: len(told)] == told and len(seen) <= len(told) + 1
    assert {seq for seq, _ in truth.events_emitted} >= {1, len(edges)}
    # Each of the five commands applied once; a command the host sent again because a slow
    # turn (the MicroPython VM on a loaded machine) answered late is answered from the cache.
    assert sorted(truth.applied.values()) == [1] * 5
    assert truth.duplicates == retransmits


def test_loopback_selftest_analysis_on_the_simulated_mcu() -> None:
    config = SimMcuConfig(strobe_loopback={"rs": 0, "gs": 1}, seed=5)
    with SimMcu(config) as sim:
        info, _, counts, events, _ = _session(sim, 100_000, (25_000,), 0.4)
    triggers = [m for m in events if isinstance(m, TriggerEdge)]
    strobes = [m for m in events if isinstance(m, StrobeEdge)]
    assert len(strobes) == 2 * len(triggers)  # rising and falling edge of every pulse
    wiring = {Channel.RS: 0, Channel.GS: 1}
    report = analyse_loopback(triggers, strobes, wiring, info.capabilities.tick_hz, (25_000,))
    assert report.edges_paired == counts.rs_edges + counts.gs_edges and not report.edges_unpaired
    assert report.capture_jitter_us == 0 and report.offset_error_max_us == 0
    assert report.frames_with_offset == counts.gs_edges
    # Miswired (the lines swapped): no edge comes back where it is expected.
    with pytest.raises(ValueError, match="check the loopback wiring"):
        analyse_loopback(
            triggers, strobes, {Channel.RS: 1, Channel.GS: 0}, info.capabilities.tick_hz, (25_000,)
        )


def test_loopback_analysis_measures_jitter_and_offset_error() -> None:
    tick_hz = 10_000_000
    triggers, strobes = [], []
    for frame in range(4):
        rs, gs = frame * 100_000, frame * 100_000 + 25_000
        triggers += [TriggerEdge(0, 0, 0, frame, frame, rs), TriggerEdge(1, 0, 0, frame, frame, gs)]
        delay = (3, 5)[frame % 2]  # 0.3 or 0.5 us capture delay
        strobes += [StrobeEdge(0, 1, 0, frame, rs + delay), StrobeEdge(1, 1, 0, frame, gs + 4)]
    report = analyse_loopback(triggers, strobes, {Channel.RS: 0, Channel.GS: 1}, tick_hz, (25_000,))
    assert report.capture_delay_p2p_us == pytest.approx(0.2)
    assert report.offset_error_max_us == pytest.approx(0.1)
    with pytest.raises(ValueError, match="loopback wiring"):
        analyse_loopback(triggers, [], {Channel.RS: 0}, tick_hz, ())


def test_core_modules_load_privately_at_any_tick_rate() -> None:
    before = {name for name in ("device", "ticks", "sim_core") if name in sys.modules}
    slow, fast = load_core_modules(10_000_000), load_core_modules(125_000_000)
    assert slow["device"].MIN_PULSE_TICKS == 10 and fast["device"].MIN_PULSE_TICKS == 125
    assert slow["device"].codec is slow["wire_codec"] is not fast["wire_codec"]
    assert {name for name in ("device", "ticks", "sim_core") if name in sys.modules} == before
    with pytest.raises(ValueError, match="whole number of MHz"):
        load_core_modules(12_345_678)


@pytest.mark.parametrize("engine_name", ["cpython", "micropython"])
def test_rig_mcu_info_ping_and_selftest_against_rig_sim_mcu(engine_name: str) -> None:
    args = ("--engine", _engine(engine_name), "--loopback", "rs=0", "--loopback", "gs=1")
    with rig_sim_mcu(*args) as port:
        info = run_rig("mcu", "info", "--port", port, "--json")
        ping = run_rig("mcu", "ping", "--port", port, "--count", "10", "--json")
        selftest = run_rig("mcu", "selftest", "--port", port, "--duration-s", "0.5", "--json")
    assert info.returncode == 0, info.stderr
    assert json.loads(info.stdout)["firmware_version"] == "0.2.0"
    assert ping.returncode == 0, ping.stderr
    assert json.loads(ping.stdout)["answered"] == 10
    assert selftest.returncode == 0, selftest.stderr
    report = json.loads(selftest.stdout)
    assert report["edges_paired"] >= 50 and report["offset_error_max_us"] == 0


def test_micropython_engine_missing_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    from rig.backends.sim import mcu_core
    from rig.backends.sim.mcu_core import EngineUnavailableError

    monkeypatch.setattr(mcu_core, "VM_PACKAGE", mcu_core.REPO_ROOT / "no_such_package")
    with pytest.raises(EngineUnavailableError, match="make micropython-vm"):
        SimMcu(SimMcuConfig(engine="micropython")).start()


def test_a_hung_firmware_loses_only_the_strobe_edges_its_dma_ring_cannot_hold() -> None:
    """The DMA keeps filling the ring while the firmware hangs; the overflow is event loss."""
    ring_words = load_core_modules(1_000_000)["strobe_ring"].RING_WORDS
    flood = ring_words + 100
    with SimMcu(SimMcuConfig(usb_jitter_us=0, seed=6)) as sim:
        link = open_link(sim.port)
        try:
            sim.stall(0.5)
            first_ticks = sim.device_ticks_at(time.monotonic_ns())
            for i in range(flood):
                sim.strobe_edge(0, i % 2 == 0, first_ticks + 100 * i)
            strobes = []
            deadline = time.monotonic() + 5.0
            while len(strobes) < ring_words and time.monotonic() < deadline:
                item = link.get_event(0.2)
                if isinstance(item, EventRecord) and isinstance(item.message, StrobeEdge):
                    strobes.append(item.message)
            events_lost = link.stats.events_lost
        finally:
            link.close()
    # The oldest 100 were overwritten in the ring; the rest came, in order, with the right
    # polarity, and the host counted the 100 as lost.
    assert [s.edge_counter for s in strobes] == list(range(100, flood))
    assert [s.device_time_ticks for s in strobes] == [
        first_ticks + 100 * i for i in range(100, flood)
    ]
    assert all(s.rising == (s.edge_counter % 2 == 0) for s in strobes)
    assert events_lost == 100
    assert sim.truth.events_overrun == 100
