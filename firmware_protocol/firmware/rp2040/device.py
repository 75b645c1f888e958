"""Command handling of the firmware: the protocol state machine, events and replies.

:class:`Device` is pure: the hardware layer feeds it received bytes with their arrival
time, polls it, reports strobe edges, and sends the frames it queues. Behaviour follows
docs/protocol.md: one-entry duplicate cache, one transmit queue for replies and events,
event loss counted and reported as EVENT_OVERRUN once there is room. Pure MicroPython.

The trigger outputs go through a ``hal`` object:

- ``start(schedule, start_ticks)``: the run's first RS edge at ``start_ticks``. When the
  RS train of an earlier run is still running (kept by STOP with KEEP_RS_TRAIN), the
  device has put ``start_ticks`` on that train's grid and the hal aligns the GS and LED
  outputs to it without touching the RS line.
- ``stop(keep_rs_train)``: stop the outputs (all, or all but the RS train) and return the
  device ticks by which they had stopped; every edge up to then is reported.
- ``rs_train_running()``: whether the RS line is pulsing now.
- the main loop passes the lateness the hal measured when it started a run's outputs to
  :meth:`Device.outputs_started`: beyond ``START_LATE_TOLERANCE_TICKS`` the run's edges
  would not be where TRIGGER_EDGE says, so the run is stopped and SCHEDULE_UNDERFLOW sent.
"""

import wire_codec as codec
from schedule_rules import (
    GS,
    LED,
    NO_INDEX,
    RS,
    earliest_offset_ticks,
    frame_edges,
    on_grid_at_or_after,
    validate,
)
from ticks import TICK_HZ, TICKS_PER_US, us_to_ticks
from wire_crc32 import crc32
from wire_framing import BAD_FRAME, FrameReceiver, encode_frame

FIRMWARE_VERSION = (0, 2, 0)
MIN_PULSE_TICKS = us_to_ticks(1)
STROBE_INPUTS = 2
TRIGGER_CHANNELS = 3
START_LEAD_TICKS = us_to_ticks(20_000)  # START with time 0: first RS edge this far ahead
MIN_START_LEAD_TICKS = us_to_ticks(1_000)
START_LATE_TOLERANCE_TICKS = us_to_ticks(10)  # outputs started later than this: no run
TX_QUEUE_FRAMES = 64  # events beyond this are lost (counted)

IDLE = 0
LOADED = 1
ARMED = 2
RUNNING = 3

BAD_FRAME_CODE = 1
BAD_STATE = 4
NO_SCHEDULE = 21
START_TIME_IN_PAST = 22
TRAIN_MISMATCH = 23
EVENT_OVERRUN = 1
SCHEDULE_UNDERFLOW = 2
FIRMWARE_FAULT = 4


