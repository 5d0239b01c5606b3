"""A small numeric inverse kinematics: damped least squares over `fk`, bounded, multi-start.

Used by the phantom world to place calibration stations and scan views, and as a warm start
for the casadi IK. The residual is [position error (m); rotation error (rad) * length_m], so one
radian of orientation weighs like `length_m` metres of position. Each iteration solves the
Levenberg-Marquardt step with the analytic geometric Jacobian of `kinematics.jacobian` and
projects onto the joint limits (shrunk by `margin_rad`); a few ms per start. A quick reach test
on the wrist centre (the RM65 has a spherical wrist) rejects targets no start could reach.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from .kinematics import ArmModel, fk, jacobian


@dataclass
class IKSolution:
    q: np.ndarray             # (6,) joint angles, rad
    success: bool             # within tolerances and joint limits
    position_error_m: float
    rotation_error_rad: float


def wrist_reachable(model: ArmModel, T_base_flange: np.ndarray, slack_m: float = 1e-3) -> bool:
    """Necessary condition: the wrist centre lies within the shoulder's upper-arm + forearm sphere."""
    d1 = model.dh[0].d_m
    upper = model.dh[2].a_prev_m
    fore = model.dh[3].d_m
    d6 = model.dh[5].d_m
    wrist = T_base_flange[:3, 3] - d6 * T_base_flange[:3, 2]
    return bool(np.linalg.norm(wrist - [0.0, 0.0, d1]) <= upper + fore + slack_m)


def _error(model: ArmModel, q: np.ndarray, T_target: np.ndarray, T_flange_tool, w: float) -> np.ndarray:
    T = fk(model, q, T_flange_tool)
    rot = Rotation.from_matrix(T_target[:3, :3] @ T[:3, :3].T).as_rotvec()  # base-frame angular error
    return np.concatenate([T_target[:3, 3] - T[:3, 3], w * rot])


def solve_ik(model: ArmModel, T_base_target: np.ndarray, q_seeds: np.ndarray,
             T_flange_tool: np.ndarray | None = None, margin_rad: float = np.radians(2.0),
             tol_position_m: float = 1e-6, tol_rotation_rad: float = 1e-5, length_m: float = 0.2,
             max_iter: int = 60, prefer: np.ndarray | None = None) -> IKSolution:
    """Best solution over the seeds (N,6): the first successful one, or (with `prefer`) the
    successful one closest to `prefer`; otherwise the one with the smallest error.
    """
    T_t = np.asarray(T_base_target, dtype=float)
    lo, hi = model.lower_rad + margin_rad, model.upper_rad - margin_rad
    W = np.array([1.0, 1.0, 1.0, length_m, length_m, length_m])
    best, best_key = None, np.inf
    T_flange = T_t if T_flange_tool is None else T_t @ np.linalg.inv(T_flange_tool)
    if not wrist_reachable(model, T_flange):
        q0 = np.clip(np.atleast_2d(q_seeds)[0], lo, hi)
        e = _error(model, q0, T_t, T_flange_tool, 1.0)
        return IKSolution(q0, False, float(np.linalg.norm(e[:3])), float(np.linalg.norm(e[3:])))
    for q in np.atleast_2d(q_seeds).astype(float):
        q = np.clip(q, lo, hi)
        lam = 1e-3
        e = _error(model, q, T_t, T_flange_tool, length_m)
        cost = e @ e
        for it in range(max_iter):
            if it == 20 and np.linalg.norm(e[:3]) > 5e-3:
                break  # stuck far away (a joint limit or another branch): the next seed does better
            J = jacobian(model, q, T_flange_tool) * W[:, None]
            H = J.T @ J
            step = np.linalg.solve(H + lam * (np.diag(np.diag(H)) + 1e-9 * np.eye(6)), J.T @ e)
            q_new = np.clip(q + step, lo, hi)
            e_new = _error(model, q_new, T_t, T_flange_tool, length_m)
            c_new = e_new @ e_new
            if c_new < cost:
                q, e, cost, lam = q_new, e_new, c_new, max(lam * 0.3, 1e-9)
                if np.linalg.norm(e[:3]) < 0.1 * tol_position_m and np.linalg.norm(e[3:]) / length_m < 0.1 * tol_rotation_rad:
                    break
            else:
                lam *= 10.0
                if lam > 1e8:
                    break
        pe, re = float(np.linalg.norm(e[:3])), float(np.linalg.norm(e[3:]) / length_m)
        ok = pe <= tol_position_m and re <= tol_rotation_rad
        key = (0.0 if ok else 1e6 + pe + re) + (float(np.linalg.norm(q - prefer)) if prefer is not None else 0.0)
        if key < best_key:
            best_key, best = key, IKSolution(q.copy(), ok, pe, re)
        if ok and prefer is None:
            break
    assert best is not None
    return best
