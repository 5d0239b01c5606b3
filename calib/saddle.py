"""Sub-pixel chessboard corners by fitting a blurred saddle to the image around each corner.

`cv2.cornerSubPix` (what `CharucoDetector` ends with) finds the point to which the image gradients
in a window are orthogonal. Pixel sampling, blur and the edges of neighbouring squares and markers
bias that point by about 0.1 px on ChArUco views, and the bias does not average out over frames.
Here the intensities in a small window are fitted directly by the image of a blurred X-corner:

    I(p) = a + b * erf(n1 . (p - c) / (sqrt(2) s)) * erf(n2 . (p - c) / (sqrt(2) s))

two edge lines with unit normals n1 = (cos t1, sin t1), n2 = (cos t2, sin t2) through the corner c,
a Gaussian blur s, a mean grey a and a contrast b: seven unknowns a corner, solved by
Levenberg-Marquardt with analytic derivatives, every corner of an image at once.
The window is 0.12 x the imaged square around the corner: it sees the two edges through the
corner and stays clear of the markers (inset (square - marker) / 2 from the edges).
Measured against the true projections on rendered ChArUco views (3 seeds x 25 stations), the
RMS corner error falls from 0.122 px to 0.063 px on `d435i` (median 0.081 -> 0.035) and from 0.133
to 0.061 px on `hard`; what is left is mostly the renderer's 3 x 3 anti-aliasing.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.special import erf

WINDOW_FRACTION = 0.12   # of the imaged square: larger windows reach the markers
MAX_HALF_PX = 10
MIN_HALF_PX = 2
MAX_SHIFT_PX = 1.0       # a fit that moves the corner further than this has locked on something else
ITERATIONS = 8            # converged by 5 on rendered views
N_PARAMS = 7             # cx, cy, t1, t2, s, a, b


def saddle_model(p: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Model intensities (N, M) at pixels P (N, M, 2) for parameters p (N, 7), and their Jacobian (N, M, 7)."""
    d = P - p[:, None, :2]
    c1, s1, c2, s2 = np.cos(p[:, 2]), np.sin(p[:, 2]), np.cos(p[:, 3]), np.sin(p[:, 3])
    k = 1.0 / (np.sqrt(2.0) * p[:, 4])[:, None]
    u1 = (d[..., 0] * c1[:, None] + d[..., 1] * s1[:, None]) * k
    u2 = (d[..., 0] * c2[:, None] + d[..., 1] * s2[:, None]) * k
    e1, e2 = erf(u1), erf(u2)
    g1, g2 = (2.0 / np.sqrt(np.pi)) * np.exp(-u1 ** 2), (2.0 / np.sqrt(np.pi)) * np.exp(-u2 ** 2)
    b = p[:, 6:7]
    J = np.empty(d.shape[:2] + (N_PARAMS,))
    J[..., 0] = -b * k * (g1 * e2 * c1[:, None] + e1 * g2 * c2[:, None])
    J[..., 1] = -b * k * (g1 * e2 * s1[:, None] + e1 * g2 * s2[:, None])
    J[..., 2] = b * g1 * e2 * (-d[..., 0] * s1[:, None] + d[..., 1] * c1[:, None]) * k
    J[..., 3] = b * e1 * g2 * (-d[..., 0] * s2[:, None] + d[..., 1] * c2[:, None]) * k
    J[..., 4] = -b * (g1 * u1 * e2 + e1 * g2 * u2) / p[:, 4:5]
    J[..., 5] = 1.0
    J[..., 6] = e1 * e2
    return p[:, 5:6] + b * e1 * e2, J