class Device:
    """The sync MCU's protocol logic; one per boot."""

    def __init__(self, hal, boot_id, now_ticks):
        self._hal = hal
        self.boot_id = boot_id
        self.state = IDLE
        self._receiver = FrameReceiver()
        self._tx = []
        self._event_seq = 0
        self._events_lost_pending = 0
        self.events_lost = 0
        self._schedule = None
        self._start_ticks = 0
        self._next_frame = 0
        self._frame_base = 0
        self._pending_edges = []
        self._train = None  # (an RS edge ticks, period, pulse) of the RS train kept running
        self._train_before_run = False  # the running run was aligned to a kept train
        self.faults = 0  # main-loop exceptions recovered from (FIRMWARE_FAULT)
        self._edge_counters = [0, 0, 0]
        self._strobe_counters = [0] * STROBE_INPUTS
        self._last_seq = None
        self._last_reply = None
        self._last_nonce = None
        self.emit_event(codec.BOOT, {"boot_id": boot_id, "device_time_ticks": now_ticks})

    # -- transmit queue ----------------------------------------------------------------
    def pop_frame(self):
        """The next encoded frame to send, or None."""
        return self._tx.pop(0) if self._tx else None

    def emit_event(self, message_type, fields):
        """Queue an event with the next event seq; count it as lost if the queue is full."""
        if self._events_lost_pending and len(self._tx) < TX_QUEUE_FRAMES // 2:
            lost, self._events_lost_pending = self._events_lost_pending, 0
            self._queue_event(
                codec.ERROR_EVENT,
                {
                    "code": EVENT_OVERRUN,
                    "reserved": 0,
                    "detail": lost,
                    "device_time_ticks": fields["device_time_ticks"],
                },
            )
        self._queue_event(message_type, fields)

    def _queue_event(self, message_type, fields):
        seq = self._event_seq
        self._event_seq += 1
        if len(self._tx) >= TX_QUEUE_FRAMES:
            self._events_lost_pending += 1
            self.events_lost += 1
            return
        self._tx.append(encode_frame(codec.encode_payload(message_type, seq, fields)))

    def _reply(self, seq, message_type, fields, flags=0):
        payload = codec.encode_payload(message_type, seq, fields, flags)
        self._tx.append(encode_frame(payload))
        return payload

    def _nack(self, command_type, code, index=NO_INDEX, value=0, limit=0):
        return codec.NACK, {
            "boot_id": self.boot_id,
            "command_type": command_type,
            "code": code,
            "field_index": index,
            "reserved": 0,
            "value": value,
            "limit": limit,
        }

    # -- receive -----------------------------------------------------------------------
    def receive(self, data, now_ticks):
        """Handle received bytes; ``now_ticks`` is their arrival time (PING's time)."""
        for payload in self._receiver.feed(data):
            if payload is BAD_FRAME:
                self._reply(0, *self._nack(0, BAD_FRAME_CODE))
                continue
            try:
                message_type, flags, seq, fields = codec.decode_payload(payload)
            except codec.CodecError as error:
                long_enough = len(payload) >= codec.HEADER_SIZE
                seq = codec.decode_seq(payload) if long_enough else 0
                command_type = payload[0] if long_enough else 0
                self._reply(seq, *self._nack(command_type, error.nack_code, value=len(payload)))
                continue
            self._command(message_type, seq, fields, payload, now_ticks)

    def _command(self, message_type, seq, fields, payload, now_ticks):
        new_session = message_type == codec.HELLO and fields["host_nonce"] != self._last_nonce
        if seq == self._last_seq and self._last_reply is not None and not new_session:
            cached = bytearray(self._last_reply)
            cached[1] |= codec.FLAG_DUPLICATE
            self._tx.append(encode_frame(bytes(cached)))
            return
        if message_type == codec.HELLO:
            self._last_nonce = fields["host_nonce"]
        reply_type, reply_fields = self._apply(message_type, fields, payload, now_ticks)
        self._last_seq = seq
        self._last_reply = self._reply(seq, reply_type, reply_fields)

    def _apply(self, message_type, m, payload, now):
        boot = self.boot_id
        if message_type == codec.HELLO:
            return codec.INFO, {
                "boot_id": boot,
                "protocol_version": codec.PROTOCOL_VERSION,
                "fw_major": FIRMWARE_VERSION[0],
                "fw_minor": FIRMWARE_VERSION[1],
                "fw_patch": FIRMWARE_VERSION[2],
                "trigger_channels": TRIGGER_CHANNELS,
                "strobe_inputs": STROBE_INPUTS,
                "has_led": 1,
                "max_gs_offsets": codec.MAX_GS_OFFSETS,
                "max_led_pulses": codec.MAX_LED_PULSES,
                "reserved": 0,
                "tick_hz": TICK_HZ,
                "min_pulse_ticks": MIN_PULSE_TICKS,
                "host_nonce": m["host_nonce"],
                "next_event_seq": self._event_seq,
                "device_time_ticks": now,
            }
        if message_type == codec.PING:
            return codec.PONG, {
                "boot_id": boot,
                "host_time_ns": m["host_time_ns"],
                "device_time_ticks": now,
            }
        if message_type == codec.SET_SCHEDULE:
            if self.state == RUNNING:
                return self._nack(message_type, BAD_STATE)
            violation = validate(
                m, MIN_PULSE_TICKS, codec.MAX_GS_OFFSETS, codec.MAX_LED_PULSES, True
            )
            if violation is not None:
                code, index, value, limit = violation
                return self._nack(message_type, code, index, value, limit)
            self._schedule = m
            self.state = LOADED
            crc = crc32(payload[codec.HEADER_SIZE :])
            return codec.SCHEDULE_ACK, {"boot_id": boot, "schedule_crc32": crc}
        if message_type == codec.ARM:
            if self._schedule is None:
                return self._nack(message_type, NO_SCHEDULE)
            if self.state == RUNNING:
                return self._nack(message_type, BAD_STATE)
            self.state = ARMED
            return codec.ARM_ACK, {"boot_id": boot}
        if message_type == codec.START:
            return self._start(m["start_time_ticks"], now)
        if message_type == codec.STOP:
            stopped = self._stop(m["stop_flags"] & codec.KEEP_RS_TRAIN, now)
            c = self._edge_counters
            return codec.STOP_ACK, {
                "boot_id": boot,
                "rs_edges": c[RS],
                "gs_edges": c[GS],
                "led_edges": c[LED],
                "stop_time_ticks": stopped,
            }
        if message_type == codec.RESET_COUNTERS:
            if self.state == RUNNING:
                return self._nack(message_type, BAD_STATE)
            self._edge_counters = [0, 0, 0]
            self._strobe_counters = [0] * STROBE_INPUTS
            return codec.RESET_COUNTERS_ACK, {"boot_id": boot}
        return self._nack(message_type, codec.UNKNOWN_TYPE_CODE)  # a reply or event type

    def _start(self, start, now):
        if self.state != ARMED:
            return self._nack(codec.START, BAD_STATE)
        s = self._schedule
        train = self._train
        if train is not None and (train[1], train[2]) != (
            s["rs_period_ticks"],
            s["rs_pulse_ticks"],
        ):
            return self._nack(
                codec.START, TRAIN_MISMATCH, value=s["rs_period_ticks"], limit=train[1]
            )
        lead = -earliest_offset_ticks(s)
        if train is not None:
            if s["gs_count"] or s["led_count"]:
                lead += train[1]  # the GS/LED outputs may count from the train edge before
            earliest = now + (START_LEAD_TICKS if start == 0 else MIN_START_LEAD_TICKS) + lead
            start = on_grid_at_or_after(max(start, earliest), train[0], train[1])
        elif start == 0:
            start = now + START_LEAD_TICKS + lead
        elif start < now + MIN_START_LEAD_TICKS + lead:
            limit = now + MIN_START_LEAD_TICKS + lead
            return self._nack(codec.START, START_TIME_IN_PAST, value=start, limit=limit)
        self._hal.start(s, start)
        self._train_before_run = train is not None
        self._train = None  # the run owns the RS line until its STOP
        self.state = RUNNING
        self._start_ticks = start
        self._next_frame = 0
        self._frame_base = self._edge_counters[RS]
        self._pending_edges = []
        self._queue_next_frame()
        return codec.START_ACK, {"boot_id": self.boot_id, "start_time_ticks": start}

    def _stop(self, keep_rs_train, now):
        """Stop the outputs (the RS train too unless ``keep_rs_train``); their stop ticks."""
        stopped = now
        if self.state == RUNNING:
            stopped = self._hal.stop(keep_rs_train)
            self.poll(stopped)
            self._pending_edges = []
            s = self._schedule
            if keep_rs_train and self._hal.rs_train_running():
                self._train = (self._start_ticks, s["rs_period_ticks"], s["rs_pulse_ticks"])
        elif self._train is not None and not keep_rs_train:
            stopped = self._hal.stop(False)
            self._train = None
        self.state = LOADED if self._schedule is not None else IDLE
        return stopped

    def outputs_started(self, late_ticks, now_ticks):
        """The hal started the run's outputs ``late_ticks`` after the planned time.

        Beyond ``START_LATE_TOLERANCE_TICKS`` no edge is where TRIGGER_EDGE would put it:
        the outputs stop (a train kept before the run keeps running), no edge of the run is
        reported, and SCHEDULE_UNDERFLOW carries the lateness in microseconds.
        """
        if self.state != RUNNING or late_ticks <= START_LATE_TOLERANCE_TICKS:
            return
        keep = self._train_before_run
        self._hal.stop(keep)
        if keep and self._hal.rs_train_running():
            s = self._schedule
            self._train = (self._start_ticks, s["rs_period_ticks"], s["rs_pulse_ticks"])
        self._pending_edges = []
        self.state = LOADED
        self._error_event(SCHEDULE_UNDERFLOW, late_ticks // TICKS_PER_US, now_ticks)

    def recovered_from_fault(self, now_ticks):
        """The main loop caught an exception and drove every output low: report it.

        The run (and any kept RS train) is over; the schedule stays loaded, disarmed.
        """
        self.faults += 1
        self._pending_edges = []
        self._train = None
        self.state = LOADED if self._schedule is not None else IDLE
        self._error_event(FIRMWARE_FAULT, self.faults, now_ticks)

    def _error_event(self, code, detail, now_ticks):
        self.emit_event(
            codec.ERROR_EVENT,
            {"code": code, "reserved": 0, "detail": detail, "device_time_ticks": now_ticks},
        )

    # -- edges -------------------------------------------------------------------------
    def edge_counters(self):
        """The RS, GS and LED edge counters (a copy)."""
        return list(self._edge_counters)

    def _queue_next_frame(self):
        edges = frame_edges(self._schedule, self._start_ticks, self._next_frame)
        for ticks, channel, slot in edges:
            self._pending_edges.append((ticks, channel, slot, self._next_frame))
        self._pending_edges.sort()
        self._next_frame += 1

    def poll(self, now_ticks):
        """Report every trigger edge the outputs produced up to ``now_ticks``."""
        if self.state != RUNNING:
            return
        pending = self._pending_edges
        while pending and pending[0][0] <= now_ticks:
            ticks, channel, slot, frame = pending.pop(0)
            if channel == RS:
                self._queue_next_frame()  # the next frame's edges all follow this RS edge
            counter = self._edge_counters[channel]
            self._edge_counters[channel] = counter + 1
            self.emit_event(
                codec.TRIGGER_EDGE,
                {
                    "channel": channel,
                    "slot": slot,
                    "reserved": 0,
                    "frame_index": self._frame_base + frame,
                    "edge_counter": counter,
                    "device_time_ticks": ticks,
                },
            )

    def event_room(self):
        """Events the transmit queue takes now without losing one (one slot is kept for
        an EVENT_OVERRUN report)."""
        return max(0, TX_QUEUE_FRAMES - 1 - len(self._tx))

    def strobe_edges_lost(self, input_index, count):
        """``count`` edges on strobe input ``input_index`` were lost before they were read.

        They take their edge counters and event seqs, so the host sees the gap and counts
        it as event loss; EVENT_OVERRUN follows with the count.
        """
        self._strobe_counters[input_index] += count
        self._event_seq += count
        self._events_lost_pending += count
        self.events_lost += count

    def strobe_edge(self, input_index, rising, ticks):
        """Report an edge on strobe input ``input_index`` captured at ``ticks``."""
        counter = self._strobe_counters[input_index]
        self._strobe_counters[input_index] = counter + 1
        self.emit_event(
            codec.STROBE_EDGE,
            {
                "input": input_index,
                "rising": 1 if rising else 0,
                "reserved": 0,
                "edge_counter": counter,
                "device_time_ticks": ticks,
            },
        )
