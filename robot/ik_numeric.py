"""A small numeric inverse kinematics: bounded least squares over `fk`, multi-start.

Used by the phantom world to place calibration stations and scan views, and as a warm start
for the casadi IK. The residual is [position error (m); rotation error (rad) * length_m], so one
radian of orientation weighs like `length_m` metres of position; the analytic geometric
Jacobian of `kinematics.jacobian` gives the derivative (the rotation residual uses the
small-angle approximation of the log map, which is exact at the solution).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from .kinematics import ArmModel, fk, jacobian


@dataclass
class IKSolution:
    q: np.ndarray             # (6,) joint angles, rad
    success: bool             # within tolerances and joint limits
    position_error_m: float
    rotation_error_rad: float


def _residual_and_jac(model: ArmModel, T_target: np.ndarray, T_flange_tool: np.ndarray | None, w: float):
    R_t, p_t = T_target[:3, :3], T_target[:3, 3]

    def res(q):
        T = fk(model, q, T_flange_tool)
        rot_err = Rotation.from_matrix(R_t @ T[:3, :3].T).as_rotvec()  # target relative to current, base frame
        return np.concatenate([T[:3, 3] - p_t, -w * rot_err])

    def jac(q):
        J = jacobian(model, q, T_flange_tool).copy()
        J[3:] *= w
        return J

    return res, jac


def solve_ik(model: ArmModel, T_base_target: np.ndarray, q_seeds: np.ndarray,
             T_flange_tool: np.ndarray | None = None, margin_rad: float = np.radians(2.0),
             tol_position_m: float = 1e-6, tol_rotation_rad: float = 1e-5, length_m: float = 0.2,
             prefer: np.ndarray | None = None) -> IKSolution:
    """Best solution over the seeds (N,6); among successful ones the closest to `prefer`.

    Joint bounds are the model's limits shrunk by `margin_rad`, so solutions stay off the stops.
    """
    T_base_target = np.asarray(T_base_target, dtype=float)
    lo, hi = model.lower_rad + margin_rad, model.upper_rad - margin_rad
    res, jac = _residual_and_jac(model, T_base_target, T_flange_tool, length_m)
    best: IKSolution | None = None
    best_key = np.inf
    for q0 in np.atleast_2d(q_seeds):
        q0 = np.clip(q0, lo + 1e-9, hi - 1e-9)
        sol = least_squares(res, q0, jac=jac, bounds=(lo, hi), method="trf", xtol=1e-12, ftol=1e-12,
                            gtol=1e-12, max_nfev=200)
        r = res(sol.x)
        pe, re = float(np.linalg.norm(r[:3])), float(np.linalg.norm(r[3:]) / length_m)
        ok = pe <= tol_position_m and re <= tol_rotation_rad
        ref = q0 if prefer is None else prefer
        key = (0.0 if ok else 1e6 + pe + re) + float(np.linalg.norm(sol.x - ref))
        if key < best_key:
            best_key, best = key, IKSolution(sol.x, ok, pe, re)
        if ok and prefer is None:
            break
    assert best is not None
    return best
