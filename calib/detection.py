"""Corner detection per image: ids, sub-pixel corners, homography error, and a reason when refused.

OpenCV finds the board (CharucoDetector, or findChessboardCornersSB for a plain chessboard); each
corner is then refitted as a blurred saddle (saddle.py), which halves the sub-pixel error.

The homography error (RMS of the best plane-to-image homography, on undistorted corners) measures
detection quality independently of any calibration: a planar target seen through a pinhole maps
by a homography, so a large residual means a bad corner, motion blur or a wrong distortion model.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from .saddle import refine_saddles
from .targets import Target


@dataclass
class DetectionConfig:
    min_corners: int = 8                 # fewer corners cannot give a stable board pose
    max_homography_rms_px: float = 1.0   # refuse images whose corners do not fit a plane
    # With the camera's intrinsics, markers the first pass missed are searched where the board's
    # layout puts them (OpenCV's refineDetectedMarkers): measured on rendered views, 5 % more
    # ChArUco corners at d435i noise and 35 % more on `hard`, whose steep, blurred views lose markers.
    refine_markers: bool = True
    # Each corner refitted as a blurred saddle (calib/saddle.py): about half the error of the
    # detector's cornerSubPix on rendered views; off gives OpenCV's corners as they are.
    saddle_fit: bool = True
    # A still arm's burst repeats its corners to a few hundredths of a pixel; a frame whose
    # corners sit further than this from the others' (median over its corners) was taken while
    # the arm or board moved, or belongs to another station.
    max_burst_shift_px: float = 0.5


@dataclass
class Detection:
    station_id: int
    image: str
    ids: np.ndarray = field(default_factory=lambda: np.zeros(0, int))           # (N,) corner ids
    corners_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))    # (N, 2) raw (distorted) pixels
    homography_rms_px: float = float("nan")
    accepted: bool = False
    reason: str = ""
    image_size: tuple[int, int] = (0, 0)
    frames: int = 1          # colour frames merged into these corners
    note: str = ""           # frames of the burst left out, and why

    @property
    def n(self) -> int:
        return int(self.ids.shape[0])


def _charuco_detector(target: Target, K: np.ndarray | None, dist: np.ndarray | None,
                      cfg: DetectionConfig) -> "cv2.aruco.CharucoDetector":
    params = cv2.aruco.CharucoParameters()
    if cfg.refine_markers and K is not None:
        params.cameraMatrix = np.asarray(K, float)
        params.distCoeffs = np.zeros(5) if dist is None else np.asarray(dist, float)
        params.tryRefineMarkers = True
    return cv2.aruco.CharucoDetector(target.board, params)


def _orient_chessboard(gray: np.ndarray, corners: np.ndarray, inner: tuple[int, int]) -> np.ndarray:
    """Order corners so that square (0, 0) of the board frame is the black one.

    OpenCV returns the grid starting at either end; the colour of the outer square next to the
    first corner says which (our boards are printed with a black square at the origin).
    """
    nx, ny = inner
    g = corners.reshape(ny, nx, 2)
    dx, dy = g[0, 1] - g[0, 0], g[1, 0] - g[0, 0]
    def at(p):
        x, y = np.clip(np.round(p).astype(int), 0, [gray.shape[1] - 1, gray.shape[0] - 1])
        return float(gray[y, x])
    origin_square = at(g[0, 0] - 0.5 * (dx + dy))   # square (0, 0): must be black
    next_square = at(g[0, 0] + 0.5 * (dx - dy))     # square (1, 0): white
    return corners[::-1].copy() if origin_square > next_square else corners


def homography_rms(points_board: np.ndarray, corners_px: np.ndarray, K: np.ndarray | None = None,
                   dist: np.ndarray | None = None) -> float:
    if points_board.shape[0] < 5:
        return float("nan")
    uv = corners_px
    if K is not None:
        uv = cv2.undistortPoints(corners_px.reshape(-1, 1, 2), K, dist, P=K).reshape(-1, 2)
    H, _ = cv2.findHomography(points_board[:, :2], uv, 0)
    if H is None:
        return float("inf")
    p = np.c_[points_board[:, :2], np.ones(len(uv))] @ H.T
    r = p[:, :2] / p[:, 2:3] - uv
    return float(np.sqrt(np.mean(np.sum(r ** 2, axis=1))))


def detect(target: Target, img_bgr: np.ndarray, station_id: int = -1, image: str = "",
           K: np.ndarray | None = None, dist: np.ndarray | None = None,
           config: DetectionConfig | None = None) -> Detection:
    cfg = config or DetectionConfig()
    gray = img_bgr if img_bgr.ndim == 2 else cv2.cvtColor(img_bgr, cv2.COLOR_BGR2GRAY)
    det = Detection(station_id, image, image_size=(gray.shape[1], gray.shape[0]))
    if target.board is not None:
        cc, ci, _, mi = _charuco_detector(target, K, dist, cfg).detectBoard(gray)
        if ci is None or len(ci) == 0:
            det.reason = "no board found" if mi is None or len(mi) == 0 else f"{len(mi)} markers but no ChArUco corners"
            return det
        ids, corners = ci.ravel().astype(int), cc.reshape(-1, 2).astype(float)
    else:
        ok, cc = cv2.findChessboardCornersSB(gray, target.inner, cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY)
        if not ok:
            det.reason = "no chessboard found"
            return det
        corners = _orient_chessboard(gray, cc.reshape(-1, 2).astype(float), target.inner)
        ids = np.arange(corners.shape[0])
    if cfg.saddle_fit:
        corners = refine_saddles(gray, corners, target.corners_board[ids], target.spec.square_m)
    det.ids, det.corners_px = ids, corners
    det.homography_rms_px = homography_rms(target.corners_board[ids], corners, K, dist)
    if det.n < cfg.min_corners:
        det.reason = f"only {det.n} corners (need {cfg.min_corners})"
    elif not det.homography_rms_px <= cfg.max_homography_rms_px:
        det.reason = f"homography error {det.homography_rms_px:.2f} px over {cfg.max_homography_rms_px} px"
    else:
        det.accepted = True
    return det


def merge_frames(target: Target, frames: list[Detection], K: np.ndarray | None = None, dist: np.ndarray | None = None,
                 config: DetectionConfig | None = None) -> Detection:
    """One station's detection from a burst taken with the arm still.

    At steep or distant views the markers are marginal, and each frame finds a different subset
    of the corners: the station keeps every corner any accepted frame found, at its median over
    the frames that found it (a corner misplaced in one frame does not move it). The homography
    error is measured again on the merged corners. A single accepted frame is returned as it is.
    """
    cfg = config or DetectionConfig()
    ok = [d for d in frames if d.accepted]
    if len(ok) <= 1:
        return ok[0] if ok else frames[0]
    ids, merged = _median_corners(ok)
    # Each frame against the burst: a median over its corners, so one misplaced corner is not a moved frame.
    shift = [float(np.median(np.linalg.norm(d.corners_px - merged[np.searchsorted(ids, d.ids)], axis=1))) for d in ok]
    moved = [k for k, s in enumerate(shift) if s > cfg.max_burst_shift_px]
    note = ""
    if moved:
        names = ", ".join(ok[k].image for k in moved)
        why = (f"the arm or board moved during the burst, or a frame belongs to another station "
               f"(corners {max(shift):.2f} px apart, a still burst repeats them to {cfg.max_burst_shift_px} px)")
        if 2 * len(moved) >= len(ok):   # no majority of frames that agree: which view is the station's?
            return Detection(ok[0].station_id, ok[0].image, frames=len(ok), reason=f"its frames disagree: {why}")
        ok = [d for k, d in enumerate(ok) if k not in moved]
        note = f"{names} left out: {why}"
        if len(ok) == 1:
            ok[0].note = note
            return ok[0]
        ids, merged = _median_corners(ok)
    out = Detection(ok[0].station_id, ok[0].image, ids.astype(int), merged, image_size=ok[0].image_size,
                    frames=len(ok), note=note)
    out.homography_rms_px = homography_rms(target.corners_board[ids], merged, K, dist)
    if not out.homography_rms_px <= cfg.max_homography_rms_px:
        out.reason = f"homography error {out.homography_rms_px:.2f} px over {cfg.max_homography_rms_px} px"
    else:
        out.accepted = True
    return out


def _median_corners(frames: list[Detection]) -> tuple[np.ndarray, np.ndarray]:
    """Every corner id any frame found, at its median over the frames that found it."""
    ids = np.unique(np.concatenate([d.ids for d in frames]))
    stack = np.full((len(frames), ids.size, 2), np.nan)
    for k, d in enumerate(frames):
        stack[k, np.searchsorted(ids, d.ids)] = d.corners_px
    return ids, np.nanmedian(stack, axis=0)
