"""Firmware entry point on the Pico: the main loop between USB serial, device and PIO.

MicroPython runs this file at boot; unless the safe-mode jumper is in, it serves the sync
protocol forever. Every turn of :class:`MainLoop` feeds the hardware watchdog; an
exception in a turn drives every output low, reports FIRMWARE_FAULT and the loop goes on
(an exception while recovering ends the loop, and the watchdog resets the board).
"""

import device
import hal_rp2
import machine

WATCHDOG_TIMEOUT_MS = 2_000  # a turn takes at most one blocked USB write (500 ms) and more


class MainLoop:
    """The firmware between loop turns: hal, USB serial, device and watchdog."""

    def __init__(self):
        self.hal = hal_rp2.Rp2Hal()  # refuses a board it does not support
        self.serial = hal_rp2.UsbSerial()
        self.device = device.Device(self.hal, hal_rp2.boot_id(), hal_rp2.now_ticks())
        self.watchdog = machine.WDT(timeout=WATCHDOG_TIMEOUT_MS)

    def turn(self):
        """One turn of the loop; an exception in it is recovered from, not raised."""
        self.watchdog.feed()
        try:
            self._serve()
        except Exception:  # whatever failed, the outputs must go low
            self.hal.stop()
            self.device.recovered_from_fault(hal_rp2.now_ticks())
            self._send()

    def _serve(self):
        hal, mcu = self.hal, self.device
        data = self.serial.read()
        if data:
            mcu.receive(data, hal_rp2.now_ticks())
        late_ticks = hal.service()
        if late_ticks is not None:
            mcu.outputs_started(late_ticks, hal_rp2.now_ticks())
        edges, lost = hal.strobe_edges(mcu.event_room())
        for input_index, count in enumerate(lost):
            if count:
                mcu.strobe_edges_lost(input_index, count)
        for input_index, rising, ticks in edges:
            mcu.strobe_edge(input_index, rising, ticks)
        mcu.poll(hal_rp2.now_ticks())
        self._send()
        if not data:
            hal_rp2.sleep_briefly()

    def _send(self):
        frame = self.device.pop_frame()
        while frame is not None:
            self.serial.write(frame)
            self.watchdog.feed()
            frame = self.device.pop_frame()


def run():
    """Serve the sync protocol forever."""
    loop = MainLoop()
    while True:
        loop.turn()


if not hal_rp2.safe_mode_requested():
    run()
