"""A printable ChArUco board at true scale: every black square and marker cell as a shape.

:func:`board_rectangles_mm` takes the board from OpenCV itself (its marker positions and
each marker's bits), so the printed board is the one :class:`~calibration.charuco.BoardSpec`
detects. :func:`write_board_sheet` puts it, centred, on a page (A4, A3 or US letter, turned
to whichever way it fits) as a PDF (fpdf2) or an SVG (ElementTree), with the board's
parameters and the ``rig calibrate`` options to use with it printed beneath it.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from calibration.charuco import BoardError, BoardSpec

PAPERS_MM = {"A4": (210.0, 297.0), "A3": (297.0, 420.0), "letter": (215.9, 279.4)}
MARGIN_MM = 12.0  # printers do not reach the paper's edge
TEXT_MM = 4.0  # line height of the printed parameters
TEXT_LINES = 3


@dataclass(frozen=True)
class Rect:
    """An axis-aligned black rectangle in board millimetres (x right, y down)."""

    x_mm: float
    y_mm: float
    width_mm: float
    height_mm: float


def board_rectangles_mm(board: BoardSpec) -> list[Rect]:
    """The board's black squares and marker cells (each row's run of cells as one
    rectangle, so a print shows no seams), from OpenCV's own board layout."""
    cv_board = board.cv_board
    dictionary = cv_board.getDictionary()
    side = board.square_mm
    cells = dictionary.markerSize + 2  # the bits and their one-cell black border
    cell_mm = board.marker_mm / cells
    with_marker = set()
    rects = []
    for marker_id, corners in zip(cv_board.getIds().ravel(), cv_board.getObjPoints(), strict=True):
        x0, y0 = np.asarray(corners, dtype=np.float64).reshape(-1, 3)[0, :2]
        with_marker.add((int(x0 // side), int(y0 // side)))
        black = cv2.aruco.generateImageMarker(dictionary, int(marker_id), cells) == 0
        for row in range(cells):
            for start, stop in _runs(black[row]):
                rects.append(
                    Rect(float(x0 + start * cell_mm), float(y0 + row * cell_mm),
                         (stop - start) * cell_mm, cell_mm)
                )  # fmt: skip
    for row in range(board.squares_y):
        for col in range(board.squares_x):
            if (col, row) not in with_marker:
                rects.append(Rect(col * side, row * side, side, side))
    return rects


def _runs(flags: np.ndarray) -> list[tuple[int, int]]:
    """``[(start, stop), ...]`` of the runs of True in a row."""
    edges = np.diff(np.concatenate([[0], flags.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1), strict=True))


def page_layout(board: BoardSpec, paper: str) -> tuple[float, float, float, float]:
    """``(page_width_mm, page_height_mm, board_x_mm, board_y_mm)``: the board centred on the
    page, portrait or landscape, whichever fits; BoardError with the largest square that
    would fit otherwise."""
    if paper not in PAPERS_MM:
        raise BoardError(f"unknown paper {paper!r}; use one of {', '.join(PAPERS_MM)}")
    board_w, board_h = board.squares_x * board.square_mm, board.squares_y * board.square_mm
    text_h = TEXT_LINES * TEXT_MM + TEXT_MM
    for page_w, page_h in (PAPERS_MM[paper], PAPERS_MM[paper][::-1]):
        room_w, room_h = page_w - 2 * MARGIN_MM, page_h - 2 * MARGIN_MM - text_h
        if board_w <= room_w and board_h <= room_h:
            return page_w, page_h, (page_w - board_w) / 2, MARGIN_MM + (room_h - board_h) / 2
    short, long_ = sorted(PAPERS_MM[paper])
    fit_mm = max(
        min((w - 2 * MARGIN_MM) / board.squares_x, (h - 2 * MARGIN_MM - text_h) / board.squares_y)
        for w, h in ((short, long_), (long_, short))
    )
    raise BoardError(
        f"a {board.squares} board of {board.square_mm:g} mm squares does not fit on {paper} "
        f"with {MARGIN_MM:g} mm margins; use squares of at most {int(fit_mm * 10) / 10:g} mm "
        "(and markers about 3/4 of that), or a larger paper"
    )


def sheet_text(board: BoardSpec) -> list[str]:
    """The lines printed under the board: what it is and how to tell ``rig calibrate``."""
    legacy = " --legacy-pattern" if board.legacy_pattern else ""
    options = (
        f"--board-squares {board.squares} --square-mm {board.square_mm:g} "
        f"--marker-mm {board.marker_mm:g} --dictionary {board.dictionary}{legacy}"
    )
    return [
        f"ChArUco {board.describe()}",
        f"rig calibrate intrinsics/homography ... {options}",
        "Print at 100 % (no fit-to-page); measure one square: it must be "
        f"{board.square_mm:g} mm, else pass the measured --square-mm and --marker-mm.",
    ]


def write_board_sheet(board: BoardSpec, path: Path, paper: str = "A4") -> Path:
    """Write the board on one page as ``path`` (.pdf or .svg); return the path."""
    suffix = path.suffix.lower()
    if suffix not in (".pdf", ".svg"):
        raise BoardError(f"{path}: the board is written as .pdf or .svg, not {suffix or '?'}")
    page_w, page_h, x0, y0 = page_layout(board, paper)
    rects = board_rectangles_mm(board)
    lines = sheet_text(board)
    text_y = y0 + board.squares_y * board.square_mm + 2 * TEXT_MM
    if suffix == ".pdf":
        _write_pdf(path, (page_w, page_h), rects, (x0, y0), lines, text_y)
    else:
        _write_svg(path, (page_w, page_h), rects, (x0, y0), lines, text_y)
    return path


def _write_pdf(path, page_mm, rects, origin_mm, lines, text_y_mm) -> None:
    from fpdf import FPDF

    pdf = FPDF(unit="mm", format=page_mm)
    pdf.set_margins(0, 0)
    pdf.set_auto_page_break(False)
    pdf.add_page()
    pdf.set_fill_color(0, 0, 0)
    for r in rects:
        pdf.rect(origin_mm[0] + r.x_mm, origin_mm[1] + r.y_mm, r.width_mm, r.height_mm, "F")
    pdf.set_font("Helvetica", size=8)
    for i, line in enumerate(lines):
        pdf.text(MARGIN_MM, text_y_mm + i * TEXT_MM, line)
    pdf.output(str(path))


def _write_svg(path, page_mm, rects, origin_mm, lines, text_y_mm) -> None:
    width, height = page_mm
    svg = ET.Element(
        "svg",
        xmlns="http://www.w3.org/2000/svg",
        width=f"{width:g}mm",
        height=f"{height:g}mm",
        viewBox=f"0 0 {width:g} {height:g}",
    )
    ET.SubElement(svg, "rect", x="0", y="0", width=f"{width:g}", height=f"{height:g}", fill="white")
    board = ET.SubElement(
        svg, "g", fill="black", transform=f"translate({origin_mm[0]:g} {origin_mm[1]:g})"
    )
    for r in rects:
        ET.SubElement(
            board, "rect", x=f"{r.x_mm:g}", y=f"{r.y_mm:g}", width=f"{r.width_mm:g}",
            height=f"{r.height_mm:g}",
        )  # fmt: skip
    for i, line in enumerate(lines):
        text = ET.SubElement(
            svg, "text", x=f"{MARGIN_MM:g}", y=f"{text_y_mm + i * TEXT_MM:g}",
            style="font: 3px sans-serif",
        )  # fmt: skip
        text.text = line
    ET.ElementTree(svg).write(path, encoding="utf-8", xml_declaration=True)
