"""Firmware entry point on the Pico: the main loop between USB serial, device and PIO."""

import device
import hal_rp2


def run():
    """Serve the sync protocol forever."""
    hal = hal_rp2.Rp2Hal()
    serial = hal_rp2.UsbSerial()
    mcu = device.Device(hal, hal_rp2.boot_id(), hal_rp2.now_ticks())
    while True:
        data = serial.read()
        if data:
            mcu.receive(data, hal_rp2.now_ticks())
        hal.service()
        edges, lost = hal.strobe_edges(mcu.event_room())
        for input_index, count in enumerate(lost):
            if count:
                mcu.strobe_edges_lost(input_index, count)
        for input_index, rising, ticks in edges:
            mcu.strobe_edge(input_index, rising, ticks)
        mcu.poll(hal_rp2.now_ticks())
        frame = mcu.pop_frame()
        while frame is not None:
            serial.write(frame)
            frame = mcu.pop_frame()
        if not data:
            hal_rp2.sleep_briefly()


if not hal_rp2.safe_mode_requested():
    run()
