"""ChArUco board description and corner detection, mirror-aware.

See docs/timing-model.md, "Registration through the mirror".

Uses the OpenCV 4.7+/5.x API (``cv2.aruco.CharucoBoard``, ``CharucoDetector.detectBoard``);
output shapes differ between versions, so every array is reshaped to (-1, 2). ArUco
markers do not decode in a mirrored image (the GS view through the beam splitter): the
image is flipped left-right before detection and the corners are mapped back with
``x = width - 1 - x_flipped``, so corners are always in the coordinates of the image given.
Board object points are in millimetres, so board poses come out in millimetres too.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from strictdata import from_dict, load_json, load_toml

DEFAULT_DICTIONARY = "DICT_5X5_250"
MIN_MARKERS_UNMIRRORED = 4  # fewer decoded markers: try the mirrored image (mirrored=None)


class CalibrationInputError(ValueError):
    """The images or options do not allow a calibration; the message says what to do."""


class BoardError(CalibrationInputError):
    """The board description is invalid or does not match what the images show."""


def parse_squares(text: str) -> tuple[int, int]:
    """``"11x8"`` -> (11, 8): columns x rows of chessboard squares."""
    parts = text.lower().replace(" ", "").split("x")
    try:
        cols, rows = (int(p) for p in parts)
    except ValueError:
        raise BoardError(
            f"board squares {text!r}: expected COLUMNSxROWS, e.g. 11x8 (count the squares)"
        ) from None
    return cols, rows


@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board: squares (columns, rows), their sizes and the marker dictionary.

    ``legacy_pattern``: boards printed with OpenCV < 4.6 or calib.io with an even number of
    rows use the old layout; OpenCV then finds markers but no corners.
    """

    squares_x: int
    squares_y: int
    square_mm: float
    marker_mm: float
    dictionary: str = DEFAULT_DICTIONARY
    legacy_pattern: bool = False

    def __post_init__(self) -> None:
        if self.squares_x < 2 or self.squares_y < 2:
            raise BoardError(f"a ChArUco board needs at least 2x2 squares, got {self.squares}")
        if not 0 < self.marker_mm < self.square_mm:
            raise BoardError(
                f"marker size {self.marker_mm} mm must be positive and smaller than the "
                f"square size {self.square_mm} mm (measure both on the printed board)"
            )
        if not self.dictionary.startswith("DICT_") or not hasattr(cv2.aruco, self.dictionary):
            raise BoardError(
                f"unknown ArUco dictionary {self.dictionary!r}; use a name like DICT_5X5_250 "
                "(printed on the board or in the board file)"
            )
        size = self._dictionary.bytesList.shape[0]
        if self.marker_count > size:
            raise BoardError(
                f"a {self.squares} board needs {self.marker_count} markers but "
                f"{self.dictionary} has only {size}; check --board-squares and --dictionary"
            )

    @classmethod
    def from_file(cls, path: str | Path) -> BoardSpec:
        """Read a board file (JSON or TOML) with keys squares ("11x8" or [11, 8]), square_mm,
        marker_mm and optionally dictionary and legacy_pattern."""
        path = Path(path)
        load = load_toml if path.suffix == ".toml" else load_json
        data = load(path, "board file")  # ConfigError if unreadable
        try:
            squares = data.pop("squares")
            cols, rows = parse_squares(squares) if isinstance(squares, str) else squares
            return from_dict(cls, {"squares_x": cols, "squares_y": rows, **data}, "")
        except (KeyError, TypeError, ValueError) as error:
            raise BoardError(
                f"board file {path}: {error}; expected keys squares, square_mm, marker_mm, "
                "dictionary, legacy_pattern"
            ) from None

    @property
    def squares(self) -> str:
        """``"11x8"``."""
        return f"{self.squares_x}x{self.squares_y}"

    @property
    def marker_count(self) -> int:
        """Number of ArUco markers on the board (ids 0 .. count - 1)."""
        return self.squares_x * self.squares_y // 2

    @property
    def corner_count(self) -> int:
        """Number of inner chessboard corners (ChArUco corner ids 0 .. count - 1)."""
        return (self.squares_x - 1) * (self.squares_y - 1)

    def describe(self) -> str:
        """Human-readable one-liner."""
        legacy = ", legacy pattern" if self.legacy_pattern else ""
        return (
            f"{self.squares} squares of {self.square_mm:g} mm, {self.marker_mm:g} mm markers, "
            f"{self.dictionary}{legacy}"
        )

    def as_dict(self) -> dict[str, Any]:
        """Plain data for calibration files and JSON output."""
        return asdict(self)

    @cached_property
    def _dictionary(self) -> cv2.aruco.Dictionary:
        return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))

    @cached_property
    def cv_board(self) -> cv2.aruco.CharucoBoard:
        """The OpenCV board (millimetre units)."""
        board = cv2.aruco.CharucoBoard(
            (self.squares_x, self.squares_y), self.square_mm, self.marker_mm, self._dictionary
        )
        board.setLegacyPattern(self.legacy_pattern)
        return board

    @cached_property
    def corners_mm(self) -> np.ndarray:
        """Board-frame positions (K, 3) mm of the chessboard corners, by corner id (z = 0)."""
        return np.asarray(self.cv_board.getChessboardCorners(), dtype=np.float64).reshape(-1, 3)


