"""Anchor lists as people type them: ``0,0.25,0.5`` (fractions of the output image height).

The timing solver (:mod:`capture_sessions.timing`) checks and places the fractions; this
only turns the text into numbers.
"""

from __future__ import annotations


def parse_anchor_fractions(text: str, what: str = "anchor fractions") -> tuple[float, ...]:
    """Parse ``0,0.25,0.5`` into fractions; ValueError naming ``what`` (e.g. the option).

    Empty items are skipped (``0,0.5,`` is two fractions); no fraction at all is an error.
    """
    try:
        values = tuple(float(item) for item in text.split(",") if item.strip())
    except ValueError:
        raise ValueError(f"{what} {text!r}: expected numbers like 0,0.25,0.5") from None
    if not values:
        raise ValueError(f"{what} needs at least one fraction")
    return values
