"""The demo's contact sheet: labelled columns, every anchor row visible (also row 0)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from capture_sessions import open_session
from rig.demo import SHEET_HEADER_PX, SHEET_PAD_PX, contact_sheet


def test_the_sheet_has_a_header_and_marks_each_anchor_row_in_its_margin(
    recorded_session: Path, tmp_path: Path
) -> None:
    records = list(open_session(recorded_session).pairs())
    sheet = cv2.imread(str(contact_sheet(recorded_session, records, tmp_path)))
    anchors = sorted({r["anchor_fraction"] for r in records})
    height = records[0]["height"] + 2 * SHEET_PAD_PX
    assert sheet.shape[0] == SHEET_HEADER_PX + len(anchors) * height
    assert np.count_nonzero(sheet[: SHEET_HEADER_PX - 2] > 100) > 0  # the column names
    for i, fraction in enumerate(anchors):
        record = next(r for r in records if r["anchor_fraction"] == fraction)
        y = SHEET_HEADER_PX + i * height + SHEET_PAD_PX + round(record["anchor_row_output"])
        b, g, r = (int(v) for v in sheet[y, 2])  # in the left margin, outside the image
        assert r > 200 and g < 60 and b < 60, (fraction, (b, g, r))
