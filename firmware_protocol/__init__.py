"""The sync-MCU protocol: wire format, host link, clock model and schedule rules.

The public API; the modules behind it are ``messages`` (every message, the single source),
``framing`` (COBS + CRC-32 frames), ``link`` (the host side: handshake, retransmit,
events), ``clock`` (the host's model of the MCU clock), ``schedule`` (building and checking
trigger schedules) and ``errors``. ``docs/protocol.md`` is the specification; the RP2040
reference firmware is in ``firmware/rp2040`` (not imported by the host).
"""

from .clock import ClockEstimate, ClockModel
from .errors import (
    DeviceProtocolError,
    FrameError,
    IncompatibleProtocolError,
    LinkError,
    LinkTimeoutError,
    McuResetError,
    MessageError,
    NackError,
    ProtocolError,
)
from .framing import FrameDecoder, encode_frame
from .link import DeviceInfo, EventRecord, McuLink, PingSample, ResetNotice, open_link
from .messages import Channel, GsMode, SetSchedule, TriggerEdge, decode_payload, encode_payload
from .schedule import Capabilities, ScheduledEdge, build_schedule, frame_edges, validate_schedule

__all__ = [
    "Capabilities",
    "Channel",
    "ClockEstimate",
    "ClockModel",
    "DeviceInfo",
    "DeviceProtocolError",
    "EventRecord",
    "FrameDecoder",
    "FrameError",
    "GsMode",
    "IncompatibleProtocolError",
    "LinkError",
    "LinkTimeoutError",
    "McuLink",
    "McuResetError",
    "MessageError",
    "NackError",
    "PingSample",
    "ProtocolError",
    "ResetNotice",
    "ScheduledEdge",
    "SetSchedule",
    "TriggerEdge",
    "build_schedule",
    "decode_payload",
    "encode_frame",
    "encode_payload",
    "frame_edges",
    "open_link",
    "validate_schedule",
]
