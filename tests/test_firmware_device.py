"""The firmware's command handling on scripted sessions, on CPython and in MicroPython.

Each script runs through ``firmware/host_tools/firmware_driver.py`` twice: imported on
CPython, and in the MicroPython WebAssembly VM (node + the npm package that
``make micropython-vm`` installs into node_modules). Replies and events are decoded with
the host codec and checked against docs/protocol.md.
"""

import json
import shutil
import subprocess
import sys
import zlib
from pathlib import Path

import pytest
from cobs import cobs as reference_cobs

from firmware_protocol.framing import decode_frame_body, encode_frame
from firmware_protocol.messages import (
    PROTOCOL_VERSION,
    Arm,
    Boot,
    Channel,
    ErrorEvent,
    Flags,
    GsMode,
    Hello,
    Info,
    McuErrorCode,
    Nack,
    NackCode,
    Ping,
    Pong,
    ResetCounters,
    ScheduleAck,
    SetSchedule,
    Start,
    StartAck,
    Stop,
    StopAck,
    StopFlags,
    StrobeEdge,
    decode_payload,
    encode_body,
    encode_payload,
)
from firmware_protocol.pio_trace import FIRMWARE_DIR, firmware_module
from firmware_protocol.schedule import Capabilities, frame_edges, validate_schedule

ROOT = Path(__file__).resolve().parent.parent
HOST_TOOLS = FIRMWARE_DIR.parent / "host_tools"
VM_RUNNER = HOST_TOOLS / "micropython_vm.mjs"
VM_PACKAGE = ROOT / "node_modules/@micropython/micropython-webassembly-pyscript"
BOOT_ID = 0x1234ABCD
BOOT_TICKS = 1_000
fw_device = firmware_module("device")
fw_ticks = firmware_module("ticks")
CAPS = Capabilities(
    tick_hz=fw_ticks.TICK_HZ,
    min_pulse_ticks=fw_device.MIN_PULSE_TICKS,
    max_gs_offsets=8,
    max_led_pulses=16,
    has_led=True,
    strobe_inputs=fw_device.STROBE_INPUTS,
    trigger_channels=3,
)
SCHEDULE = SetSchedule(
    rs_period_ticks=10_000,
    rs_pulse_ticks=500,
    gs_pulse_ticks=200,
    led_pulse_ticks=150,
    gs_mode=GsMode.PER_FRAME,
    gs_count=2,
    led_count=2,
    reserved=0,
    gs_offsets_ticks=(-1_000, 3_000),
    led_offsets_ticks=(0, 5_000),
)


def _driver():
    if str(HOST_TOOLS) not in sys.path:
        sys.path.insert(0, str(HOST_TOOLS))
    return firmware_module("firmware_driver")


def _run_micropython(function: str, data, firmware_dir: Path = FIRMWARE_DIR) -> dict:
    if shutil.which("node") is None or not VM_PACKAGE.is_dir():
        pytest.skip("MicroPython VM missing: run `make micropython-vm`")
    result = subprocess.run(
        ["node", str(VM_RUNNER), str(firmware_dir), function],
        input=json.dumps(data),
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout)


@pytest.fixture(params=["cpython", "micropython"])
def run_script(request):
    """Run a device script in one interpreter; returns the decoded drains."""

    def run(steps, stop_delay_ticks=0):
        script = {"boot_id": BOOT_ID, "boot_ticks": BOOT_TICKS, "steps": steps}
        script["stop_delay_ticks"] = stop_delay_ticks
        if request.param == "cpython":
            result = _driver().run(json.loads(json.dumps(script)))
        else:
            result = _run_micropython("run", script)
        drained = [
            [decode_payload(decode_frame_body(bytes.fromhex(f)[:-1])) for f in d]
            for d in result["drained"]
        ]
        return drained, result

    return run


def rx(now: int, message, seq: int, flags=Flags.NONE) -> list:
    return ["rx", now, encode_frame(encode_payload(message, seq, flags)).hex()]


def drain(now: int = 0) -> list:
    return ["drain", now]


def test_boot_event_then_handshake_and_ping(run_script):
    drained, _ = run_script(
        [drain(), rx(5_000, Hello(1, 77), 1), drain(), rx(9_000, Ping(123456789), 2), drain()]
    )
    (boot,), (info,), (pong,) = drained
    assert (boot.seq, boot.message) == (0, Boot(BOOT_ID, BOOT_TICKS))
    assert info.seq == 1 and isinstance(info.message, Info)
    i = info.message
    assert (i.boot_id, i.host_nonce, i.next_event_seq, i.device_time_ticks) == (
        BOOT_ID,
        77,
        1,
        5_000,
    )
    assert (i.tick_hz, i.min_pulse_ticks, i.protocol_version) == (
        125_000_000,
        125,
        PROTOCOL_VERSION,
    )
    assert (pong.seq, pong.message) == (2, Pong(BOOT_ID, 123456789, 9_000))


