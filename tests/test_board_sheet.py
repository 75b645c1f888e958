"""`rig calibrate board`: the printable board renders, is detected, and is at true scale."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import cv2
import numpy as np
import pytest

from calibration.board_sheet import PAPERS_MM, board_rectangles_mm, write_board_sheet
from calibration.charuco import BoardDetector, BoardError, BoardSpec
from rig.testing.cli import run_rig

DPI = 200.0
PX_PER_MM = DPI / 25.4
DEFAULT = BoardSpec(11, 8, 20.0, 15.0)  # the --board-* defaults of rig calibrate


def _render_pdf(path: Path) -> tuple[np.ndarray, tuple[float, float]]:
    """The page as an 8-bit grey image at ``DPI`` (pdfium, a real PDF renderer), and its size mm."""
    pdfium = pytest.importorskip("pypdfium2")
    page = pdfium.PdfDocument(str(path))[0]
    width_pt, height_pt = page.get_size()
    image = np.asarray(page.render(scale=DPI / 72).to_pil().convert("L"))
    return image, (width_pt * 25.4 / 72, height_pt * 25.4 / 72)


def _square_px(board: BoardSpec, image: np.ndarray) -> float:
    """The median distance between neighbouring detected corners, in pixels."""
    detection = BoardDetector(board).detect(image, mirrored=False)
    assert detection.n_corners == board.corner_count  # every corner of the printed board
    by_id = dict(zip(detection.ids, detection.corners_px, strict=True))
    steps = [
        np.linalg.norm(by_id[i + 1] - by_id[i])
        for i in by_id
        if i + 1 in by_id and (i + 1) % (board.squares_x - 1)
    ]
    return float(np.median(steps))


@pytest.mark.parametrize(
    ("board", "paper"),
    [(DEFAULT, "A4"), (BoardSpec(7, 5, 30.0, 22.0, "DICT_4X4_50"), "A3"), (DEFAULT, "letter")],
)
def test_the_pdf_renders_to_a_board_that_is_detected_at_true_scale(tmp_path, board, paper):
    path = write_board_sheet(board, tmp_path / "board.pdf", paper)
    image, page_mm = _render_pdf(path)
    assert sorted(page_mm) == pytest.approx(sorted(PAPERS_MM[paper]), abs=0.5)
    assert _square_px(board, image) == pytest.approx(board.square_mm * PX_PER_MM, rel=0.002)


def test_the_svg_is_in_millimetres_and_holds_the_same_board(tmp_path):
    """No SVG renderer is installed: the shapes are drawn from the file's own numbers."""
    path = write_board_sheet(DEFAULT, tmp_path / "board.svg", "A4")
    root = ET.parse(path).getroot()
    ns = {"svg": "http://www.w3.org/2000/svg"}
    width_mm, height_mm = (float(root.get(k).removesuffix("mm")) for k in ("width", "height"))
    assert root.get("viewBox") == f"0 0 {width_mm:g} {height_mm:g}"
    group = root.find("svg:g", ns)
    dx, dy = (float(v) for v in group.get("transform")[len("translate(") : -1].split())
    image = np.full((round(height_mm * PX_PER_MM), round(width_mm * PX_PER_MM)), 255, np.uint8)
    rects = group.findall("svg:rect", ns)
    assert len(rects) == len(board_rectangles_mm(DEFAULT))
    for rect in rects:
        x, y, w, h = (float(rect.get(k)) for k in ("x", "y", "width", "height"))
        top_left = (round((dx + x) * PX_PER_MM), round((dy + y) * PX_PER_MM))
        bottom_right = (round((dx + x + w) * PX_PER_MM) - 1, round((dy + y + h) * PX_PER_MM) - 1)
        cv2.rectangle(image, top_left, bottom_right, 0, thickness=-1)
    assert _square_px(DEFAULT, image) == pytest.approx(DEFAULT.square_mm * PX_PER_MM, rel=0.005)
    assert "--board-squares 11x8 --square-mm 20 --marker-mm 15" in path.read_text()


def test_a_board_too_large_for_the_paper_is_refused_with_the_size_that_fits(tmp_path):
    with pytest.raises(BoardError, match=r"at most 21\.\d mm"):
        write_board_sheet(BoardSpec(11, 8, 40.0, 30.0), tmp_path / "board.pdf", "A4")
    assert not (tmp_path / "board.pdf").exists()


def test_the_command_writes_the_board_and_names_its_options(tmp_path):
    out = tmp_path / "board.pdf"
    result = run_rig("calibrate", "board", "--out", str(out), "--paper", "A3")
    assert result.returncode == 0, result.stderr
    assert "11x8 squares of 20 mm" in result.stdout and out.stat().st_size > 0
    bad = run_rig("calibrate", "board", "--out", str(tmp_path / "board.png"))
    assert bad.returncode != 0 and ".pdf or .svg" in bad.stderr
