"""Factors of the calibration graph: board-corner reprojection and depth-on-board-plane.

Each is a `gtsam.CustomFactor` holding one image: the residual is a stacked numpy vector and the
Jacobians are analytic (tests compare them with numerical ones). Poses perturb on the right,
`X * Expmap([w, v])`, as GTSAM's Pose3 does, so for a point p = X q:
  d(X q)/d xi = R_X [-[q]x, I]   and   d(X^-1 p)/d xi = [[X^-1 p]x, -I].

Chains (p_board a board corner, F = T_base_flange):
  eye-in-hand  p_cam = X^-1 F^-1 W p_board   (X = T_flange_cam, W = T_base_board)
  eye-to-hand  p_cam = X^-1 F W p_board      (X = T_base_cam,   W = T_flange_board)
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from ..robot.transforms import skew


def inv_T(T: np.ndarray) -> np.ndarray:
    """Inverse of one rigid 4x4 (a local copy: the general batched one costs more than the factor)."""
    out = np.eye(4)
    Rt = T[:3, :3].T
    out[:3, :3] = Rt
    out[:3, 3] = -Rt @ T[:3, 3]
    return out


def _cross(r: np.ndarray, q: np.ndarray) -> np.ndarray:
    """r x q for one vector r (3,) and many q (N,3); np.cross is slow on small inputs."""
    out = np.empty_like(q)
    out[:, 0] = r[1] * q[:, 2] - r[2] * q[:, 1]
    out[:, 1] = r[2] * q[:, 0] - r[0] * q[:, 2]
    out[:, 2] = r[0] * q[:, 1] - r[1] * q[:, 0]
    return out


def _rot_block(R: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(N,3,6) d(T q)/d xi for T with rotation R at q (right perturbation of T)."""
    J = np.empty((q.shape[0], 3, 6))
    J[:, :, :3] = -R @ skew(q)
    J[:, :, 3:] = R
    return J


def _inv_block(p: np.ndarray) -> np.ndarray:
    """(N,3,6) d(X^-1 y)/d xi_X at p = X^-1 y."""
    J = np.empty((p.shape[0], 3, 6))
    J[:, :, :3] = skew(p)
    J[:, :, 3:] = -np.eye(3)
    return J


@dataclass
class ChainJacobians:
    """Points in the camera frame and their derivatives (N,3,6 / N,3) for each unknown."""
    p_cam: np.ndarray
    d_hand_eye: np.ndarray
    d_target: np.ndarray
    d_flange: np.ndarray
    d_scale: np.ndarray


def camera_points(mount: str, X: np.ndarray, W: np.ndarray, F: np.ndarray, points_board: np.ndarray,
                  board_scale: float = 1.0) -> ChainJacobians:
    q = board_scale * points_board
    if mount == "eye-in-hand":
        A = inv_T(X) @ inv_T(F) @ W           # T_cam_board
        q_flange = (inv_T(F) @ W)[:3, :3] @ q.T
        q_flange = q_flange.T + (inv_T(F) @ W)[:3, 3]
        p = q @ A[:3, :3].T + A[:3, 3]
        d_flange = X[:3, :3].T @ _inv_block(q_flange)
    else:
        A = inv_T(X) @ F @ W
        q_flange = q @ W[:3, :3].T + W[:3, 3]
        p = q @ A[:3, :3].T + A[:3, 3]
        d_flange = _rot_block((inv_T(X) @ F)[:3, :3], q_flange)
    return ChainJacobians(p, _inv_block(p), _rot_block(A[:3, :3], q), d_flange, points_board @ A[:3, :3].T)