def test_schedule_arm_start_edges_stop(run_script):
    now = 10_000
    start_at = 200_000
    drained, result = run_script(
        [
            drain(),
            rx(now, Arm(), 1),
            rx(now, Start(start_at), 2),
            rx(now, SCHEDULE, 3),
            rx(now, Start(start_at), 4),
            rx(now, Arm(), 5),
            rx(now, Start(now + 5_000), 6),
            rx(now, Start(start_at), 7),
            rx(now, SCHEDULE, 8),
            rx(now, ResetCounters(), 9),
            drain(),
            ["poll", start_at + 26_000],
            drain(),
            rx(start_at + 27_000, Stop(), 10),
            drain(),
        ]
    )
    replies = drained[1]
    assert [r.seq for r in replies] == list(range(1, 10))
    nack_codes = {r.seq: NackCode(r.message.code) for r in replies if isinstance(r.message, Nack)}
    assert nack_codes == {
        1: NackCode.NO_SCHEDULE,
        2: NackCode.BAD_STATE,
        4: NackCode.BAD_STATE,
        6: NackCode.START_TIME_IN_PAST,
        8: NackCode.BAD_STATE,
        9: NackCode.BAD_STATE,
    }
    assert replies[2].message == ScheduleAck(BOOT_ID, zlib.crc32(encode_body(SCHEDULE)))
    assert replies[6].message == StartAck(BOOT_ID, start_at)
    past = replies[5].message
    one_ms = fw_ticks.TICK_HZ // 1_000
    assert past.limit == now + one_ms + 1_000 and past.value == now + 5_000  # 1 ms + the lead
    assert result["hal"] == [["start", start_at], ["stop", False, start_at + 27_000]]
    events = drained[2]
    expected = sorted(
        e
        for f in range(4)
        for e in frame_edges(SCHEDULE, start_at, f)
        if e.device_time_ticks <= start_at + 26_000
    )
    assert [
        (e.message.channel, e.message.slot, e.message.frame_index, e.message.device_time_ticks)
        for e in events
    ] == [(int(e.channel), e.slot, e.frame_index, e.device_time_ticks) for e in expected]
    assert [e.seq for e in events] == list(range(1, 1 + len(events)))
    counters = {
        c: [e.message.edge_counter for e in events if e.message.channel == c] for c in Channel
    }
    assert all(v == list(range(len(v))) for v in counters.values())
    (stop_ack,) = drained[3]
    counts = {c: len(v) for c, v in counters.items()}
    assert stop_ack.message == StopAck(
        BOOT_ID, counts[Channel.RS], counts[Channel.GS], counts[Channel.LED], start_at + 27_000
    )