def _edge_normals(corners_px: np.ndarray, corners_board: np.ndarray, square_m: float) -> tuple[np.ndarray, ...]:
    """Normal angles of the two edge lines at each corner and the imaged square size (px), from
    the board-to-image homography of the detected corners (distortion is small over a square)."""
    H, _ = cv2.findHomography(corners_board[:, :2], corners_px, 0)
    def to_px(xy):
        q = np.c_[xy, np.ones(len(xy))] @ H.T
        return q[:, :2] / q[:, 2:3]
    half = 0.5 * square_m
    ex = to_px(corners_board[:, :2] + [half, 0]) - to_px(corners_board[:, :2] - [half, 0])
    ey = to_px(corners_board[:, :2] + [0, half]) - to_px(corners_board[:, :2] - [0, half])
    t1 = np.arctan2(ex[:, 1], ex[:, 0]) + 0.5 * np.pi   # the edge along board x has its normal across it
    t2 = np.arctan2(ey[:, 1], ey[:, 0]) + 0.5 * np.pi
    square_px = np.minimum(np.linalg.norm(ex, axis=1), np.linalg.norm(ey, axis=1))
    return t1, t2, square_px


def refine_saddles(gray: np.ndarray, corners_px: np.ndarray, corners_board: np.ndarray,
                   square_m: float) -> np.ndarray:
    """Refined corners (N, 2); a corner whose fit fails or wanders keeps its input position."""
    n = corners_px.shape[0]
    if n < 4:
        return corners_px
    t1, t2, square_px = _edge_normals(corners_px, corners_board, square_m)
    half = np.clip(np.round(square_px * WINDOW_FRACTION), MIN_HALF_PX, MAX_HALF_PX).astype(int)
    hmax = int(half.max())
    off = np.stack(np.meshgrid(np.arange(-hmax, hmax + 1), np.arange(-hmax, hmax + 1)), -1).reshape(-1, 2)
    centre = np.round(corners_px).astype(int)
    P = centre[:, None, :] + off[None]
    h, w = gray.shape
    inside = ((centre - half[:, None] >= 0) & (centre + half[:, None] < [w, h])).all(axis=1)
    weight = (np.abs(off)[None].max(axis=2) <= half[:, None]).astype(float)   # each corner's own square window
    I = gray[np.clip(P[..., 1], 0, h - 1), np.clip(P[..., 0], 0, w - 1)].astype(float)
    Pf = P.astype(float)
    inwin = weight > 0
    lo, hi = np.where(inwin, I, np.inf).min(axis=1), np.where(inwin, I, -np.inf).max(axis=1)
    p = np.c_[corners_px, t1, t2, np.ones(n), 0.5 * (lo + hi), 0.5 * (hi - lo)]
    # which diagonal pair of quadrants is dark decides the sign of the contrast
    m0, _ = saddle_model(p, Pf)
    p[:, 6] *= np.where((weight * (m0 - p[:, 5:6]) * (I - p[:, 5:6])).sum(axis=1) >= 0, 1.0, -1.0)

    def residual(q):
        m, J = saddle_model(q, Pf)
        return (m - I) * weight, J * weight[..., None]

    r, J = residual(p)
    cost = (r ** 2).sum(axis=1)
    lam = np.full(n, 1e-3)
    for _ in range(ITERATIONS):
        Jt = J.transpose(0, 2, 1)
        A = Jt @ J
        g = (Jt @ r[..., None])[..., 0]
        A_damped = A + lam[:, None, None] * np.eye(N_PARAMS) * np.maximum(np.einsum("nii->ni", A), 1e-12)[:, :, None]
        step = -np.linalg.solve(A_damped, g[..., None])[..., 0]
        q = p + step
        q[:, 4] = np.maximum(np.abs(q[:, 4]), 0.05)   # the blur stays positive
        rq, Jq = residual(q)
        cq = (rq ** 2).sum(axis=1)
        better = cq < cost
        p[better], r[better], J[better], cost[better] = q[better], rq[better], Jq[better], cq[better]
        lam = np.where(better, lam * 0.3, lam * 10.0)
    shift = np.linalg.norm(p[:, :2] - corners_px, axis=1)
    good = (inside & np.isfinite(shift) & (shift < MAX_SHIFT_PX) & (p[:, 4] < half)
            & (np.abs(p[:, 6]) > 0.1 * np.abs(hi - lo).clip(1e-6)))
    return np.where(good[:, None], p[:, :2], corners_px)
