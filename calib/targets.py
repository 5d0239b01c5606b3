"""Calibration targets: a ChArUco board or a plain chessboard, built from the session's `calib/board.json`.

Board frame: origin at the board's outer top-left corner, x along the first square count, y along
the second (down in the printed image), z out of the print (OpenCV's convention), metres.
Corner ids are row-major over the inner corners, the same for both kinds of target.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..datasets.session import BoardSpec


@dataclass
class Target:
    spec: BoardSpec
    board: "cv2.aruco.CharucoBoard | None"   # None for a chessboard
    corners_board: np.ndarray                 # (N, 3) every inner corner, indexed by id

    @property
    def inner(self) -> tuple[int, int]:
        return self.spec.squares[0] - 1, self.spec.squares[1] - 1

    @property
    def size_m(self) -> tuple[float, float]:
        return self.spec.squares[0] * self.spec.square_m, self.spec.squares[1] * self.spec.square_m

    def image(self, px_per_m: float, margin_px: int = 0) -> np.ndarray:
        """The printable target (grey uint8); board x = (u - margin + 0.5) / px_per_m."""
        sx, sy = self.spec.squares
        w = int(round(sx * self.spec.square_m * px_per_m)) + 2 * margin_px
        h = int(round(sy * self.spec.square_m * px_per_m)) + 2 * margin_px
        if self.board is not None:
            return self.board.generateImage((w, h), marginSize=margin_px, borderBits=1)
        img = np.full((h, w), 255, np.uint8)
        sq = self.spec.square_m * px_per_m
        for j in range(sy):
            for i in range(sx):
                if (i + j) % 2 == 0:
                    x0, y0 = margin_px + int(round(i * sq)), margin_px + int(round(j * sq))
                    x1, y1 = margin_px + int(round((i + 1) * sq)), margin_px + int(round((j + 1) * sq))
                    img[y0:y1, x0:x1] = 0
        return img


def make_target(spec: BoardSpec) -> Target:
    nx, ny = spec.squares[0] - 1, spec.squares[1] - 1
    if spec.type == "charuco":
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, spec.dictionary))
        board = cv2.aruco.CharucoBoard(tuple(spec.squares), spec.square_m, spec.marker_m, dictionary)
        corners = np.asarray(board.getChessboardCorners(), dtype=float).reshape(-1, 3)
        return Target(spec, board, corners)
    if (spec.squares[0] + spec.squares[1]) % 2 == 0:
        from ..robot.errors import DegenerateError
        raise DegenerateError(f"a chessboard of {spec.squares[0]} x {spec.squares[1]} squares looks the same turned by "
                              "180 deg, so its corners cannot be numbered consistently: use one even and one odd count")
    ix, iy = np.meshgrid(np.arange(nx), np.arange(ny))
    corners = np.stack([(ix.ravel() + 1) * spec.square_m, (iy.ravel() + 1) * spec.square_m,
                        np.zeros(nx * ny)], axis=1)
    return Target(spec, None, corners)
