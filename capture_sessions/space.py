"""How much disk a session will take, checked against the free space before it starts.

A pair is two uncompressed 8-bit TIFFs of the output size (RS and the GS registered onto
it) plus, with raw frames, the full-size GS frame and a share of the full-size RS frame
(one per RS trigger, shared by the pairs of that trigger). Deflate (``compress_pairs``)
only makes the files smaller, so the estimate is an upper bound.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

TIFF_OVERHEAD_BYTES = 8_192  # tags and the ImageDescription JSON of one file
MANIFEST_BYTES_PER_PAIR = 1_024  # the pair's row in manifest.sqlite (and its WAL)
FREE_MARGIN_BYTES = 512 * 1024**2  # left free for the system and the manifest's growth ...
FREE_MARGIN_SHARE = 0.05  # ... or this share of a smaller filesystem


class InsufficientSpaceError(ValueError):
    """The session would not fit on the disk of the data root."""


@dataclass(frozen=True)
class ImageSizes:
    """Output and raw frame sizes of a session, in pixels and channels."""

    output_width_px: int
    output_height_px: int
    rs_channels: int
    gs_channels: int
    raw_rs_px: int = 0  # width * height * channels of a full RS frame; 0 without raw
    raw_gs_px: int = 0


def bytes_per_pair(sizes: ImageSizes, pairs_per_rs_trigger: int) -> int:
    """Upper bound of the bytes one pair adds to the session."""
    output = sizes.output_width_px * sizes.output_height_px
    total = output * (sizes.rs_channels + sizes.gs_channels) + 2 * TIFF_OVERHEAD_BYTES
    if sizes.raw_gs_px:
        total += sizes.raw_gs_px + TIFF_OVERHEAD_BYTES
    if sizes.raw_rs_px:
        total += (sizes.raw_rs_px + TIFF_OVERHEAD_BYTES) // max(1, pairs_per_rs_trigger)
    return total + MANIFEST_BYTES_PER_PAIR


def planned_pairs(
    pairs: int | None, duration_s: float | None, fps: float, pairs_per_rs_trigger: int
) -> int | None:
    """Pairs the session will record at most (None: it runs until stopped)."""
    if pairs is not None:
        return pairs
    if duration_s is not None:
        return int(duration_s * fps * pairs_per_rs_trigger) + 1
    return None


def require_room(data_root: Path, pairs: int | None, pair_bytes: int) -> int | None:
    """The session's estimated bytes; InsufficientSpaceError naming the numbers and the fix
    when they exceed the free space of ``data_root`` less a margin (None: unbounded)."""
    if pairs is None:
        return None
    needed = pairs * pair_bytes
    probe = data_root
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    usage = shutil.disk_usage(probe)
    margin = min(FREE_MARGIN_BYTES, int(FREE_MARGIN_SHARE * usage.total))
    free = usage.free - margin
    if needed > free:
        fits = max(0, free // pair_bytes)
        raise InsufficientSpaceError(
            f"this session needs up to {needed / 1e9:.2f} GB ({pairs} pairs of "
            f"{pair_bytes / 1e6:.2f} MB) but {max(free, 0) / 1e9:.2f} GB are free under "
            f"{data_root} (keeping {margin / 1e9:.2f} GB spare): record at most "
            f"{fits} pairs (--pairs) or a shorter --duration, leave out --raw, or free space"
        )
    return needed