@dataclass(frozen=True)
class Detection:
    """ChArUco corners found in one image, in that image's pixel coordinates."""

    ids: np.ndarray  # (N,) int: ChArUco corner ids
    corners_px: np.ndarray  # (N, 2) float64
    marker_ids: np.ndarray  # (M,) int: decoded ArUco marker ids
    mirrored: bool  # the image was flipped left-right to decode the markers
    width_px: int
    height_px: int

    @property
    def n_corners(self) -> int:
        """Number of corners found."""
        return len(self.ids)


def to_gray(image: np.ndarray) -> np.ndarray:
    """An 8-bit single-channel view of ``image`` (grey, or 3/4-channel colour)."""
    if image.dtype != np.uint8:
        raise ValueError(f"expected an 8-bit image, got {image.dtype}")
    if image.ndim == 2:
        return image
    if image.ndim == 3 and image.shape[2] in (3, 4):
        code = cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        return cv2.cvtColor(image, code)
    raise ValueError(f"expected a grey or colour image, got shape {image.shape}")


class BoardDetector:
    """Finds the corners of one board in images; reuse it across views."""

    def __init__(self, board: BoardSpec) -> None:
        self.board = board
        self._detector = cv2.aruco.CharucoDetector(board.cv_board)

    def detect(self, image: np.ndarray, mirrored: bool | None = None) -> Detection:
        """Detect the board in ``image``; ``mirrored`` None tries as-is, then flipped."""
        gray = to_gray(image)
        if mirrored is not None:
            return self._detect(gray, mirrored)
        direct = self._detect(gray, False)
        if len(direct.marker_ids) >= MIN_MARKERS_UNMIRRORED:
            return direct
        flipped = self._detect(gray, True)
        return flipped if len(flipped.marker_ids) > len(direct.marker_ids) else direct

    def _detect(self, gray: np.ndarray, mirrored: bool) -> Detection:
        height, width = gray.shape
        source = np.ascontiguousarray(gray[:, ::-1]) if mirrored else gray
        corners, ids, _, marker_ids = self._detector.detectBoard(source)
        if ids is None or corners is None:
            ids_out, corners_out = np.zeros(0, dtype=int), np.zeros((0, 2))
        else:
            ids_out = np.asarray(ids, dtype=int).reshape(-1)
            corners_out = np.asarray(corners, dtype=np.float64).reshape(-1, 2).copy()
            if mirrored:
                corners_out[:, 0] = width - 1 - corners_out[:, 0]
        markers = np.zeros(0, dtype=int) if marker_ids is None else marker_ids.reshape(-1)
        return Detection(ids_out, corners_out, markers.astype(int), mirrored, width, height)


def explain_missing_board(board: BoardSpec, detections: list[Detection], where: str) -> str:
    """Why no corners were found in ``detections`` (of images in ``where``), and what to do."""
    markers = np.concatenate([d.marker_ids for d in detections]) if detections else np.zeros(0)
    if markers.size == 0:
        return (
            f"no ChArUco board found in any of the {len(detections)} images in {where}: no "
            f"{board.dictionary} marker decoded. Check that the board is in view, in focus and "
            "well lit, and that --dictionary matches the printed board"
        )
    highest = int(markers.max())
    hint = (
        f"the images show marker ids up to {highest}, more than the {board.marker_count} markers "
        f"of a {board.squares} board"
        if highest >= board.marker_count
        else f"the marker layout does not fit a {board.squares} board"
    )
    legacy = (
        " If the board was made with OpenCV < 4.6 or by calib.io, pass --legacy-pattern."
        if board.squares_y % 2 == 0
        else ""
    )
    return (
        f"markers decode in {where} but no ChArUco corners match the board "
        f"{board.describe()}: {hint}. Count the squares of the printed board and pass them "
        f"with --board-squares COLUMNSxROWS (or fix the board file).{legacy}"
    )
