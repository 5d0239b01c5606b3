"""First-order propagation of pose uncertainty to points, and what a 95 % ellipsoid means.

A pose estimate is `T = T_hat * Exp(xi)` with `xi = [omega, v] ~ N(0, Sigma)` (GTSAM's tangent
convention). A point fixed in the pose's child frame maps as `p_a = R (Exp(omega) p_b) + t + R v`,
so to first order `d p_a = R [-skew(p_b), I] xi`.
"""

from __future__ import annotations

import numpy as np
from scipy.special import gammaincinv

from ..robot.safety import radius95_m
from ..robot.transforms import apply_T, skew

# chi2.ppf(0.95, 3) = 2 * gammaincinv(3 / 2, 0.95); scipy.stats itself costs ~2 s of CLI start-up
CHI2_3_95 = float(2.0 * gammaincinv(1.5, 0.95))


def point_jacobian(T_a_b: np.ndarray, p_b: np.ndarray) -> np.ndarray:
    """d p_a / d xi (3x6) for a point p_b in frame b under `T_a_b * Exp(xi)`."""
    R = np.asarray(T_a_b, dtype=float)[:3, :3]
    return R @ np.hstack([-skew(np.asarray(p_b, dtype=float)), np.eye(3)])


def propagate_point(T_a_b: np.ndarray, cov_T_a_b: np.ndarray, p_b: np.ndarray,
                    cov_p_b: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Mean and 3x3 covariance of `T_a_b @ p_b`, adding the point's own covariance (in frame b)."""
    p_b = np.asarray(p_b, dtype=float)
    J = point_jacobian(T_a_b, p_b)
    cov = J @ np.asarray(cov_T_a_b, dtype=float) @ J.T
    if cov_p_b is not None:
        R = np.asarray(T_a_b, dtype=float)[:3, :3]
        cov = cov + R @ np.asarray(cov_p_b, dtype=float) @ R.T
    return apply_T(T_a_b, p_b[None])[0], 0.5 * (cov + cov.T)


# The plan gate and our reports must agree on what "95 % radius" means: one definition.
radius95 = radius95_m


def inside95(x: np.ndarray, mean: np.ndarray, cov_m2: np.ndarray) -> bool:
    """Whether x lies inside the 95 % ellipsoid of N(mean, cov)."""
    d = np.asarray(x, dtype=float) - np.asarray(mean, dtype=float)
    return bool(d @ np.linalg.solve(np.asarray(cov_m2, dtype=float), d) <= CHI2_3_95)


def sigma_mm(cov_m2: np.ndarray) -> np.ndarray:
    """Per-axis standard deviations in millimetres."""
    return np.sqrt(np.clip(np.diag(np.asarray(cov_m2, dtype=float)), 0.0, None)) * 1000.0


def depth_calibration_covariance(T_base_ct: np.ndarray, T_base_cams: list[np.ndarray], target_base: np.ndarray,
                                 cov_scale_offset: np.ndarray) -> np.ndarray:
    """6x6 tangent covariance that the depth calibration's own uncertainty adds to `T_base_ct`.

    Every view shares the depth correction `z_true = s z + o`, so an error (ds, do) moves the whole
    scanned surface by about `mean_v (ds z_v + do) u_v` (u_v the view's optical axis, z_v its range
    to the body): a common translation the surface factors cannot see, because they trust the
    corrected depths. `cov_scale_offset` is the 2x2 covariance of (s, o); the two are strongly
    anti-correlated (fitted over a range of distances), which shrinks the error at working range.
    """
    A = np.zeros((3, 2))
    for T in T_base_cams:
        u = T[:3, 2]
        z = float(np.dot(np.asarray(target_base, float) - T[:3, 3], u))
        A += np.column_stack([z * u, u])
    A /= max(len(T_base_cams), 1)
    cov_t_base = A @ np.asarray(cov_scale_offset, float) @ A.T
    R = np.asarray(T_base_ct, float)[:3, :3]
    out = np.zeros((6, 6))
    out[3:, 3:] = R.T @ cov_t_base @ R   # GTSAM's translation tangent is in the body (CT) frame
    return out