def project_pinhole(p_cam: np.ndarray, k: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixels (N,2), d uv/d p (N,2,3), d uv/d [fx, fy, cx, cy] (N,2,4)."""
    fx, fy = k[0], k[1]
    x, y, z = p_cam[:, 0], p_cam[:, 1], p_cam[:, 2]
    iz = 1.0 / z
    uv = np.stack([fx * x * iz + k[2], fy * y * iz + k[3]], axis=1)
    Jp = np.zeros((p_cam.shape[0], 2, 3))
    Jp[:, 0, 0] = fx * iz
    Jp[:, 0, 2] = -fx * x * iz * iz
    Jp[:, 1, 1] = fy * iz
    Jp[:, 1, 2] = -fy * y * iz * iz
    Jk = np.zeros((p_cam.shape[0], 2, 4))
    Jk[:, 0, 0] = x * iz
    Jk[:, 1, 1] = y * iz
    Jk[:, 0, 2] = 1.0
    Jk[:, 1, 3] = 1.0
    return uv, Jp, Jk


@dataclass
class FactorKeys:
    """Which keys a factor reads; None means the quantity is fixed at the given constant."""
    hand_eye: int
    target: int
    flange: int | None = None
    intrinsics: int | None = None
    board_scale: int | None = None


def _pose(values: gtsam.Values, key: int) -> np.ndarray:
    return values.atPose3(key).matrix()


class _Reader:
    """Reads the factor's unknowns (or their fixed constants) from Values in key order."""

    def __init__(self, keys: FactorKeys, T_base_flange: np.ndarray, k_pinhole: np.ndarray):
        self.keys = keys
        self.F0 = T_base_flange
        self.k0 = np.asarray(k_pinhole, float)
        self.order = [keys.hand_eye, keys.target] + [k for k in (keys.flange, keys.intrinsics, keys.board_scale) if k is not None]

    def read(self, v: gtsam.Values):
        k = self.keys
        F = self.F0 if k.flange is None else _pose(v, k.flange)
        kp = self.k0 if k.intrinsics is None else v.atVector(k.intrinsics)
        s = 1.0 if k.board_scale is None else float(v.atDouble(k.board_scale))
        return _pose(v, k.hand_eye), _pose(v, k.target), F, kp, s

    def fill(self, H, n_rows: int, d_he, d_t, d_f, d_k, d_s) -> None:
        k = self.keys
        H[0] = d_he.reshape(n_rows, 6)
        H[1] = d_t.reshape(n_rows, 6)
        i = 2
        for key, d, w in ((k.flange, d_f, 6), (k.intrinsics, d_k, 4), (k.board_scale, d_s, 1)):
            if key is not None:
                H[i] = d.reshape(n_rows, w)
                i += 1


def reprojection_residual(mount: str, X, W, F, k_pinhole, board_scale, points_board, pixels):
    """Residual (2N,) = projection - pixels, and Jacobians for X, W, F, k, scale (each 2N x dim)."""
    c = camera_points(mount, X, W, F, points_board, board_scale)
    uv, Jp, Jk = project_pinhole(c.p_cam, k_pinhole)
    r = (uv - pixels).ravel()
    return (r, Jp @ c.d_hand_eye, Jp @ c.d_target, Jp @ c.d_flange, Jk, (Jp @ c.d_scale[:, :, None])[:, :, 0])


def reprojection_factor(mount: str, keys: FactorKeys, T_base_flange: np.ndarray, k_pinhole: np.ndarray,
                        points_board: np.ndarray, pixels: np.ndarray, sigma_px: float,
                        huber_k: float | None = 3.0) -> gtsam.CustomFactor:
    """One image's corners. `pixels` are undistorted (pinhole) pixel coordinates."""
    rd = _Reader(keys, T_base_flange, k_pinhole)
    P, uv = np.asarray(points_board, float), np.asarray(pixels, float)
    m = 2 * P.shape[0]

    def error(this, v, H):
        X, W, F, kp, s = rd.read(v)
        r, dX, dW, dF, dK, dS = reprojection_residual(mount, X, W, F, kp, s, P, uv)
        if H is not None:
            rd.fill(H, m, dX, dW, dF, dK, dS)
        return r

    return gtsam.CustomFactor(robust_noise(m, sigma_px, huber_k), rd.order, error)


def robust_noise(dim: int, sigma: float, huber_k: float | None) -> gtsam.noiseModel.Base:
    base = gtsam.noiseModel.Isotropic.Sigma(dim, sigma)
    if huber_k is None:
        return base
    # Scalar: each residual row is weighted on its own; Block would weigh the whole image by its norm
    huber = gtsam.noiseModel.mEstimator.Huber.Create(huber_k, gtsam.noiseModel.mEstimator.Base.ReweightScheme.Scalar)
    return gtsam.noiseModel.Robust.Create(huber, base)


# ---- depth: pixels on the board plane ------------------------------------------------------

def depth_residual(mount: str, X, W, F, depth_sp, rays_cam, depth_m, weights, origin_cam=None):
    """Board-frame z of back-projected depth pixels, weighted: (N,), and Jacobians (N x dim).

    p_cam = (scale * d + offset) * ray; the residual is the signed distance to the board plane
    z = 0, divided by each pixel's depth sigma (weights = 1 / sigma).
    """
    s, o = float(depth_sp[0]), float(depth_sp[1])
    z = s * depth_m + o
    p_cam = rays_cam * z[:, None]
    if origin_cam is not None:
        p_cam = p_cam + origin_cam
    # only the board-z row of each 3x6 block is needed; with r the z-row of the outer rotation,
    # r^T [q]x = (r x q)^T turns the (N,3,3) products into cross products
    if mount == "eye-in-hand":
        B = inv_T(W) @ F @ X                    # T_board_cam
        q = p_cam @ X[:3, :3].T + X[:3, 3]      # in the flange frame
        R_outer = (inv_T(W) @ F)[:3, :3]
    else:
        B = inv_T(W) @ inv_T(F) @ X
        R_outer = None
    p_b = p_cam @ B[:3, :3].T + B[:3, 3]
    n = p_b.shape[0]
    dW = np.zeros((n, 6))                       # d(W^-1 y)/dxi_W z-row: [[p_b]x z-row, -e_z]
    dW[:, 0], dW[:, 1], dW[:, 5] = -p_b[:, 1], p_b[:, 0], -1.0
    dX = _z_row_rot_block(B[2, :3], p_cam)
    if mount == "eye-in-hand":
        dF = _z_row_rot_block(R_outer[2], q)
    else:
        w = p_cam @ X[:3, :3].T + X[:3, 3]      # in the base frame
        w = w @ inv_T(F)[:3, :3].T + inv_T(F)[:3, 3]
        rW = W[:3, :3].T[2]                     # z-row of W^-1's rotation
        dF = np.zeros((n, 6))
        dF[:, :3] = _cross(rW, w)               # rW^T [w]x = (rW x w)^T
        dF[:, 3:] = -rW
    ray_b = rays_cam @ B[2, :3]                 # board-z row of B applied to each ray
    dD = np.stack([ray_b * depth_m, ray_b], axis=1)
    wv = weights[:, None]
    return p_b[:, 2] * weights, dX * wv, dW * wv, dF * wv, dD * wv


def _z_row_rot_block(r: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(N,6) z-row of R [-[q]x, I] given r = z-row of R: [-(r x q), r]."""
    out = np.empty((q.shape[0], 6))
    out[:, :3] = -_cross(r, q)
    out[:, 3:] = r
    return out


def depth_factor(mount: str, keys: FactorKeys, depth_key: int, T_base_flange: np.ndarray,
                 rays_cam: np.ndarray, depth_m: np.ndarray, sigma_m: np.ndarray,
                 huber_k: float | None = 3.0, origin_cam: np.ndarray | None = None) -> gtsam.CustomFactor:
    """Depth pixels of one image that fall on the board; sigma_m per pixel (already whitened inside)."""
    F0 = T_base_flange
    o_cam = None if origin_cam is None else np.asarray(origin_cam, float)
    rays, d, wts = np.asarray(rays_cam, float), np.asarray(depth_m, float), 1.0 / np.asarray(sigma_m, float)
    order = [keys.hand_eye, keys.target] + ([keys.flange] if keys.flange is not None else []) + [depth_key]

    def error(this, v, H):
        X, W = _pose(v, keys.hand_eye), _pose(v, keys.target)
        F = F0 if keys.flange is None else _pose(v, keys.flange)
        r, dX, dW, dF, dD = depth_residual(mount, X, W, F, v.atVector(depth_key), rays, d, wts, o_cam)
        if H is not None:
            H[0], H[1] = dX, dW
            if keys.flange is not None:
                H[2], H[3] = dF, dD
            else:
                H[2] = dD
        return r

    return gtsam.CustomFactor(robust_noise(d.shape[0], 1.0, huber_k), order, error)
