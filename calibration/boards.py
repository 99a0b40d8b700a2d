"""Calibration boards: ChArUco (OpenCV's ``cv2.aruco.CharucoBoard``) and plain checkerboards.

A board is named by a short string, so the same text works on the command line and in files::

    charuco:7x5:30:22:DICT_5X5_100     # squares x × y, square 30 mm, marker 22 mm, dictionary
    checkerboard:9x6:25                # squares x × y (8 × 5 inner corners), square 25 mm

Board frame (OpenCV's): origin at the board's outer top-left corner, x along the squares_x
direction, y down the board, z into the board (so the camera sees it from -z). Corner ``i`` of
``object_points()`` is ChArUco corner id ``i``; checkerboard corners are numbered row by row.

ChArUco is the board to use: each corner is identified, so partial views near the image border
(where a fisheye needs data most) count, and the board pose is unambiguous. A checkerboard must be
seen whole and is 180°-ambiguous when both inner-corner counts are odd or both even, so the hand-eye
and camera-extrinsics tools refuse it.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from functools import cached_property

import numpy as np

KINDS = ("charuco", "checkerboard")
MIN_CORNERS = 6  # fewer identified corners than this is not a usable view


class BoardError(ValueError):
    """A board description that cannot be used."""


@dataclass(frozen=True)
class BoardView:
    """The corners of one board found in one image: ids, pixels (u, v) and board-frame points (m)."""

    ids: np.ndarray  # (N,) int
    image_points: np.ndarray  # (N, 2) float64, pixel-centre convention (as camera_model.py)
    object_points: np.ndarray  # (N, 3) float64, board frame, metres

    def __len__(self) -> int:
        return int(self.ids.shape[0])


@dataclass(frozen=True)
class BoardSpec:
    kind: str = "charuco"
    squares_x: int = 7
    squares_y: int = 5
    square_m: float = 0.030
    marker_m: float = 0.022
    dictionary: str = "DICT_5X5_100"

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise BoardError(f"board kind must be one of {', '.join(KINDS)}, not {self.kind!r}")
        if not (2 <= self.squares_x <= 64 and 2 <= self.squares_y <= 64):
            raise BoardError("a board needs 2..64 squares in each direction")
        if self.kind == "checkerboard" and (self.squares_x < 3 or self.squares_y < 3):
            raise BoardError("a checkerboard needs at least 3 × 3 squares (2 × 2 inner corners)")
        if not (0.001 <= self.square_m <= 1.0):
            raise BoardError(f"square size {self.square_m * 1000:g} mm is outside 1..1000 mm")
        if self.kind == "charuco":
            if not (0.0 < self.marker_m < self.square_m):
                raise BoardError("the ChArUco marker must be smaller than the square")
            import cv2

            if not self.dictionary.startswith("DICT_") or not hasattr(cv2.aruco, self.dictionary):
                raise BoardError(f"unknown ArUco dictionary {self.dictionary!r} (e.g. DICT_5X5_100)")
            n_markers = (self.squares_x * self.squares_y) // 2
            m = re.search(r"_(\d+)$", self.dictionary)  # DICT_5X5_100 holds 100 markers
            size = int(m.group(1)) if m else 0
            if size and n_markers > size:
                raise BoardError(f"{self.squares_x}×{self.squares_y} squares need {n_markers} markers; "
                                 f"{self.dictionary} has {size}")

    # -- naming -------------------------------------------------------------------------------------
    @classmethod
    def parse(cls, text: str) -> BoardSpec:
        """``charuco:7x5:30:22[:DICT_5X5_100]`` or ``checkerboard:9x6:25`` (sizes in millimetres)."""
        parts = text.strip().split(":")
        kind = parts[0].lower()
        try:
            if kind == "charuco" and len(parts) in (4, 5):
                sx, sy = _grid(parts[1])
                return cls("charuco", sx, sy, float(parts[2]) / 1000, float(parts[3]) / 1000,
                           parts[4] if len(parts) == 5 else "DICT_5X5_100")
            if kind == "checkerboard" and len(parts) == 3:
                sx, sy = _grid(parts[1])
                return cls("checkerboard", sx, sy, float(parts[2]) / 1000, 0.0, "")
        except ValueError as e:
            if isinstance(e, BoardError):
                raise
            raise BoardError(f"cannot read board {text!r}: {e}") from None
        raise BoardError(f"board must look like charuco:7x5:30:22:DICT_5X5_100 or checkerboard:9x6:25, "
                         f"not {text!r}")

    def __str__(self) -> str:
        if self.kind == "charuco":
            return (f"charuco:{self.squares_x}x{self.squares_y}:{self.square_m * 1000:g}:"
                    f"{self.marker_m * 1000:g}:{self.dictionary}")
        return f"checkerboard:{self.squares_x}x{self.squares_y}:{self.square_m * 1000:g}"

    # -- geometry -----------------------------------------------------------------------------------
    @property
    def inner(self) -> tuple[int, int]:
        return self.squares_x - 1, self.squares_y - 1

    @property
    def size_m(self) -> tuple[float, float]:
        return self.squares_x * self.square_m, self.squares_y * self.square_m

    @cached_property
    def _object_points(self) -> np.ndarray:
        nx, ny = self.inner
        j, i = np.mgrid[0:ny, 0:nx]
        pts = np.stack([(i.ravel() + 1) * self.square_m, (j.ravel() + 1) * self.square_m,
                        np.zeros(nx * ny)], axis=1)
        pts.setflags(write=False)
        return pts

    def object_points(self) -> np.ndarray:
        """(N, 3) every inner corner in the board frame (metres); row i is corner id i."""
        return self._object_points

    @property
    def centre(self) -> np.ndarray:
        w, h = self.size_m
        return np.array([w / 2, h / 2, 0.0])

    # -- OpenCV -------------------------------------------------------------------------------------
    @cached_property
    def cv_board(self):
        import cv2

        if self.kind != "charuco":
            return None
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_m, self.marker_m, d)

    def image(self, px_per_square: int = 100, margin_px: int = 0) -> np.ndarray:
        """A grey uint8 picture of the board (for printing, and for rendering synthetic views); board
        point (X, Y) is at pixel (X·ppm − 0.5 + margin, Y·ppm − 0.5 + margin), ppm = px_per_square/square."""
        w, h = self.squares_x * px_per_square, self.squares_y * px_per_square
        if self.kind == "charuco":
            img = self.cv_board.generateImage((w + 2 * margin_px, h + 2 * margin_px), marginSize=margin_px,
                                              borderBits=1)
            return np.ascontiguousarray(img)
        j, i = np.mgrid[0:self.squares_y, 0:self.squares_x]
        cells = np.where((i + j) % 2 == 0, 0, 255).astype(np.uint8)
        img = np.kron(cells, np.ones((px_per_square, px_per_square), np.uint8))
        if margin_px:
            img = np.pad(img, margin_px, constant_values=255)
        return img

    def detector(self) -> BoardDetector:
        return BoardDetector(self)


def _grid(text: str) -> tuple[int, int]:
    m = re.fullmatch(r"(\d+)[xX×](\d+)", text.strip())
    if not m:
        raise BoardError(f"squares must be written like 7x5, not {text!r}")
    return int(m.group(1)), int(m.group(2))


class BoardDetector:
    """Finds a board's corners in an image (grey or BGR uint8) with sub-pixel accuracy."""

    def __init__(self, board: BoardSpec, min_corners: int = MIN_CORNERS) -> None:
        import cv2

        self.board = board
        self.min_corners = max(4, min_corners)
        self._cv2 = cv2
        if board.kind == "charuco":
            dp = cv2.aruco.DetectorParameters()
            # Sub-pixel marker corners help ChArUco's interpolation, which the corner refinement
            # then finishes on the chessboard saddle points themselves.
            dp.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
            cp = cv2.aruco.CharucoParameters()
            cp.tryRefineMarkers = True
            self._det = cv2.aruco.CharucoDetector(board.cv_board, cp, dp)

    def detect(self, image: np.ndarray) -> BoardView | None:
        """The board's corners, or None when too few are found."""
        cv2 = self._cv2
        grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        if grey.dtype != np.uint8:
            raise BoardError("images must be 8-bit")
        if self.board.kind == "charuco":
            cc, ci, _mc, _mi = self._det.detectBoard(grey)
            if ci is None or len(ci) < self.min_corners:
                return None
            ids = ci.reshape(-1).astype(np.int64)
            uv = cc.reshape(-1, 2).astype(np.float64)
        else:
            nx, ny = self.board.inner
            flags = cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY | cv2.CALIB_CB_NORMALIZE_IMAGE
            ok, corners = cv2.findChessboardCornersSB(grey, (nx, ny), flags=flags)
            if not ok:
                return None
            uv = corners.reshape(-1, 2).astype(np.float64)
            ids = np.arange(nx * ny, dtype=np.int64)
        obj = self.board.object_points()[ids]
        if not _spread(obj):
            return None  # all corners on one line: no pose, no homography
        return BoardView(ids, uv, obj.copy())


def _spread(obj: np.ndarray) -> bool:
    """True when the points are not (nearly) collinear."""
    c = obj[:, :2] - obj[:, :2].mean(axis=0)
    s = np.linalg.svd(c, compute_uv=False)
    return bool(s.size >= 2 and s[1] > 1e-3 * max(s[0], 1e-12))
