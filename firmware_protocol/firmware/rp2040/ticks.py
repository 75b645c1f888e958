"""Device time units of the RP2040 firmware and their conversions (integers only).

A device tick is one PIO cycle at the 125 MHz system clock (8 ns, the grid the PIO
places edges on; docs/decisions/0004-device-ticks.md). The 1 MHz hardware timer gives
``TICKS_PER_US`` ticks per count; both clocks come from the same crystal. Integers
throughout: MicroPython floats are float32 on the RP2040. Pure MicroPython.
"""

SYS_CLOCK_HZ = 125_000_000
TICK_HZ = SYS_CLOCK_HZ
TICKS_PER_US = TICK_HZ // 1_000_000
CYCLES_PER_TICK = SYS_CLOCK_HZ // TICK_HZ
CYCLES_PER_US = SYS_CLOCK_HZ // 1_000_000
COUNTER_MODULUS = 1 << 32


def us_to_ticks(us):
    """Device ticks in ``us`` whole microseconds."""
    return us * TICKS_PER_US


def ticks_to_us(ticks):
    """Whole microseconds in ``ticks`` (rounded down)."""
    return ticks // TICKS_PER_US


def ticks_to_cycles(ticks):
    """PIO cycles in ``ticks``."""
    return ticks * CYCLES_PER_TICK


def cycles_to_ticks(cycles):
    """Device ticks in ``cycles`` PIO cycles (rounded down)."""
    return cycles // CYCLES_PER_TICK


def unwrap_down_counter(raw, approx_count):
    """Full count of a 32-bit down counter that started at 0xFFFFFFFF and now reads ``raw``.

    The counter wraps every 2**32 decrements (about 69 s for the strobe timestamper);
    ``approx_count`` (from the hardware timer, good to far better than 2**31 decrements)
    picks the wrap.
    """
    low = (0xFFFFFFFF - raw) & 0xFFFFFFFF
    wraps = (approx_count - low + COUNTER_MODULUS // 2) // COUNTER_MODULUS
    return low + wraps * COUNTER_MODULUS
