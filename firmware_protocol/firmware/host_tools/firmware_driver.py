"""Scripted runs of the firmware's pure modules, identical on CPython and MicroPython.

``run(script)`` takes a JSON-able script and returns a JSON-able result, so a test can
run the same script in both interpreters and compare. Steps (``[kind, now_ticks,
...]``): ``rx`` hex bytes, ``poll``, ``strobe`` input rising, ``strobe_lost`` input
count, ``drain`` (collect the queued frames). ``ring(script)`` runs a strobe DMA ring.
``codec(frames_hex)`` decodes and re-encodes frames; ``cobs(data_hex)`` COBS-encodes and
decodes byte strings.
MicroPython-compatible on purpose: no typing, no dataclasses.
"""

import binascii

import device
import sim_core
import strobe_ring
import wire_cobs
import wire_codec
import wire_framing


def _hex(data):
    return binascii.hexlify(data).decode()


class RecordingHal:
    """The outputs of a Device, recorded instead of driven.

    Outputs start at their start time and stop ``stop_delay_ticks`` after the step that
    stops them (``now_ticks``, set by :func:`run`); a kept RS train runs until a full stop.
    """

    def __init__(self, stop_delay_ticks=0):
        self.calls = []
        self.now_ticks = 0
        self.stop_delay_ticks = stop_delay_ticks  # how long after a STOP the outputs stop
        self._rs_since = None

    def start(self, schedule, start_ticks):
        """Record a start."""
        self.calls.append(["start", start_ticks])
        if self._rs_since is None:
            self._rs_since = start_ticks

    def stop(self, keep_rs_train):
        """Record a stop; the outputs stopped now."""
        keep = bool(keep_rs_train) and self.rs_train_running()
        if not keep:
            self._rs_since = None
        stopped = self.now_ticks + self.stop_delay_ticks
        self.calls.append(["stop", keep, stopped])
        return stopped

    def rs_train_running(self):
        """Whether the RS line has started pulsing and not been stopped."""
        return self._rs_since is not None and self._rs_since <= self.now_ticks


def run(script):
    """Run a device script; return the drained frames per drain step and the HAL calls.

    Besides the steps of the module docstring, ``started`` late_ticks reports the outputs
    started that late (``Device.outputs_started``) and ``fault`` a recovered exception;
    ``stop_delay_ticks`` in the script delays the outputs' stop after a STOP.
    """
    hal = RecordingHal(script.get("stop_delay_ticks", 0))
    mcu = device.Device(hal, script["boot_id"], script["boot_ticks"])
    drained = []
    for step in script["steps"]:
        kind, now = step[0], step[1]
        hal.now_ticks = now
        if kind == "rx":
            mcu.receive(binascii.unhexlify(step[2]), now)
        elif kind == "poll":
            mcu.poll(now)
        elif kind == "started":
            mcu.outputs_started(step[2], now)
        elif kind == "fault":
            mcu.recovered_from_fault(now)
        elif kind == "strobe":
            mcu.strobe_edge(step[2], step[3], now)
        elif kind == "strobe_lost":
            mcu.strobe_edges_lost(step[2], step[3])
        elif kind == "drain":
            frames = []
            frame = mcu.pop_frame()
            while frame is not None:
                frames.append(_hex(frame))
                frame = mcu.pop_frame()
            drained.append(frames)
    return {"drained": drained, "hal": hal.calls, "events_lost": mcu.events_lost}


def ring(script):
    """A strobe DMA ring: ``write`` n words, ``drain`` [0, at most m words], ``drain_racing``
    k (k words written while the slots are read) [, m]; returns ``[[kept, lost, waiting],
    ...]`` per drain, kept as ``[index, rising, word]`` (the words written are 1000 + their
    stream index)."""
    dma = sim_core.StrobeDma()
    reader = strobe_ring.StrobeRing()
    written = [0]

    def write(n):
        for _ in range(n):
            dma.write(1000 + written[0])
            written[0] += 1

    drains = []
    for step in script["steps"]:
        if step[0] == "write":
            write(step[1])
            continue
        racing = step[1] if step[0] == "drain_racing" else 0
        max_words = step[2] if len(step) > 2 else 1 << 20
        kept, lost = _drain(reader, dma, write, racing, max_words)
        drains.append([[[i, r, w] for i, r, w in kept], lost, reader.waiting])
    return {"drains": drains, "lost": reader.lost, "capacity": reader.capacity}


def _drain(reader, dma, write, racing, max_words):
    """One drain; ``write(racing)`` runs after the slots are read, before the recount."""
    reads = [0]

    def transfer_count():
        reads[0] += 1
        if reads[0] == 2:
            write(racing)
        return dma.transfer_count()

    return reader.drain(transfer_count, dma.read_slot, max_words)


def codec(frames_hex):
    """Decode each frame and encode it again: ``[type, flags, seq, fields, frame_hex]``."""
    out = []
    for frame_hex in frames_hex:
        frame = binascii.unhexlify(frame_hex)
        payload = wire_framing.decode_frame(frame[:-1])
        message_type, flags, seq, fields = wire_codec.decode_payload(payload)
        again = wire_framing.encode_frame(
            wire_codec.encode_payload(message_type, seq, fields, flags)
        )
        out.append([message_type, flags, seq, fields, _hex(again)])
    return out


def cobs(data_hex):
    """COBS-encode each byte string and decode it again: ``[encoded_hex, decoded_hex]``."""
    out = []
    for item in data_hex:
        encoded = wire_cobs.cobs_encode(binascii.unhexlify(item))
        out.append([_hex(encoded), _hex(wire_cobs.cobs_decode(encoded))])
    return out
