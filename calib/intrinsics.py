"""Camera intrinsics: taken from the camera's own file, or calibrated from the board images.

Calibration uses `matchImagePoints`-style correspondences (ids -> board corners) and
`cv2.calibrateCamera`, and reports the RMS and each image's own reprojection error.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from ..datasets.session import StreamIntrinsics
from ..robot.errors import DegenerateError
from .detection import Detection
from .targets import Target


@dataclass
class IntrinsicsResult:
    intrinsics: StreamIntrinsics
    source: str                                   # "camera" or "calibrated"
    rms_px: float = float("nan")
    per_image_rms_px: dict[int, float] = field(default_factory=dict)  # station id -> RMS


def object_image_points(target: Target, det: Detection) -> tuple[np.ndarray, np.ndarray]:
    """(N,1,3) board points and (N,1,2) pixels, as `CharucoBoard.matchImagePoints` returns them."""
    if target.board is not None:
        obj, img = target.board.matchImagePoints(det.corners_px.reshape(-1, 1, 2).astype(np.float32),
                                                 det.ids.reshape(-1, 1).astype(np.int32))
        return np.asarray(obj, np.float32).reshape(-1, 1, 3), np.asarray(img, np.float32).reshape(-1, 1, 2)
    return (target.corners_board[det.ids].astype(np.float32).reshape(-1, 1, 3),
            det.corners_px.astype(np.float32).reshape(-1, 1, 2))


def from_camera(intr: StreamIntrinsics) -> IntrinsicsResult:
    return IntrinsicsResult(intr, "camera")


def calibrate(target: Target, detections: list[Detection], image_size: tuple[int, int],
              n_coeffs: int = 5) -> IntrinsicsResult:
    dets = [d for d in detections if d.accepted]
    if len(dets) < 4:
        raise DegenerateError(f"intrinsics calibration needs >= 4 usable board images, {len(dets)} remain")
    obj, img = zip(*(object_image_points(target, d) for d in dets))
    flags = 0 if n_coeffs >= 5 else cv2.CALIB_FIX_K3
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(list(obj), list(img), image_size, None, None, flags=flags)
    per = {}
    for d, o, i, r, t in zip(dets, obj, img, rvecs, tvecs):
        p, _ = cv2.projectPoints(o, r, t, K, dist)
        per[d.station_id] = float(np.sqrt(np.mean(np.sum((p - i).reshape(-1, 2) ** 2, axis=1))))
    w, h = image_size
    intr = StreamIntrinsics(w, h, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]),
                            "brown_conrady", np.asarray(dist, float).ravel()[:5])
    return IntrinsicsResult(intr, "calibrated", float(rms), per)
