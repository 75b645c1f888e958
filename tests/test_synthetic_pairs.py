"""The synthetic large-motion pairs (``capture_sessions.qa.synthetic_pairs``) mean what they
say: the displacement is zero at the anchor row, the GS seen through the displacement is
the RS, the motion is the one asked for, and the set spans what it promises."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from capture_sessions.qa.synthetic_pairs import PairSpec, large_motion_specs, synthesise


@pytest.mark.parametrize(
    "spec",
    [
        PairSpec(7, 300, 300, 0.0, 40.0, 2, True),
        PairSpec(8, 400, 640, 0.6, 5.0, 1, False),
        PairSpec(9, 300, 300, 1.0, 60.0, 2, False),
    ],
)
def test_a_synthetic_pair_agrees_with_its_truth(spec: PairSpec) -> None:
    pair = synthesise(spec)
    height, width = spec.height_px, spec.width_px
    assert pair.rs.shape[:2] == pair.gs.shape[:2] == (height, width)
    assert pair.rs.ndim == (3 if spec.colour else 2) and pair.rs.dtype == np.uint8
    assert pair.anchor_row == pytest.approx(spec.anchor_fraction * (height - 1))
    assert pair.motion_px == pytest.approx(spec.motion_px, rel=0.03)
    row = round(pair.anchor_row)
    assert np.abs(pair.displacement_px[row]).max() < 0.1 + 3 * pair.motion_px / height
    # The GS sampled where each RS pixel's content went is the RS (but near occlusions).
    ys, xs = np.indices((height, width), dtype=np.float32)
    d = pair.displacement_px
    rs, gs = (
        img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
        for img in (pair.rs, pair.gs)
    )
    seen = cv2.remap(gs, xs + d[..., 0], ys + d[..., 1], cv2.INTER_LINEAR)
    inside = (xs + d[..., 0] > 2) & (xs + d[..., 0] < width - 3)
    inside &= (ys + d[..., 1] > 2) & (ys + d[..., 1] < height - 3)
    difference = np.abs(seen.astype(float) - rs)[inside]
    assert np.median(difference) < 6 and np.mean(difference < 15) > 0.85


def test_the_same_spec_gives_the_same_pixels() -> None:
    spec = PairSpec(11, 300, 300, 0.3, 20.0, 2, True)
    first, again = synthesise(spec), synthesise(spec)
    assert np.array_equal(first.rs, again.rs) and np.array_equal(first.gs, again.gs)


def test_the_large_motion_set_spans_its_range() -> None:
    specs = large_motion_specs()
    assert len({s.seed for s in specs}) == len(specs) == 120
    per_300 = [s.motion_px * 300 / s.width_px for s in specs]
    assert min(per_300) == pytest.approx(1.0) and max(per_300) == pytest.approx(60.0)
    assert {s.anchor_fraction for s in specs} >= {0.0, 1.0}
    assert {(s.height_px, s.width_px) for s in specs} == {(300, 300), (400, 640)}
    assert {s.layers for s in specs} == {1, 2} and {s.colour for s in specs} == {False, True}
