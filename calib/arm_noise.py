"""How uncertain a reported flange pose is: joint-encoder noise through the arm's Jacobian.

Shared by calibration (the stations' flange priors) and registration (the scan views' priors), so
both model the same arm the same way.
"""

from __future__ import annotations

import numpy as np

from ..robot.kinematics import ArmModel, jacobian

ENCODER_SIGMA_RAD = np.deg2rad(0.005)   # a-priori joint noise; the calibration graph rescales it from data
FLANGE_SIGMA_RAD = np.deg2rad(0.005)    # RM65 repeatability +-0.05 mm as a 2-sigma bound, and its rotation
FLANGE_SIGMA_M = 0.025e-3


def flange_prior_cov(model: ArmModel, joints_rad: np.ndarray, T_base_flange: np.ndarray,
                     encoder_sigma_rad: float = ENCODER_SIGMA_RAD, flange_sigma_rad: float = FLANGE_SIGMA_RAD,
                     flange_sigma_m: float = FLANGE_SIGMA_M) -> np.ndarray:
    """Covariance of the reported flange pose: J_body diag(sigma_q^2) J_body^T + a repeatability floor.

    `kinematics.jacobian` rows are [v; w] in the base frame; GTSAM's tangent is [rot, trans] in the
    flange (body) frame, hence the reorder and the rotation by R^T.
    """
    J = jacobian(model, joints_rad)
    Rt = np.asarray(T_base_flange, float)[:3, :3].T
    Jb = np.vstack([Rt @ J[3:], Rt @ J[:3]])
    floor = np.diag([flange_sigma_rad ** 2 * 0.04] * 3 + [flange_sigma_m ** 2] * 3)
    return Jb @ Jb.T * encoder_sigma_rad ** 2 + floor