def test_start_time_zero_is_20_ms_ahead_plus_the_lead(run_script):
    drained, _ = run_script([rx(0, SCHEDULE, 1), rx(0, Arm(), 2), rx(40_000, Start(0), 3), drain()])
    start_ack = drained[0][-1].message
    assert start_ack == StartAck(BOOT_ID, 40_000 + 20 * fw_ticks.TICK_HZ // 1_000 + 1_000)


def test_duplicates_are_answered_from_the_cache_not_applied(run_script):
    start = Start(500_000)
    drained, result = run_script(
        [
            rx(0, Hello(1, 5), 1),
            rx(0, SCHEDULE, 2),
            rx(0, Arm(), 3),
            rx(0, start, 4),
            rx(10, start, 4, Flags.RETRANSMIT),
            rx(20, Hello(1, 6), 4),  # same seq, new session nonce: processed
            rx(30, Hello(1, 6), 4, Flags.RETRANSMIT),  # same nonce and seq: duplicate
            rx(40, Hello(1, 9), 4),
            drain(),
        ]
    )
    replies = drained[0][1:]  # after BOOT
    assert result["hal"] == [["start", 500_000]]
    first, dup = replies[3], replies[4]
    assert dup.flags == Flags.DUPLICATE and dup.message == first.message and dup.seq == 4
    hello_new, hello_dup, hello_again = replies[5], replies[6], replies[7]
    assert hello_new.flags == Flags.NONE and hello_new.message.host_nonce == 6
    assert hello_dup.flags == Flags.DUPLICATE and hello_dup.message == hello_new.message
    assert hello_again.flags == Flags.NONE and hello_again.message.host_nonce == 9


def test_bad_frames_unknown_types_and_bad_lengths_get_nacks(run_script):
    good = encode_frame(encode_payload(Ping(1), 7))
    corrupted = bytearray(good)
    corrupted[4] ^= 0x10
    info_as_command = encode_frame(encode_payload(Info(*([0] * 16)), 8))
    short_ping = encode_frame(encode_payload(Ping(1), 9)[:-1])
    unknown = encode_frame(b"\x30\x00\x0a\x00\x00\x00")
    drained, _ = run_script(
        [["rx", 0, (bytes(corrupted) + info_as_command + short_ping + unknown).hex()], drain()]
    )
    nacks = [(p.seq, p.message.command_type, NackCode(p.message.code)) for p in drained[0][1:]]
    assert nacks == [
        (0, 0, NackCode.BAD_FRAME),
        (8, 0x81, NackCode.UNKNOWN_TYPE),
        (9, 0x02, NackCode.BAD_LENGTH),
        (10, 0x30, NackCode.UNKNOWN_TYPE),
    ]


def test_event_queue_overflow_is_counted_and_reported(run_script):
    queue = fw_device.TX_QUEUE_FRAMES
    strobes = [["strobe", 100 + i, i % 2, i % 2 == 0] for i in range(queue + 10)]
    drained, result = run_script([*strobes, drain(), ["strobe", 5_000, 1, True], drain()])
    first, second = drained
    assert len(first) == queue  # BOOT + queue - 1 strobes; 11 strobe events lost
    assert result["events_lost"] == 11
    lost_seqs = set(range(queue, queue + 11))
    assert {p.seq for p in first} == set(range(queue))
    overrun, strobe = second
    assert overrun.message == ErrorEvent(McuErrorCode.EVENT_OVERRUN, 0, 11, 5_000)
    assert overrun.seq == max(lost_seqs) + 1 and strobe.seq == overrun.seq + 1
    assert strobe.message == StrobeEdge(1, 1, 0, (queue + 10) // 2, 5_000)
    counters = [p.message.edge_counter for p in first[1:] if p.message.input == 0]
    assert counters == list(range(len(counters)))


@pytest.mark.parametrize(
    "schedule",
    [
        SCHEDULE,
        SetSchedule(1_000, 30, 200, 0, 0, 0, 0, 0, (), ()),
        SetSchedule(1_000, 950, 200, 0, 0, 0, 0, 0, (), ()),
        SetSchedule(10_000, 500, 200, 0, 2, 0, 0, 0, (), ()),
        SetSchedule(10_000, 500, 200, 0, 0, 2, 0, 0, (0, 100), ()),
        SetSchedule(10_000, 500, 200, 0, 1, 2, 0, 0, (9_900, 0), ()),
        SetSchedule(10_000, 500, 200, 0, 0, 1, 0, 0, (10_000,), ()),
        SetSchedule(10_000, 500, 200, 150, 0, 0, 2, 0, (), (0, 50)),
        SetSchedule(10_000, 500, 200, 150, 0, 0, 1, 0, (), (-10_000,)),
        SetSchedule(10_000, 500, 20_000, 150, 0, 1, 0, 0, (0,), ()),
    ],
)
def test_schedule_validation_agrees_with_the_host(run_script, schedule):
    drained, _ = run_script([rx(0, schedule, 1), drain()])
    reply = drained[0][-1].message
    violation = validate_schedule(schedule, CAPS)
    if violation is None:
        assert isinstance(reply, ScheduleAck)
    else:
        assert (reply.code, reply.field_index, reply.value, reply.limit) == (
            violation.code,
            violation.field_index,
            violation.value,
            violation.limit,
        )


def _edges(drained_frames) -> list[tuple[int, int]]:
    return [
        (p.message.channel, p.message.device_time_ticks)
        for p in drained_frames
        if p.message.TYPE.name == "TRIGGER_EDGE"
    ]


def test_a_kept_rs_train_runs_on_and_the_next_start_lands_on_its_grid(run_script):
    """STOP with KEEP_RS_TRAIN keeps the RS line; START moves onto its grid, else refuses."""
    start_at = 200_000
    period = SCHEDULE.rs_period_ticks
    other = SetSchedule(**{**SCHEDULE.__dict__, "rs_period_ticks": 12_000})
    asked = start_at + 53 * period + 3_333  # off the grid
    drained, result = run_script(
        [
            rx(0, Hello(1, 5), 1),
            rx(0, SCHEDULE, 2),
            rx(0, Arm(), 3),
            rx(0, Start(start_at), 4),
            rx(start_at + 25_000, Stop(StopFlags.KEEP_RS_TRAIN), 5),
            rx(start_at + 30_000, other, 6),
            rx(start_at + 30_000, Arm(), 7),
            rx(start_at + 30_000, Start(asked), 8),  # another period: refused
            rx(start_at + 30_000, SCHEDULE, 9),
            rx(start_at + 30_000, Arm(), 10),
            rx(start_at + 30_000, ResetCounters(), 11),
            rx(start_at + 30_000, Start(asked), 12),
            drain(),
            ["poll", asked + 2 * period],
            drain(),
            rx(asked + 2 * period, Stop(), 13),
            drain(),
        ]
    )
    replies = {r.seq: r.message for r in drained[0] if r.message.TYPE.name != "TRIGGER_EDGE"}
    assert NackCode(replies[8].code) == NackCode.TRAIN_MISMATCH
    assert (replies[8].value, replies[8].limit) == (12_000, period)
    on_grid = start_at + 54 * period
    assert replies[12] == StartAck(BOOT_ID, on_grid)
    assert result["hal"][1] == ["stop", True, start_at + 25_000]  # the train kept
    assert result["hal"][2] == ["start", on_grid]
    assert result["hal"][3] == ["stop", False, asked + 2 * period]
    expected = sorted(
        (
            (int(e.channel), e.device_time_ticks)
            for f in range(3)
            for e in frame_edges(SCHEDULE, on_grid, f)
            if e.device_time_ticks <= asked + 2 * period
        ),
        key=lambda edge: edge[1],
    )
    assert _edges(drained[1]) == expected


def test_stop_reports_every_edge_up_to_when_the_outputs_stopped(run_script):
    """An edge between the STOP's arrival and the outputs' actual stop is reported."""
    start_at = 200_000
    stop_rx = start_at + 2 * SCHEDULE.rs_period_ticks - 100  # 100 ticks before an RS edge
    drained, result = run_script(
        [
            rx(0, SCHEDULE, 1),
            rx(0, Arm(), 2),
            rx(0, Start(start_at), 3),
            rx(stop_rx, Stop(), 4),
            drain(),
        ],
        stop_delay_ticks=300,
    )
    stop_ack = next(p.message for p in drained[0] if isinstance(p.message, StopAck))
    assert stop_ack.stop_time_ticks == stop_rx + 300
    rs_times = [t for c, t in _edges(drained[0]) if c == Channel.RS]
    assert rs_times[-1] == start_at + 2 * SCHEDULE.rs_period_ticks
    assert stop_ack.rs_edges == 3


@pytest.mark.parametrize("late_us", [4, 16])
def test_a_late_start_stops_the_run_and_reports_schedule_underflow(run_script, late_us):
    """Started later than the tolerance: no edge reported, SCHEDULE_UNDERFLOW with the us."""
    start_at = 200_000
    late_ticks = late_us * fw_ticks.TICK_HZ // 1_000_000
    tolerance = fw_device.START_LATE_TOLERANCE_TICKS
    drained, result = run_script(
        [
            rx(0, SCHEDULE, 1),
            rx(0, Arm(), 2),
            rx(0, Start(start_at), 3),
            ["started", start_at - 100_000, late_ticks],
            ["poll", start_at + 15_000],
            drain(),
            rx(start_at + 16_000, Arm(), 4),
            drain(),
        ]
    )
    errors = [p.message for p in drained[0] if isinstance(p.message, ErrorEvent)]
    if late_ticks <= tolerance:
        assert errors == [] and len(_edges(drained[0])) > 0
        assert NackCode(drained[1][0].message.code) == NackCode.BAD_STATE  # still running
        return
    assert errors == [ErrorEvent(McuErrorCode.SCHEDULE_UNDERFLOW, 0, late_us, start_at - 100_000)]
    assert _edges(drained[0]) == []
    assert result["hal"][-1][0] == "stop"
    assert drained[1][0].message.TYPE.name == "ARM_ACK"  # stopped: the schedule stays loaded


def test_a_recovered_fault_is_reported_and_ends_the_run(run_script):
    drained, result = run_script(
        [
            rx(0, SCHEDULE, 1),
            rx(0, Arm(), 2),
            rx(0, Start(200_000), 3),
            ["fault", 150_000],
            ["poll", 300_000],
            rx(300_000, Start(400_000), 4),
            drain(),
        ]
    )
    errors = [p.message for p in drained[0] if isinstance(p.message, ErrorEvent)]
    assert errors == [ErrorEvent(McuErrorCode.FIRMWARE_FAULT, 0, 1, 150_000)]
    assert _edges(drained[0]) == []
    assert NackCode(drained[0][-1].message.code) == NackCode.BAD_STATE  # disarmed


def test_both_interpreters_give_identical_frames_and_codec_results():
    steps = [
        rx(0, Hello(1, 3), 1),
        rx(0, SCHEDULE, 2),
        rx(0, Arm(), 3),
        rx(100, Start(300_000), 4),
        ["poll", 305_000],
        ["strobe", 305_100, 0, True],
        rx(306_000, Stop(), 5),
        drain(),
    ]
    script = {"boot_id": BOOT_ID, "boot_ticks": BOOT_TICKS, "steps": steps}
    assert _run_micropython("run", script) == _driver().run(json.loads(json.dumps(script)))
    vectors = json.loads((ROOT / "firmware_protocol/vectors.json").read_text())
    frames = [v["frame_hex"] for v in vectors]
    in_vm = _run_micropython("codec", frames)
    assert [r[-1] for r in in_vm] == frames
    assert [r[3] for r in in_vm] == [v["fields"] for v in vectors]
    assert in_vm == json.loads(json.dumps(_driver().codec(frames)))


def test_cobs_in_the_vm_at_the_254_byte_block_boundary():
    """MicroPython's bytearray lacks some CPython methods: the block edge cases run there."""
    cases = [
        b"",
        b"\x00",
        b"a" * 253,
        b"a" * 254,
        b"a" * 254 + b"\x00",
        b"a" * 508,
        bytes(range(256)),
    ]
    in_vm = _run_micropython("cobs", [c.hex() for c in cases])
    assert in_vm == [[reference_cobs.encode(c).hex(), c.hex()] for c in cases]


# -- strobe edges through the DMA ring ------------------------------------------------------


@pytest.fixture(params=["cpython", "micropython"])
def run_ring(request):
    """Run a strobe-ring script in one interpreter."""

    def run(steps):
        if request.param == "cpython":
            return _driver().ring({"steps": steps})
        return _run_micropython("ring", {"steps": steps})

    return run


def test_strobe_ring_reads_in_order_and_counts_what_the_dma_overwrote(run_ring) -> None:
    capacity = firmware_module("strobe_ring").RING_WORDS
    result = run_ring(
        [["write", 5], ["drain"], ["write", capacity + 44], ["drain"], ["drain"],
         ["write", 10], ["drain_racing", capacity - 6], ["drain", 0, 50], ["drain"]]
    )  # fmt: skip
    drains = [([tuple(k) for k in kept], lost, waiting) for kept, lost, waiting in result["drains"]]
    first, overflow, empty, racing, bounded, rest = drains
    assert first == ([(i, i % 2 == 0, 1000 + i) for i in range(5)], 0, 0)
    # A ring's worth arrived beyond what it holds: the oldest 44 were overwritten.
    assert overflow[1] == 44 and [k[0] for k in overflow[0]] == list(range(49, 5 + capacity + 44))
    assert all(rising == (index % 2 == 0) for index, rising, _ in overflow[0])
    assert all(word == 1000 + index for index, _, word in overflow[0])
    assert empty == ([], 0, 0)
    # While the 10 new slots were read the DMA wrote capacity - 6 more: the 4 oldest of the
    # slots read may have been overwritten under the reader, so they count as lost.
    start = 5 + capacity + 44
    assert racing[:2] == ([(i, i % 2 == 0, 1000 + i) for i in range(start + 4, start + 10)], 4)
    # A drain bounded to 50 words (the room in the transmit queue) leaves the rest waiting.
    assert [k[0] for k in bounded[0]] == list(range(start + 10, start + 60))
    assert bounded[1:] == (0, capacity - 56)
    assert [k[0] for k in rest[0]] == list(range(start + 60, start + capacity + 4))
    assert rest[1:] == (0, 0) and result["lost"] == 48


def test_lost_strobe_edges_are_event_loss_the_host_sees(run_script) -> None:
    drained, result = run_script(
        [["strobe", 10, 0, True], ["strobe_lost", 20, 0, 3], ["strobe", 30, 0, False], drain()]
    )
    ((boot, first, overrun, second),) = drained
    assert isinstance(first.message, StrobeEdge) and first.message.edge_counter == 0
    assert isinstance(overrun.message, ErrorEvent)
    assert (overrun.message.code, overrun.message.detail) == (McuErrorCode.EVENT_OVERRUN, 3)
    # The lost edges took their seqs and edge counters: the host counts a gap of 3.
    assert overrun.seq - first.seq - 1 == 3
    assert second.message.edge_counter == 4 and second.seq == overrun.seq + 1
    assert result["events_lost"] == 3
