"""Strobe timestamps that DMA writes into a ring, read in order, with every loss counted.

A strobe timestamper pushes each edge's timestamp into its PIO RX FIFO (8 words joined,
``push noblock``), and a garbage collection of a few milliseconds in the main loop would
overflow it without a trace. So a DMA channel per input drains the FIFO into a ring of
``RING_WORDS`` words in RAM as each word arrives, and the main loop reads the ring
behind it. The channel's transfer count, counting down from ``COUNT_START``, says how
many words it has written in all; a word the loop reaches after the DMA wrote over it is
lost: counted and reported to the host as event loss. The loop reads no more words at a
time than its transmit queue has room for events; the rest wait in the ring.

Every word has its index in the input's stream: the timestampers' first word is a rising
edge and then they alternate, so the index gives the polarity and a loss never swaps
rising and falling. Pure MicroPython.
"""

RING_BITS = 10  # the ring is 2**RING_BITS bytes, aligned to its size (DMA ring_size)
RING_WORDS = (1 << RING_BITS) // 4  # 256 words: 2 s of edges at 60 frames/s
# A small int on MicroPython (no allocation when read): at 120 edges/s on an input the
# channel runs 103 days before it stops.
COUNT_START = 0x3FFFFFFF


class StrobeRing:
    """The main loop's side of one input's DMA ring."""

    def __init__(self, capacity=RING_WORDS, count_start=COUNT_START):
        self.capacity = capacity
        self.count_start = count_start
        self.next_index = 0  # stream index of the next word to read
        self.lost = 0
        self.waiting = 0  # words left in the ring by the last drain

    def drain(self, transfer_count, read_slot, max_words):
        """The oldest new words (up to ``max_words``) as ``[(index, rising, word)]``, and
        how many were lost before them.

        ``transfer_count()`` reads the channel's TRANS_COUNT, ``read_slot(i)`` ring slot
        ``i``. The count is read again after the slots: a word the DMA may have overwritten
        while they were read is lost, not returned.
        """
        written = self.count_start - transfer_count()
        if written == self.next_index:  # nothing new: the common case, kept cheap
            self.waiting = 0
            return [], 0
        first = max(self.next_index, written - self.capacity)
        last = min(written, first + max(0, max_words))
        words = [(i, read_slot(i % self.capacity)) for i in range(first, last)]
        oldest_intact = self.count_start - transfer_count() - self.capacity
        kept = [(i, i % 2 == 0, word) for i, word in words if i >= oldest_intact]
        lost = last - self.next_index - len(kept)
        self.next_index = last
        self.waiting = written - last
        self.lost += lost
        return kept, lost
