"""The PIO programs of the firmware, kept once as pioasm text.

``hal_rp2`` turns each into an ``@rp2.asm_pio`` program with :func:`asm_pio_source`;
the host assembles the same text with a pioasm assembler to emulate it and to check the
translation. Cycle counts are stated per program; ``pio_plan`` computes the FIFO words.

The output state machines that start together in one CTRL write only count from that
start; a GS/LED sequencer started next to an RS train that is already running waits for
the RS pin's rising edge instead (no other signalling between state machines). Pure
MicroPython (string handling only).
"""

# RS trigger: a pulse train. FIFO words before start: lead (first rising edge at
# cycle lead + 6), high - 2, low - 2 (cycles; period = high + low).
RS_PULSE_TRAIN = """
.program rs_pulse_train
.side_set 1
    pull block      side 0
    mov y, osr      side 0
    pull block      side 0
    mov isr, osr    side 0
    pull block      side 0
lead:
    jmp y-- lead    side 0
.wrap_target
    mov x, isr      side 1
high:
    jmp x-- high    side 1
    mov x, osr      side 0
low:
    jmp x-- low     side 0
.wrap
"""

# GS trigger and LED: a pulse sequence. The first FIFO word picks where counting starts:
# 0 at the SM start, else at the next rising edge of the RS pin (input pin 0: ``in_base``
# is the RS pin; read through the 2-cycle input synchroniser). Then word pairs (gap - 4,
# high - 2): the rising edge comes gap cycles after the previous falling edge and stays
# high for high cycles. The first pair's gap counts from the start point instead, and the
# first rising edge comes 7 cycles after its word on both paths (pio_plan).
PULSE_SEQUENCE = """
.program pulse_sequence
.side_set 1
    pull block      side 0
    mov y, osr      side 0
    jmp !y first    side 0
    wait 0 pin 0    side 0
    wait 1 pin 0    side 0
first:
.wrap_target
    pull block      side 0
    mov x, osr      side 0
low:
    jmp x-- low     side 0
    pull block      side 0
    mov x, osr      side 1
high:
    jmp x-- high    side 1
.wrap
"""

# Strobe input: X counts down once every 2 cycles on every path, from 0xFFFFFFFF at
# cycle 0; the input (the jmp pin) is sampled every 2 cycles and each change pushes X
# (noblock; a DMA channel drains the joined 8-word RX FIFO into a RAM ring, see
# strobe_ring). An edge path takes 6 cycles with 3 decrements, so the count stays in step;
# every jmp x-- falls through to its own target, so the wrap of X after 2**32 decrements
# costs nothing. The first word is a rising edge.
STROBE_TIMESTAMPS = """
.program strobe_timestamps
    mov x, ~null
    jmp low
rose:
    mov isr, x
    jmp x-- rose_push
rose_push:
    push noblock
    jmp x-- high_dec
high_dec:
    jmp x-- high
high:
    jmp pin high_dec
    mov isr, x
    jmp x-- fell_push
fell_push:
    push noblock
    jmp x-- low_dec
.wrap_target
low_dec:
    jmp x-- low
low:
    jmp pin rose
.wrap
"""
# Cycles from a strobe timestamp (2 * decrements) to the sample that saw the edge.
STROBE_SAMPLE_OFFSET_CYCLES = 2

PROGRAMS = {
    "rs_pulse_train": RS_PULSE_TRAIN,
    "pulse_sequence": PULSE_SEQUENCE,
    "strobe_timestamps": STROBE_TIMESTAMPS,
}
# Extra @rp2.asm_pio arguments per program (Python source).
DECORATOR_ARGUMENTS = {
    "rs_pulse_train": "sideset_init=rp2.PIO.OUT_LOW",
    "pulse_sequence": "sideset_init=rp2.PIO.OUT_LOW",
    "strobe_timestamps": "fifo_join=rp2.PIO.JOIN_RX",
}

_JMP_CONDITIONS = {
    "!x": "not_x",
    "x--": "x_dec",
    "!y": "not_y",
    "y--": "y_dec",
    "x!=y": "x_not_y",
    "pin": "pin",
    "!osre": "not_osre",
}


def _source_operand(text):
    if text[0] in "~!":
        return "invert(" + text[1:].strip() + ")"
    if text.startswith("::"):
        return "reverse(" + text[2:].strip() + ")"
    return text


def _instruction(words):
    """asm_pio call for one pioasm instruction (without side-set and delay)."""
    op, args = words[0], words[1:]
    if op == "jmp":
        if len(args) == 1:
            return 'jmp("' + args[0] + '")'
        return "jmp(" + _JMP_CONDITIONS[args[0]] + ', "' + args[1] + '")'
    if op in ("pull", "push"):
        return op + "(" + ", ".join(args) + ")"
    if op == "mov":
        dest, source = " ".join(args).split(",")
        return "mov(" + dest.strip() + ", " + _source_operand(source.strip()) + ")"
    if op in ("set", "out", "in"):
        dest, value = " ".join(args).split(",")
        name = "in_" if op == "in" else op
        return name + "(" + dest.strip() + ", " + value.strip() + ")"
    if op == "wait":
        source = "gpio" if args[1] == "gpio" else args[1]
        return "wait(" + args[0] + ", " + source + ", " + args[2] + ")"
    if op == "irq":
        return "irq(" + args[-1] + ")"
    if op == "nop":
        return "nop()"
    raise ValueError("pioasm instruction not handled: " + op)


def asm_pio_source(name):
    """Python source of the ``@rp2.asm_pio`` function for program ``name``."""
    lines = ["@rp2.asm_pio(" + DECORATOR_ARGUMENTS[name] + ")", "def " + name + "():"]
    for raw in PROGRAMS[name].split("\n"):
        line = raw.split(";")[0].strip()
        if not line or line.startswith(".program") or line.startswith(".side_set"):
            continue
        if line == ".wrap_target":
            lines.append("    wrap_target()")
            continue
        if line == ".wrap":
            lines.append("    wrap()")
            continue
        if line.endswith(":"):
            lines.append('    label("' + line[:-1] + '")')
            continue
        delay = ""
        if line.endswith("]"):
            line, delay = line[:-1].split("[")
            delay = "[" + delay.strip() + "]"
        side = ""
        words = line.split()
        if "side" in words:
            at = words.index("side")
            side = ".side(" + words[at + 1] + ")"
            words = words[:at]
        lines.append("    " + _instruction(words) + side + delay)
    return "\n".join(lines) + "\n"
