"""Quality checks of recorded pairs from their pixels: the anchor row, motion, exposure."""
