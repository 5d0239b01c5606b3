"""Classical hand-eye baselines: OpenCV's five AX = XB solvers and two AX = ZB (robot-world) solvers.

Eye-in-hand returns `T_flange_cam` and `T_base_board`; eye-to-hand returns `T_base_cam` and
`T_flange_board`. The board pose at each station comes from PnP on the detected corners.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..robot.errors import DegenerateError
from ..robot.transforms import inv_T, make_T, project_to_SO3

HAND_EYE_METHODS = {"tsai": cv2.CALIB_HAND_EYE_TSAI, "park": cv2.CALIB_HAND_EYE_PARK,
                    "horaud": cv2.CALIB_HAND_EYE_HORAUD, "andreff": cv2.CALIB_HAND_EYE_ANDREFF,
                    "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS}
ROBOT_WORLD_METHODS = {"shah": cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH, "li": cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI}
CLASSICAL_METHODS = tuple(HAND_EYE_METHODS) + tuple(ROBOT_WORLD_METHODS)


@dataclass
class HandEyeResult:
    method: str
    mount: str
    T_hand_eye: np.ndarray     # T_flange_cam (eye-in-hand) or T_base_cam (eye-to-hand)
    T_world_target: np.ndarray  # T_base_board (eye-in-hand) or T_flange_board (eye-to-hand)


def board_pose_pnp(points_board: np.ndarray, corners_px: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """T_cam_board from corners: IPPE for a plane, then Levenberg-Marquardt refinement."""
    obj = points_board.astype(np.float64).reshape(-1, 1, 3)
    img = corners_px.astype(np.float64).reshape(-1, 1, 2)
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_ITERATIVE)
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, dist, rvec, tvec)
    return make_T(cv2.Rodrigues(rvec)[0], tvec.ravel())


def _target_in_world(T_world_hand: list[np.ndarray], T_hand_eye: np.ndarray, T_eye_target: list[np.ndarray]) -> np.ndarray:
    """Average of the per-station chain world <- hand <- eye <- target (chordal mean of rotations)."""
    Ts = [A @ T_hand_eye @ B for A, B in zip(T_world_hand, T_eye_target)]
    R = project_to_SO3(np.mean([T[:3, :3] for T in Ts], axis=0))
    return make_T(R, np.mean([T[:3, 3] for T in Ts], axis=0))


def solve_classical(method: str, mount: str, T_base_flange: list[np.ndarray], T_cam_board: list[np.ndarray]) -> HandEyeResult:
    if len(T_base_flange) < 3:
        raise DegenerateError(f"{method} needs >= 3 stations, got {len(T_base_flange)}")
    if mount == "eye-in-hand":
        # AX = XB with A = flange motion, B = camera motion: OpenCV takes gripper->base and target->cam
        A = T_base_flange
        hand_name = "flange"
    elif mount == "eye-to-hand":
        # static camera: the same solver on base->gripper poses returns cam->base, i.e. T_base_cam
        A = [inv_T(T) for T in T_base_flange]
        hand_name = "base"
    else:
        raise ValueError(f"unknown mount {mount!r}")
    if method in HAND_EYE_METHODS:
        R, t = cv2.calibrateHandEye([T[:3, :3] for T in A], [T[:3, 3:4] for T in A],
                                    [T[:3, :3] for T in T_cam_board], [T[:3, 3:4] for T in T_cam_board],
                                    method=HAND_EYE_METHODS[method])
        X = make_T(project_to_SO3(R), np.asarray(t).ravel())
        # world <- target: eye-in-hand base<-flange<-cam<-board; eye-to-hand flange<-base<-cam<-board
        W = _target_in_world(A, X, T_cam_board)
    elif method in ROBOT_WORLD_METHODS:
        if mount == "eye-in-hand":
            # cTw = cTg gTb bTw with w = board, g = flange
            cTw = T_cam_board
        else:
            # T_board_cam = T_board_flange T_flange_base T_base_cam: "cam" <- board, "world" <- camera
            cTw = [inv_T(T) for T in T_cam_board]
        gTb = [inv_T(T) for T in T_base_flange]
        R_wb, t_wb, R_cg, t_cg = cv2.calibrateRobotWorldHandEye(
            [T[:3, :3] for T in cTw], [T[:3, 3:4] for T in cTw], [T[:3, :3] for T in gTb], [T[:3, 3:4] for T in gTb],
            method=ROBOT_WORLD_METHODS[method])
        wTb = make_T(project_to_SO3(R_wb), np.asarray(t_wb).ravel())
        cTg = make_T(project_to_SO3(R_cg), np.asarray(t_cg).ravel())
        if mount == "eye-in-hand":
            X, W = inv_T(cTg), inv_T(wTb)        # T_flange_cam, T_base_board
        else:
            X, W = inv_T(wTb), inv_T(cTg)        # T_base_cam, T_flange_board
    else:
        raise ValueError(f"unknown method {method!r}; expected one of {CLASSICAL_METHODS}")
    if not np.all(np.isfinite(X)):
        raise DegenerateError(f"{method} returned no finite solution ({hand_name} motion too poor)")
    return HandEyeResult(method, mount, X, W)


@dataclass
class ClassicalRun:
    result: HandEyeResult | None
    rms_px: float              # reprojection RMS of all corners through the chain (nan without corners)
    error: str = ""


def chain_rms_px(mount: str, X: np.ndarray, W: np.ndarray, observations, k_pinhole: np.ndarray) -> float:
    """RMS pixel error of every corner through base<-flange<-cam (or its eye-to-hand chain)."""
    from .factors import reprojection_residual  # local: factors imports gtsam, keep this module light
    sq, n = 0.0, 0
    for o in observations:
        if not o.has_corners:
            continue
        r = reprojection_residual(mount, X, W, o.T_base_flange, k_pinhole, 1.0, o.points_board, o.pixels)[0]
        sq += float(r @ r)
        n += r.shape[0] // 2
    return float(np.sqrt(sq / n)) if n else float("nan")


def run_all_classical(mount: str, observations, k_pinhole: np.ndarray,
                      methods: tuple[str, ...] = CLASSICAL_METHODS) -> dict[str, ClassicalRun]:
    Tbf = [o.T_base_flange for o in observations]
    Tcb = [o.T_cam_board for o in observations]
    out = {}
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)   # tiny problems: OpenCV's thread pool only adds contention
    try:
        for m in methods:
            try:
                res = solve_classical(m, mount, Tbf, Tcb)
                out[m] = ClassicalRun(res, chain_rms_px(mount, res.T_hand_eye, res.T_world_target, observations, k_pinhole))
            except (cv2.error, DegenerateError, np.linalg.LinAlgError) as e:
                out[m] = ClassicalRun(None, float("nan"), str(e).strip().splitlines()[-1])
    finally:
        cv2.setNumThreads(threads)
    return out


def best_classical(runs: dict[str, ClassicalRun]) -> ClassicalRun:
    ok = [r for r in runs.values() if r.result is not None]
    if not ok:
        raise DegenerateError("every classical hand-eye method failed: " +
                              "; ".join(f"{k}: {r.error}" for k, r in runs.items()))
    # without corners (poses only) every method has rms nan: fall back to the first that ran
    return min(ok, key=lambda r: r.rms_px if np.isfinite(r.rms_px) else np.inf)
