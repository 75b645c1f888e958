"""The texture atlas: every plane's texture packed into one image, sampled by remap.

A frame is shaded with one bilinear ``cv2.remap`` of the uint8 atlas (``rgb_u8``,
``mono_u8``: 1/255 levels, OpenCV's 1/32-texel interpolation weights). The reference ray
caster (:meth:`rig.backends.sim.scene.Scene.shade`) samples the float32 atlas (``rgb``,
``mono``; OpenCV 5 float remap interpolates exactly). Besides the atlas,
:func:`build_tables` stacks the plane geometry the shading needs (centres, axes, half
sizes, outlines).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np

from rig.backends.sim.planes import Plane

LUMA_WEIGHTS = np.array([0.299, 0.587, 0.114], dtype=np.float32)  # Rec. 601, RGB order


def lookup(index: np.ndarray, table: np.ndarray) -> np.ndarray:
    """``table[index]`` for a uint8 index array of any shape (cv2.LUT, 256-entry table)."""
    full = np.zeros(256, dtype=np.float32)
    full[: table.size] = table
    flat = index.reshape(-1, index.shape[-1]) if index.ndim > 1 else index[None]
    return cv2.LUT(flat, full).reshape(index.shape)


def sample_atlas(
    atlas: np.ndarray, map_x: np.ndarray, map_y: np.ndarray, border: float
) -> np.ndarray:
    """Bilinear atlas lookup for maps of any shape (cv2 needs 2-D maps < 32767 wide)."""
    shape = map_x.shape
    if map_x.ndim != 2 or shape[1] >= 32767:
        n = map_x.size
        width = 4096
        rows = -(-n // width)
        pad = rows * width - n
        map_x = np.pad(map_x.ravel(), (0, pad), constant_values=-1e6).reshape(rows, width)
        map_y = np.pad(map_y.ravel(), (0, pad), constant_values=-1e6).reshape(rows, width)
    image = cv2.remap(
        atlas,
        map_x.astype(np.float32, copy=False),
        map_y.astype(np.float32, copy=False),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=(border,) * 4,
    )
    channels = image.shape[2:]
    return image.reshape(-1, *channels)[: int(np.prod(shape))].reshape(shape + channels)


def build_tables(planes: Sequence[Plane]) -> dict[str, Any]:
    """Plane geometry arrays and the texture atlas (1-texel replicated border per texture)."""
    padded = [cv2.copyMakeBorder(p.texture, 1, 1, 1, 1, cv2.BORDER_REPLICATE) for p in planes]
    width = max(t.shape[1] for t in padded)
    order = sorted(range(len(planes)), key=lambda i: -padded[i].shape[0])
    origin = {}
    x = y = shelf_h = 0
    for i in order:
        h, w = padded[i].shape[:2]
        if x + w > width:
            x, y, shelf_h = 0, y + shelf_h, 0
        origin[i] = (x, y)
        x, shelf_h = x + w, max(shelf_h, h)
    rgb = np.zeros((y + shelf_h, width, 3), dtype=np.float32)
    for i, (ox, oy) in origin.items():
        h, w = padded[i].shape[:2]
        rgb[oy : oy + h, ox : ox + w] = padded[i]
    # Index 0 is the background: zero scale and an offset far outside the atlas.
    scale_x, offset_x, scale_y, offset_y = ([0.0] for _ in range(4))
    for i, plane in enumerate(planes):
        h, w = plane.texture.shape[:2]
        ox, oy = origin[i]
        scale_x.append(0.5 * w)
        offset_x.append(ox + 1 + 0.5 * w - 0.5)  # local -1 -> left edge of texel 0
        scale_y.append(0.5 * h)
        offset_y.append(oy + 1 + 0.5 * h - 0.5)
    offset_x[0] = offset_y[0] = -1e6
    led = [i + 1 for i, p in enumerate(planes) if p.name == "led"]

    def table(v: list[float]) -> np.ndarray:
        return np.asarray(v, dtype=np.float32)

    mono = np.ascontiguousarray(rgb @ LUMA_WEIGHTS)
    return {
        "centres": np.stack([p.centre_m for p in planes]),
        "axes": np.stack([p.axes for p in planes]),
        "half_sizes": np.array([p.half_size_m for p in planes]),
        "outline": np.stack([p.outline_m() for p in planes]),
        "rgb": rgb,
        "mono": mono,
        "rgb_u8": to_u8(rgb),
        "mono_u8": to_u8(mono),
        "scale_x": table(scale_x),
        "offset_x": table(offset_x),
        "scale_y": table(scale_y),
        "offset_y": table(offset_y),
        "led_index": led[0] if led else None,
    }


def to_u8(intensity: np.ndarray) -> np.ndarray:
    """Intensity in [0, 1] as rounded, saturated uint8 DN (1.0 = 255)."""
    return np.clip(np.rint(intensity * 255.0), 0, 255).astype(np.uint8)
