"""Test vectors: one or more example frames per message type, generated from the code.

``python -m firmware_protocol.vectors --write`` regenerates ``vectors.json``; the tests
check that the file equals what the code generates, so doc, code and vectors cannot
drift apart. A firmware implementation decodes every ``frame_hex`` to ``fields`` and
encodes ``fields`` back to ``frame_hex``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from .docgen import DOC_PATH, update_doc
from .framing import encode_frame
from .messages import (
    PROTOCOL_VERSION,
    Arm,
    ArmAck,
    Boot,
    ErrorEvent,
    Flags,
    Hello,
    Info,
    Message,
    Nack,
    NackCode,
    Ping,
    Pong,
    ResetCounters,
    ResetCountersAck,
    ScheduleAck,
    SetSchedule,
    Start,
    StartAck,
    Stop,
    StopAck,
    StopFlags,
    StrobeEdge,
    TriggerEdge,
    encode_payload,
)

VECTORS_PATH = Path(__file__).with_name("vectors.json")

# (name, seq, flags, message): chosen to exercise zeros inside COBS blocks, negative
# offsets, 64-bit times above 2**32 and every flag.
_EXAMPLES: list[tuple[str, int, Flags, Message]] = [
    ("hello", 1, Flags.NONE, Hello(PROTOCOL_VERSION, 0xDEADBEEF)),
    ("ping", 2, Flags.NONE, Ping(1_234_567_890_123)),
    ("ping_retransmit", 2, Flags.RETRANSMIT, Ping(1_234_567_890_123)),
    (
        "set_schedule_three_anchors_per_frame",
        3,
        Flags.NONE,
        SetSchedule(333_333, 1_000, 1_000, 0, 0, 3, 0, 0, (-2_000, 50_000, 102_000), ()),
    ),
    (
        "set_schedule_round_robin_with_led",
        4,
        Flags.NONE,
        SetSchedule(333_333, 1_000, 1_000, 20, 1, 2, 3, 0, (0, 108_000), (0, 1_000, 2_000)),
    ),
    ("arm", 5, Flags.NONE, Arm()),
    ("start_asap", 6, Flags.NONE, Start(0)),
    ("start_at", 7, Flags.NONE, Start(98_765_432_109)),
    ("stop", 8, Flags.NONE, Stop()),
    ("stop_keep_rs_train", 9, Flags.NONE, Stop(StopFlags.KEEP_RS_TRAIN)),
    ("reset_counters", 9, Flags.NONE, ResetCounters()),
    (
        "info",
        1,
        Flags.NONE,
        Info(
            0x1234ABCD,
            PROTOCOL_VERSION,
            0,
            1,
            0,
            3,
            2,
            1,
            8,
            16,
            0,
            10_000_000,
            10,
            0xDEADBEEF,
            42,
            5_000_000_000,
        ),
    ),
    ("pong", 2, Flags.NONE, Pong(0x1234ABCD, 1_234_567_890_123, 5_000_123_456)),
    ("schedule_ack", 3, Flags.NONE, ScheduleAck(0x1234ABCD, 0x89ABCDEF)),
    ("arm_ack", 5, Flags.NONE, ArmAck(0x1234ABCD)),
    ("start_ack", 6, Flags.NONE, StartAck(0x1234ABCD, 5_000_400_000)),
    ("stop_ack", 8, Flags.NONE, StopAck(0x1234ABCD, 300, 900, 0, 5_100_000_000)),
    ("stop_ack_duplicate", 8, Flags.DUPLICATE, StopAck(0x1234ABCD, 300, 900, 0, 5_100_000_000)),
    ("reset_counters_ack", 9, Flags.NONE, ResetCountersAck(0x1234ABCD)),
    (
        "nack_gs_offsets_too_close",
        3,
        Flags.NONE,
        Nack(0x1234ABCD, 0x03, NackCode.GS_OFFSETS_TOO_CLOSE, 2, 0, 500, 1_010),
    ),
    ("nack_bad_frame", 0, Flags.NONE, Nack(0x1234ABCD, 0, NackCode.BAD_FRAME, 255, 0, 0, 0)),
    ("trigger_edge_rs", 100, Flags.NONE, TriggerEdge(0, 0, 0, 41, 41, 5_013_666_653)),
    ("trigger_edge_gs", 101, Flags.NONE, TriggerEdge(1, 2, 0, 41, 123, 5_014_686_653)),
    ("strobe_edge", 102, Flags.NONE, StrobeEdge(0, 1, 0, 7, 5_013_670_000)),
    ("error_event_overrun", 103, Flags.NONE, ErrorEvent(1, 0, 12, 5_020_000_000)),
    ("error_event_underflow", 104, Flags.NONE, ErrorEvent(2, 0, 230, 5_021_000_000)),
    ("boot", 0, Flags.NONE, Boot(0x0BADCAFE, 153)),
]


def generate() -> list[dict]:
    """Return the vectors as JSON-ready dicts."""
    vectors = []
    for name, seq, flags, message in _EXAMPLES:
        vectors.append(
            {
                "name": name,
                "message": message.TYPE.name,
                "seq": seq,
                "flags": int(flags),
                "fields": message.fields_dict(),
                "frame_hex": encode_frame(encode_payload(message, seq, flags)).hex(),
            }
        )
    return vectors


def render() -> str:
    """The exact text of vectors.json."""
    return json.dumps(generate(), indent=1) + "\n"


def main() -> None:
    """Write or check vectors.json."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--write", action="store_true", help="rewrite vectors.json")
    args = parser.parse_args()
    if args.write:
        VECTORS_PATH.write_text(render())
        update_doc()
        print(f"wrote {len(_EXAMPLES)} vectors to {VECTORS_PATH} and the tables of {DOC_PATH}")
    elif VECTORS_PATH.read_text() != render():
        raise SystemExit(f"{VECTORS_PATH} is out of date: run make vectors")


if __name__ == "__main__":
    main()
