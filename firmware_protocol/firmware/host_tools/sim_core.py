"""The firmware core as the simulated MCU runs it: a Device, its outputs, and its truth.

The simulated MCU (``rig/backends/sim/mcu.py``) calls :meth:`SimCore.step` once per
turn of its loop with the bytes that arrived (each with its arrival time), the strobe
edges captured, and the time to poll at; it gets back the frames to send, the output
starts/stops the device commanded, and what the simulator's truth counts (commands
applied per seq, duplicates answered from the cache, events queued, events lost).
Strobe edges go through the board's path: each input's DMA channel (:class:`StrobeDma`)
writes the captured word into its ring, and the main loop reads it with the firmware's
``strobe_ring`` (losses counted when more than a ring's worth arrived between turns; no
more at a time than the transmit queue has room for, the rest wait in the ring).
``serve_line`` is the same call over one JSON line, for the MicroPython VM engine.
MicroPython-compatible on purpose: no typing, no dataclasses.
"""

import binascii
import json

import device
import strobe_ring
import wire_codec


class _OutputRecorder:
    """The ``hal`` of the device: records starts (with the counters then) and stops.

    The simulated outputs start the moment the device starts them (``service`` reports
    them late only when the simulator injects it); ``now_ticks`` is the time of the
    message or poll being handled, the time a STOP stops the outputs at.
    """

    def __init__(self):
        self.device = None
        self.calls = []
        self.now_ticks = 0
        self.late_start_ticks = 0  # the next start's lateness (a simulated fault)
        self._start_due = False
        self._rs_since = None  # ticks of the first RS edge of the line's current train

    def start(self, schedule, start_ticks):
        """Record a start of the trigger outputs; the edge counters are the bases."""
        self.calls.append(["start", schedule, start_ticks, self.device.edge_counters()])
        if self._rs_since is None:
            self._rs_since = start_ticks
        self._start_due = True

    def service(self):
        """The lateness of a start made since the last call (None: none made)."""
        if not self._start_due:
            return None
        self._start_due = False
        late, self.late_start_ticks = self.late_start_ticks, 0
        return late

    def stop(self, keep_rs_train):
        """Record a stop of the trigger outputs (the RS train kept if it runs); its time."""
        keep = bool(keep_rs_train) and self.rs_train_running()
        if not keep:
            self._rs_since = None
        self.calls.append(["stop", keep, self.now_ticks])
        return self.now_ticks

    def rs_train_running(self):
        """Whether the RS line has started pulsing and not been stopped."""
        return self._rs_since is not None and self._rs_since <= self.now_ticks


class _ObservedDevice(device.Device):
    """A Device that counts what it applies, answers from its cache, and emits."""

    def __init__(self, hal, boot_id, now_ticks):
        self.applied = []
        self.duplicates = 0
        self.events = []
        hal.device = self
        super().__init__(hal, boot_id, now_ticks)

    def _command(self, message_type, seq, fields, payload, now_ticks):
        cached = self._last_reply
        super()._command(message_type, seq, fields, payload, now_ticks)
        if self._last_reply is cached:
            self.duplicates += 1
        else:
            self.applied.append(seq)

    def _queue_event(self, message_type, fields):
        seq, lost = self._event_seq, self.events_lost
        super()._queue_event(message_type, fields)
        if self.events_lost == lost:
            self.events.append([seq, self._tx[-1]])


class StrobeDma:
    """One strobe input's DMA channel: writes each captured word into the next ring slot."""

    def __init__(self):
        self.slots = [0] * strobe_ring.RING_WORDS
        self.count = strobe_ring.COUNT_START  # TRANS_COUNT, counting down

    def write(self, word):
        """The timestamper pushed ``word``; the channel moves it into the ring."""
        self.slots[(strobe_ring.COUNT_START - self.count) % len(self.slots)] = word
        self.count -= 1

    def transfer_count(self):
        """TRANS_COUNT as the main loop reads it."""
        return self.count

    def read_slot(self, i):
        """Ring slot ``i`` as the main loop reads it."""
        return self.slots[i]


class SimCore:
    """One boot of the firmware core; a reset makes a new one."""

    def __init__(self, boot_id, now_ticks, protocol_version):
        wire_codec.PROTOCOL_VERSION = protocol_version
        self._outputs = _OutputRecorder()
        self.device = _ObservedDevice(self._outputs, boot_id, now_ticks)
        self._strobe_dma = [StrobeDma() for _ in range(device.STROBE_INPUTS)]
        self._strobe_rings = [strobe_ring.StrobeRing() for _ in range(device.STROBE_INPUTS)]
        self._strobes_waiting = 0  # words left in the rings: read them on the next turn

    def _read_strobe_rings(self):
        """The main loop's turn at the strobe DMA rings (as many edges as the queue takes)."""
        mcu = self.device
        for input_index, ring in enumerate(self._strobe_rings):
            dma = self._strobe_dma[input_index]
            kept, lost = ring.drain(dma.transfer_count, dma.read_slot, mcu.event_room())
            if lost:
                mcu.strobe_edges_lost(input_index, lost)
            for _index, rising, ticks in kept:
                mcu.strobe_edge(input_index, rising, ticks)
        self._strobes_waiting = sum(ring.waiting for ring in self._strobe_rings)

    def step(self, received, strobes, now_ticks, late_start_ticks=0):
        """Feed ``received`` ``(ticks, bytes)`` and ``strobes``, poll; return the outcome.

        ``strobes`` are ``(input, rising, ticks)`` captured since the last turn, oldest
        first; the polarity comes from the ring's stream index, as on the board.
        ``late_start_ticks``: a start made in this turn comes that late (a fault).
        """
        mcu = self.device
        outputs = self._outputs
        if late_start_ticks:
            outputs.late_start_ticks = late_start_ticks
        for ticks, data in received:
            outputs.now_ticks = ticks
            mcu.receive(data, ticks)
            late = outputs.service()
            if late is not None:
                mcu.outputs_started(late, ticks)
        outputs.now_ticks = now_ticks
        for input_index, _rising, ticks in strobes:
            if input_index < device.STROBE_INPUTS:
                self._strobe_dma[input_index].write(ticks)
        if strobes or self._strobes_waiting:
            self._read_strobe_rings()
        mcu.poll(now_ticks)
        frames = []
        frame = mcu.pop_frame()
        while frame is not None:
            frames.append(frame)
            frame = mcu.pop_frame()
        outcome = {
            "frames": frames,
            "outputs": self._outputs.calls,
            "applied": mcu.applied,
            "duplicates": mcu.duplicates,
            "events": mcu.events,
            "events_lost": mcu.events_lost,
            "strobes_waiting": self._strobes_waiting,
        }
        self._outputs.calls, mcu.applied, mcu.events, mcu.duplicates = [], [], [], 0
        return outcome


_core = None


def serve_line(line):
    """Answer one JSON request line (``boot`` or ``step``) with one JSON line."""
    global _core
    request = json.loads(line)
    if request["kind"] == "boot":
        _core = SimCore(request["boot_id"], request["now_ticks"], request["protocol_version"])
        return json.dumps({"tick_hz": device.TICK_HZ})
    received = [(t, binascii.unhexlify(h)) for t, h in request["received"]]
    late = request.get("late_start_ticks", 0)
    outcome = _core.step(received, request["strobes"], request["now_ticks"], late)
    outcome["frames"] = [binascii.hexlify(f).decode() for f in outcome["frames"]]
    outcome["events"] = [[s, binascii.hexlify(f).decode()] for s, f in outcome["events"]]
    return json.dumps(outcome)
