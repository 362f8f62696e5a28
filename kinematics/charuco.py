"""ChArUco boards (OpenCV's aruco module): the board to print, its corners in the image, and its pose.

A ChArUco board is a chessboard whose white squares carry ArUco markers: every inner chessboard corner is
identified by the markers beside it, so a board seen only in part (a wrist in front of it, an edge out
of view) still gives labelled corners, and the chessboard corners refine to a fraction of a pixel.

Board frame (OpenCV >= 4.6): origin at the outer corner of the first square, x along the first row of
squares, y from row to row, z = x cross y pointing *into* the board; the printed face looks along -z.
`CharucoSpec.image` draws it with the same convention (pixel column = x, row = y).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from .camera import Intrinsics
from .transforms import make_transform

DEFAULT_DICTIONARY = "DICT_4X4_50"


@dataclass(frozen=True)
class CharucoSpec:
    """squares_x x squares_y squares of `square` m, ArUco markers of `marker` m from `dictionary`."""

    squares_x: int = 7
    squares_y: int = 5
    square: float = 0.04
    marker: float = 0.03
    dictionary: str = DEFAULT_DICTIONARY

    def __post_init__(self):
        import cv2

        if self.squares_x < 3 or self.squares_y < 3:
            raise ValueError(f"a ChArUco board needs at least 3 x 3 squares, got {self.squares_x} x {self.squares_y}")
        if not 0 < self.marker < self.square:
            raise ValueError(f"the marker ({self.marker} m) must be smaller than the square ({self.square} m)")
        if not self.dictionary.startswith("DICT_") or not hasattr(cv2.aruco, self.dictionary):
            raise ValueError(f"unknown ArUco dictionary {self.dictionary!r} (e.g. {DEFAULT_DICTIONARY})")
        n_markers = (self.squares_x * self.squares_y) // 2
        size = int(self.dictionary.rsplit("_", 1)[-1]) if self.dictionary.rsplit("_", 1)[-1].isdigit() else None
        if size is not None and n_markers > size:
            raise ValueError(f"{self.squares_x} x {self.squares_y} squares need {n_markers} markers; "
                             f"{self.dictionary} has {size}")

    @property
    def size(self) -> tuple[float, float]:
        """Outer size (m) of the chessboard: x, y."""
        return self.squares_x * self.square, self.squares_y * self.square

    @cached_property
    def board(self):
        import cv2

        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square, self.marker, d)

    @cached_property
    def corners(self) -> np.ndarray:
        """(N, 3) inner chessboard corners in the board frame (m); row i is ChArUco corner id i."""
        return np.asarray(self.board.getChessboardCorners(), float).reshape(-1, 3)

    def image(self, px_per_square: int = 64) -> np.ndarray:
        """The board as a uint8 grey image, no margin: `px_per_square` pixels per square, column = x, row = y.
        For printing, pass enough pixels for the printer (300 dpi: 472 px for 40 mm squares)."""
        w, h = self.squares_x * px_per_square, self.squares_y * px_per_square
        return self.board.generateImage((w, h), marginSize=0, borderBits=1)

    @cached_property
    def _detector(self):
        import cv2

        params = cv2.aruco.CharucoParameters()
        params.minMarkers = 2  # a corner counts only between two seen markers: none beside an edge of the arm
        det = cv2.aruco.DetectorParameters()
        det.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        return cv2.aruco.CharucoDetector(self.board, params, det)

    def detect(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Corner ids (N,) and their pixels (N, 2) in an RGB or grey image; empty arrays when none is seen."""
        import cv2

        img = np.asarray(image)
        gray = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
        corners, ids, _, _ = self._detector.detectBoard(np.ascontiguousarray(gray))
        if ids is None or len(ids) == 0:
            return np.zeros(0, int), np.zeros((0, 2))
        return np.asarray(ids, int).ravel(), np.asarray(corners, float).reshape(-1, 2)


@dataclass
class BoardView:
    """A board seen in one image: its pose, the corners it was solved from, and how well it fits them."""

    T_cam_board: np.ndarray
    ids: np.ndarray
    pixels: np.ndarray  # (N, 2) detected
    object_points: np.ndarray  # (N, 3) the same corners in the board frame
    reprojection_px: float  # rms distance between detected and reprojected corners


def solve_pnp(object_points: np.ndarray, pixels: np.ndarray, camera: Intrinsics) -> tuple[np.ndarray, float]:
    """T_cam_obj from 3D points (N >= 4, any frame `obj`) and their pixels, by cv2.solvePnP on the ideal
    (undistorted) image plane, refined by Levenberg-Marquardt; returns it with the rms reprojection (px).
    Undistorting with our own model first covers librealsense's inverse model too."""
    import cv2

    obj = np.ascontiguousarray(object_points, dtype=float).reshape(-1, 3)
    uv = np.asarray(pixels, float).reshape(-1, 2)
    if len(obj) < 4 or len(obj) != len(uv):
        raise ValueError(f"solvePnP needs at least 4 points with one pixel each, got {len(obj)} and {len(uv)}")
    ideal = np.ascontiguousarray(camera.rays(uv)[:, :2])
    sv = np.linalg.svd(obj - obj.mean(axis=0), compute_uv=False)
    planar = sv[2] < 1e-3 * sv[0]  # touched points lie on a board to within the arm's accuracy: planar enough
    flag = cv2.SOLVEPNP_IPPE if planar else (cv2.SOLVEPNP_EPNP if len(obj) >= 6 else cv2.SOLVEPNP_SQPNP)
    ok, rvec, tvec = cv2.solvePnP(obj, ideal, np.eye(3), None, flags=flag)
    if not ok:
        raise ValueError("solvePnP found no pose")
    rvec, tvec = cv2.solvePnPRefineLM(obj, ideal, np.eye(3), None, rvec, tvec)
    T = make_transform(cv2.Rodrigues(rvec)[0], tvec.ravel())
    return T, reprojection_rms(T, obj, uv, camera)


def reprojection_rms(T_cam_obj: np.ndarray, object_points: np.ndarray, pixels: np.ndarray, camera: Intrinsics) -> float:
    """rms pixel distance between `pixels` and `object_points` projected through T_cam_obj."""
    pc = np.asarray(object_points, float) @ T_cam_obj[:3, :3].T + T_cam_obj[:3, 3]
    return float(np.sqrt(np.mean(np.sum((camera.project(pc) - pixels) ** 2, axis=1))))


def fit_rigid(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """T (4x4) minimising sum |T a_i - b_i|^2 over rigid transforms (Kabsch: SVD of the cross-covariance);
    a, b: (N >= 3, 3) corresponding points, not all on one line."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    ma, mb = a.mean(axis=0), b.mean(axis=0)
    U, _, Vt = np.linalg.svd((a - ma).T @ (b - mb))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return make_transform(R, mb - R @ ma)


def board_view(spec: CharucoSpec, image: np.ndarray, camera: Intrinsics, min_corners: int = 6) -> BoardView | None:
    """The board's pose in an image (T_cam_board), or None when fewer than `min_corners` corners are seen or
    they lie on one line (no pose from a single row of corners)."""
    ids, px = spec.detect(image)
    if len(ids) < max(min_corners, 4):
        return None
    obj = spec.corners[ids]
    if np.linalg.matrix_rank(obj[:, :2] - obj[:, :2].mean(axis=0), tol=1e-6) < 2:
        return None
    T, rms = solve_pnp(obj, px, camera)
    return BoardView(T, ids, px, obj, rms)
