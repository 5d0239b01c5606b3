"""Calibration stations and scan views of the phantom world, chosen through the arm's kinematics.

Every candidate pose is a camera (or board) pose first; the flange pose follows from the mount,
and the candidate is kept only if the numeric IK reaches it within joint limits (2 deg margin),
no link origin or link midpoint comes within 3 cm of the skin or the couch, and what must be in
view is in view (the whole board inside the image with a 15 px margin; the region's centre
visible and not occluded). Nothing is assumed reachable: a candidate that fails is redrawn.

Calibration stations are what `ugrt calib plan` would propose: from a pool of reachable views
(0.25-0.70 m, tilted 5-60 deg from the board normal, rolled up to +-90 deg, aimed anywhere on
the board's inner half, squares imaged >= 18 px) the D-optimal subset for T_flange_cam, arm
noise included, so the relative rotations span all three axes (`rotation_spread_deg` checks it).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from ..robot.analytic_ik import ik_all
from ..robot.kinematics import RM65_6F, ArmModel, fk, link_frames
from ..robot.transforms import apply_T, inv_T, look_at, make_T
from ..robot.errors import DegenerateError
from .phantom_board import BoardPlate
from .session import StreamIntrinsics

CALIB_DISTANCE_M = (0.25, 0.70)   # camera to aim point, calibration stations
CALIB_TILT_DEG = (5.0, 60.0)       # view axis from the board normal
CALIB_ROLL_DEG = 90.0              # about the optical axis, off the board's long side
CALIB_MIN_SQUARE_PX = 18.0         # shortest imaged square side: below it ArUco loses markers (tilted, far views)
SELECTION_SIGMA_PX = 0.1   # a-priori corner noise for the station choice (the phantom's corners reach ~0.08 px)

# elbow-up, wrist-down configurations that face the couch in front of the arm (+x)
IK_SEEDS = np.array([
    [0.0, 0.3, 1.3, 0.0, 1.3, 0.0],
    [0.0, -0.3, -1.3, 0.0, -1.3, 0.0],
    [0.4, 0.5, 1.0, 0.0, 1.5, 0.0],
    [-0.4, 0.5, 1.0, 0.0, 1.5, 0.0],
    [0.8, 0.2, 1.5, 0.5, 1.0, 0.0],
    [-0.8, 0.2, 1.5, -0.5, 1.0, 0.0],
    [0.0, 0.8, 0.6, 0.0, 1.7, 0.0],
    [0.0, -0.8, -0.6, 0.0, -1.7, 0.0],
])


@dataclass
class Obstacles:
    """What the arm must keep clear of: a signed 'inside' test in the base frame (margin included)."""

    inside: callable  # (N,3) base points -> (N,) bool

    def arm_clear(self, model: ArmModel, q: np.ndarray, extra_points_base: np.ndarray | None = None) -> bool:
        F = link_frames(model, q)[1:, :3, 3]
        pts = [F, 0.5 * (F[1:] + F[:-1])]
        if extra_points_base is not None:
            pts.append(np.atleast_2d(extra_points_base))
        return not bool(np.any(self.inside(np.concatenate(pts))))


@dataclass
class Placement:
    q: np.ndarray              # true joints
    T_base_flange: np.ndarray  # fk(q)
    T_base_cam: np.ndarray


def reach(model: ArmModel, T_base_flange: np.ndarray, obstacles: Obstacles, prev: np.ndarray | None,
          extra_points_base: np.ndarray | None = None, margin_rad: float = np.radians(2.0)) -> np.ndarray | None:
    """Joints that put the flange at the pose within the limits (less `margin_rad`) and keep clear of
    the obstacles, or None: of the closed-form branches, the first clear one in order of distance
    from the previous station's joints (else from the preferred postures, IK_SEEDS).

    Closed form, not iterations: a station pool asks this thousands of times."""
    Q, valid = ik_all(model, T_base_flange)
    Q = Q[valid]
    if len(Q) == 0:
        return None
    refs = IK_SEEDS if prev is None else np.atleast_2d(prev)
    lo, hi = model.lower_rad + margin_rad, model.upper_rad - margin_rad
    # a joint with more than a turn of range may take the turn nearest the reference
    wide = hi - lo > 2 * np.pi
    Q = np.repeat(Q[:, None], len(refs), axis=1)                       # (B, R, 6)
    Q[..., wide] += 2 * np.pi * np.round((refs[None, :, wide] - Q[..., wide]) / (2 * np.pi))
    Q = Q.reshape(-1, 6)
    dist = np.linalg.norm(Q - np.tile(refs, (len(Q) // len(refs), 1)), axis=1)
    ok = np.all((Q >= lo) & (Q <= hi), axis=1)
    for i in np.argsort(np.where(ok, dist, np.inf)):
        if not ok[i]:
            break
        if obstacles.arm_clear(model, Q[i], extra_points_base):
            return Q[i].copy()
    return None


def project(intr: StreamIntrinsics, T_base_cam: np.ndarray, points_base: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p_cam = apply_T(inv_T(T_base_cam), points_base)
    uv, _ = cv2.projectPoints(p_cam.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), intr.K, np.asarray(intr.coeffs, float))
    return uv.reshape(-1, 2), p_cam[:, 2]


def in_view(intr: StreamIntrinsics, T_base_cam: np.ndarray, points_base: np.ndarray, margin_px: float = 15.0) -> bool:
    uv, z = project(intr, T_base_cam, points_base)
    return bool(np.all(z > 0.15) and np.all(uv[:, 0] >= margin_px) and np.all(uv[:, 0] <= intr.width - 1 - margin_px)
                and np.all(uv[:, 1] >= margin_px) and np.all(uv[:, 1] <= intr.height - 1 - margin_px))


def min_square_px(intr: StreamIntrinsics, T_base_cam: np.ndarray, board: BoardPlate) -> float:
    """Shortest side (px) of any imaged board square: how small the markers get in this view."""
    sx, sy = board.spec.squares
    g = np.stack(np.meshgrid(np.arange(sx + 1), np.arange(sy + 1)), -1).reshape(-1, 2) * board.spec.square_m
    uv, _ = project(intr, T_base_cam, apply_T(board.T_base_board, np.c_[g * board.print_scale, np.zeros(len(g))]))
    uv = uv.reshape(sy + 1, sx + 1, 2)
    return float(min(np.linalg.norm(np.diff(uv, axis=1), axis=-1).min(), np.linalg.norm(np.diff(uv, axis=0), axis=-1).min()))


def _tilted(normal: np.ndarray, tilt_rad: float, azimuth_rad: float) -> np.ndarray:
    """`normal` tilted by `tilt_rad` towards the azimuth `azimuth_rad` about it (Rodrigues: both
    rotation axes are perpendicular to the vector they turn, so each is cos + sin of a cross)."""
    n = normal / np.linalg.norm(normal)
    a = np.cross(n, [0.0, 0.0, 1.0]) if abs(n[2]) < 0.9 else np.cross(n, [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    a = a * np.cos(azimuth_rad) + np.cross(n, a) * np.sin(azimuth_rad)
    return n * np.cos(tilt_rad) + np.cross(a, n) * np.sin(tilt_rad)


def _with_roll(T: np.ndarray, roll_rad: float) -> np.ndarray:
    return T @ make_T(Rotation.from_rotvec([0.0, 0.0, roll_rad]).as_matrix(), np.zeros(3))


def calib_stations_eye_in_hand(n: int, rng: np.random.Generator, intr: StreamIntrinsics, board: BoardPlate,
                               T_flange_cam: np.ndarray, obstacles: Obstacles, model: ArmModel = RM65_6F,
                               max_tries: int = 4000, visible: callable | None = None,
                               pool_factor: int = 8) -> list[Placement]:
    """Camera on the flange looks at the board on its stand; the stations a planner would pick.

    A pool of `pool_factor * n` reachable views (CALIB_DISTANCE_M from the aim point, CALIB_TILT_DEG
    from the board normal, rolled up to CALIB_ROLL_DEG about the optical axis off the board's long
    side, aimed anywhere on the inner half of the board, squares imaged >= CALIB_MIN_SQUARE_PX) is
    drawn first; then n of them are chosen greedily,
    D-optimally for T_flange_cam with the board pose, the board scale and each station's flange
    pose (under the arm's a-priori noise) marginalised, as `ugrt calib plan` does: the hand-eye's
    translation along the optical axis trades off against the board scale unless the distances
    and aim points vary, and only rotations between stations separate its translation.

    `visible(T_base_cam, points_base)` (optional) says whether the body leaves those board points
    in sight: the board sits low beside the body, and a tilted view can look across the body."""
    from ..calib.arm_noise import flange_prior_cov   # lazy: the selection criterion is the calibration's own
    from ..calib.station_info import greedy_d_optimal, station_information
    w, h = np.array(board.size_m) * board.print_scale
    face = -board.T_base_board[:3, 2]  # the printed face looks along -z_board
    outline = apply_T(board.T_base_board, board.outline_board())
    probe_points = apply_T(board.T_base_board, np.array([[u * w, v * h, 0.0] for u in (0.05, 0.5, 0.95)
                                                           for v in (0.05, 0.5, 0.95)]))
    corners = board.corners_board()
    k = np.array([intr.fx, intr.fy, intr.cx, intr.cy])
    pool: list[Placement] = []
    infos: list[np.ndarray] = []
    prev = None
    n_pool = max(n, pool_factor * n)
    tries = 0
    while len(pool) < n_pool:
        tries += 1
        if tries > max_tries * pool_factor:
            if len(pool) >= n:
                break
            raise DegenerateError(f"phantom: only {len(pool)} of {n} calibration stations reachable with the board in view")
        az, tilt = rng.uniform(0, 2 * np.pi), np.arccos(rng.uniform(np.cos(np.radians(CALIB_TILT_DEG[1])), np.cos(np.radians(CALIB_TILT_DEG[0]))))
        aim = apply_T(board.T_base_board, np.array([[rng.uniform(0.25, 0.75) * w, rng.uniform(0.25, 0.75) * h, 0.0]]))[0]
        eye = aim + rng.uniform(*CALIB_DISTANCE_M) * _tilted(face, tilt, az)
        T_base_cam = look_at(eye, aim, up=(0.0, 0.0, 1.0))
        # roll so the board's long side runs along the image's, then up to +-90 deg off it
        x_in_cam = T_base_cam[:3, :3].T @ board.T_base_board[:3, 0]
        T_base_cam = _with_roll(T_base_cam, np.arctan2(x_in_cam[1], x_in_cam[0]) + np.radians(rng.uniform(-CALIB_ROLL_DEG, CALIB_ROLL_DEG)))
        if not in_view(intr, T_base_cam, outline) or min_square_px(intr, T_base_cam, board) < CALIB_MIN_SQUARE_PX:
            continue
        T_base_flange = T_base_cam @ inv_T(T_flange_cam)
        q = reach(model, T_base_flange, obstacles, prev, T_base_cam[:3, 3])
        if q is None or (visible is not None and not visible(T_base_cam, probe_points)):
            continue
        prev = q
        F = fk(model, q)
        pool.append(Placement(q, F, F @ T_flange_cam))
        infos.append(station_information(T_flange_cam, board.T_base_board, F, corners, k, SELECTION_SIGMA_PX,
                                         flange_prior_cov(model, q, F)))
    return [pool[i] for i in greedy_d_optimal(infos, n)]


def calib_stations_eye_to_hand(n: int, rng: np.random.Generator, intr: StreamIntrinsics, board: BoardPlate,
                               T_base_cam: np.ndarray, T_flange_board: np.ndarray, obstacles: Obstacles,
                               model: ArmModel = RM65_6F, max_tries: int = 4000) -> list[Placement]:
    """Static camera; the arm presents the board (on the flange) at 0.33-0.50 m, tilted and rolled."""
    half = np.r_[np.array(board.size_m) / 2 * board.print_scale, 0.0]
    out: list[Placement] = []
    prev = None
    tries = 0
    cam_z = T_base_cam[:3, 2]
    while len(out) < n:
        tries += 1
        if tries > max_tries:
            raise DegenerateError(f"phantom: only {len(out)} of {n} eye-to-hand stations reachable with the board in view")
        k = len(out)
        dir_cam = _tilted(np.array([0.0, 0.0, 1.0]), np.radians(rng.uniform(0, 10)), rng.uniform(0, 2 * np.pi))
        centre = T_base_cam[:3, 3] + rng.uniform(0.33, 0.50) * (T_base_cam[:3, :3] @ dir_cam)
        # board z (into the board) points away from the camera, tilted about spread axes
        az = 2 * np.pi * (k * 0.618034 % 1.0)
        z_board = _tilted(cam_z, np.radians(rng.uniform(5.0, 38.0)), az)
        R = look_at(np.zeros(3), z_board, up=(0.0, 0.0, 1.0))[:3, :3]
        R = R @ Rotation.from_rotvec([0, 0, np.radians(rng.uniform(-40, 40))]).as_matrix()
        T_base_board = make_T(R, centre - R @ half)
        plate = BoardPlate(board.spec, T_base_board, board.print_scale)
        if not in_view(intr, T_base_cam, apply_T(T_base_board, plate.outline_board())):
            continue
        T_base_flange = T_base_board @ inv_T(T_flange_board)
        q = reach(model, T_base_flange, obstacles, prev)
        if q is None:
            continue
        prev = q
        out.append(Placement(q, fk(model, q), T_base_cam))
    return out


@dataclass
class ViewTarget:
    region: int
    point_base: np.ndarray
    normal_base: np.ndarray


def scan_views(n: int, rng: np.random.Generator, intr: StreamIntrinsics, targets: list[ViewTarget],
               T_flange_cam: np.ndarray, obstacles: Obstacles, visible: callable,
               model: ArmModel = RM65_6F, max_tries_each: int = 400) -> list[tuple[int, Placement]]:
    """Views 0.30-0.45 m from the skin looking at each region in turn (region of view k = k mod 4).

    The view axis starts along the outward normal and tilts up to 55 deg (the far side of the
    body is only reachable obliquely). `visible(T_base_cam, point)` checks occlusion by ray casting.
    """
    out = []
    prev = None
    for k in range(n):
        tgt = targets[k % len(targets)]
        for attempt in range(max_tries_each):
            tilt = np.radians(min(55.0, 10.0 + attempt * 0.25) * rng.uniform(0.0, 1.0))
            eye = tgt.point_base + rng.uniform(0.30, 0.45) * _tilted(tgt.normal_base, tilt, rng.uniform(0, 2 * np.pi))
            aim = tgt.point_base + rng.uniform(-0.015, 0.015, 3)
            T_base_cam = _with_roll(look_at(eye, aim, up=(0.0, 0.0, 1.0)), np.radians(rng.uniform(-30.0, 30.0)))
            if not in_view(intr, T_base_cam, tgt.point_base[None], margin_px=80.0):
                continue
            q = reach(model, T_base_cam @ inv_T(T_flange_cam), obstacles, prev, T_base_cam[:3, 3])
            if q is None or not visible(T_base_cam, tgt.point_base):  # IK first: a single-ray cast costs more
                continue
            prev = q
            out.append((tgt.region, Placement(q, fk(model, q), fk(model, q) @ T_flange_cam)))
            break
        else:
            raise DegenerateError(f"phantom: no reachable view of region {tgt.region} in {max_tries_each} tries")
    return out


def rotation_spread_deg(T_list: list[np.ndarray]) -> np.ndarray:
    """Spread (max - min, deg) of the rotation vectors relative to the mean rotation, along the
    principal axes of their scatter, largest first: two entries >= 30 mean two axes are excited."""
    Rs = Rotation.from_matrix(np.array([T[:3, :3] for T in T_list]))
    mean = Rs.mean()
    rv = (mean.inv() * Rs).as_rotvec()
    _, _, Vt = np.linalg.svd(rv - rv.mean(0))
    proj = rv @ Vt.T
    return np.degrees(proj.max(0) - proj.min(0))
