"""Closed-form inverse kinematics of the RM65 (spherical wrist, no shoulder offset): up to 8 branches.

From the modified DH table (`ArmModel.dh`): a1 = a2 = 0, d2 = d3 = 0, a4 = a5 = 0, d5 = 0, so
the axes of joints 4, 5, 6 meet at the wrist centre W = p_flange - d6 z_flange, and W depends
on joints 1-3 only. With theta = q + offset, in frame 2 the wrist centre is
(a3 + d4 sin th3, -d4 cos th3), which gives
    th1 = atan2(Wy, Wx) (shoulder front) or + pi (back),
    sin th3 = (r^2 - a3^2 - d4^2) / (2 a3 d4) (elbow up / down),
    th2 = atan2(v, u) - atan2(py, px),
and the wrist rotation Rx(90)^T R_3_6 = Rz(th4) Ry(th5) Rz(th6) (ZYZ Euler, two branches).
The IK uses these as warm starts for every spin of the probe about its axis; `fk` checks
every branch, so a wrong branch is never returned as valid.
"""

from __future__ import annotations

import numpy as np

from .kinematics import ArmModel, fk


_CHECKED: set[tuple] = set()


def _check_structure(model: ArmModel) -> None:
    key = tuple((d.a_prev_m, d.alpha_prev_rad, d.d_m, d.offset_rad) for d in model.dh)
    if key in _CHECKED:
        return
    r = model.dh
    ok = (model.dof == 6 and r[0].a_prev_m == 0 and r[1].a_prev_m == 0 and r[1].d_m == 0 and r[2].d_m == 0
          and r[3].a_prev_m == 0 and r[4].a_prev_m == 0 and r[4].d_m == 0
          and np.isclose(r[1].alpha_prev_rad, np.pi / 2) and np.isclose(r[2].alpha_prev_rad, 0)
          and np.isclose(r[3].alpha_prev_rad, np.pi / 2) and np.isclose(r[4].alpha_prev_rad, -np.pi / 2)
          and np.isclose(r[5].alpha_prev_rad, np.pi / 2))
    if not ok:
        raise ValueError(f"{model.name}: closed-form IK needs the RM65 structure (spherical wrist, no offsets)")
    _CHECKED.add(key)


def _rz(angle: np.ndarray) -> np.ndarray:
    """Rotations about z, (...,3,3), for angles (...)."""
    c, s = np.cos(angle), np.sin(angle)
    R = np.zeros(angle.shape + (3, 3))
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1], R[..., 2, 2] = c, -s, s, c, 1.0
    return R


def _rx(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _R03(model: ArmModel, q123: np.ndarray) -> np.ndarray:
    """Orientation of link 3, (...,3,3): Rx(alpha_0) Rz(th1) Rx(alpha_1) Rz(th2) Rx(alpha_2) Rz(th3).

    The DH translations do not touch the orientation, so this is the rotation part of
    `link_frames(...)[:, 3]` without building the full 4x4 chain.
    """
    R = _rx(model.dh[0].alpha_prev_rad) @ _rz(q123[..., 0] + model.dh[0].offset_rad)
    for i in (1, 2):
        R = R @ _rx(model.dh[i].alpha_prev_rad) @ _rz(q123[..., i] + model.dh[i].offset_rad)
    return R


def ik_all(model: ArmModel, T_base_flange: np.ndarray, tol_m: float = 1e-7) -> tuple[np.ndarray, np.ndarray]:
    """All 8 branches for poses (N,4,4) or (4,4): joints (N,8,6) and a validity mask (N,8).

    Branch k = 4 * (shoulder back) + 2 * (elbow down) + (wrist flipped). Joint angles are
    wrapped to (-pi, pi]; a branch is valid when it reproduces the pose. Joint limits are not
    applied here. All branches are computed at once (arrays over poses x branches): the cost
    is in numpy call overhead, not arithmetic, for the few poses a solve asks about.
    """
    _check_structure(model)
    T = np.asarray(T_base_flange, dtype=float)
    single = T.ndim == 2
    T = T.reshape(-1, 4, 4)
    N = T.shape[0]
    d1, a3, d4, d6 = model.dh[0].d_m, model.dh[2].a_prev_m, model.dh[3].d_m, model.dh[5].d_m
    off = np.array([r.offset_rad for r in model.dh])
    W = T[:, :3, 3] - d6 * T[:, :3, 2]
    rho = np.hypot(W[:, 0], W[:, 1])[:, None]
    v = (W[:, 2] - d1)[:, None]
    r2 = rho ** 2 + v ** 2
    s3 = (r2 - a3 ** 2 - d4 ** 2) / (2 * a3 * d4)
    reach = np.abs(s3[:, 0]) <= 1.0
    s3c = np.clip(s3, -1.0, 1.0)
    # The 4 arm branches (shoulder front/back x elbow up/down), in that order.
    shoulder = np.array([1.0, 1.0, -1.0, -1.0])
    elbow_down = np.array([False, True, False, True])
    th1 = np.arctan2(shoulder * W[:, 1:2], shoulder * W[:, 0:1])            # (N,4)
    u = shoulder * rho
    th3 = np.where(elbow_down, np.pi - np.arcsin(s3c), np.arcsin(s3c))
    px, py = a3 + d4 * np.sin(th3), -d4 * np.cos(th3)
    th2 = np.arctan2(v, u) - np.arctan2(py, px)
    q123 = np.stack([th1, th2, th3], -1) - off[:3]                            # (N,4,3)
    R36 = np.swapaxes(_R03(model, q123), -1, -2) @ T[:, None, :3, :3]
    A = np.stack([R36[..., 0, :], R36[..., 2, :], -R36[..., 1, :]], -2)     # Rx(90)^T R36 = Rz Ry Rz
    c5 = np.clip(A[..., 2, 2], -1.0, 1.0)
    wrist = np.array([1.0, -1.0])                                            # (2,): the two wrist branches
    th5 = wrist * np.arccos(c5)[..., None]                                   # (N,4,2)
    th4 = np.arctan2(wrist * A[..., 1, 2, None], wrist * A[..., 0, 2, None])
    th6 = np.arctan2(wrist * A[..., 2, 1, None], -wrist * A[..., 2, 0, None])
    q456 = np.stack([th4, th5, th6], -1) - off[3:]                           # (N,4,2,3)
    q = np.concatenate([np.broadcast_to(q123[:, :, None, :], (N, 4, 2, 3)), q456], -1).reshape(N, 8, 6)
    out = (q + np.pi) % (2 * np.pi) - np.pi
    Tq = fk(model, out.reshape(-1, 6)).reshape(N, 8, 4, 4)
    err = np.linalg.norm(Tq[..., :3, 3] - T[:, None, :3, 3], axis=-1) + \
        np.linalg.norm(Tq[..., :3, :3] - T[:, None, :3, :3], axis=(-1, -2)) * 0.1
    valid = reach[:, None] & (err < tol_m * 10 + 1e-6)
    if single:
        return out[0], valid[0]
    return out, valid
