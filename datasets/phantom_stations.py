"""Calibration stations and scan views of the phantom world, chosen through the arm's kinematics.

Every candidate pose is a camera (or board) pose first; the flange pose follows from the mount,
and the candidate is kept only if the numeric IK reaches it within joint limits (2 deg margin),
no link origin or link midpoint comes within 3 cm of the skin or the couch, and what must be in
view is in view (the whole board inside the image with a 15 px margin; the region's centre
visible and not occluded). Nothing is assumed reachable: a candidate that fails is redrawn.

Calibration stations tilt the view by 10-40 deg from the board normal with evenly spread
azimuths and a roll of up to +-35 deg about the optical axis, so the relative rotations span
two axes by well over 30 deg (`rotation_spread_deg` checks it).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from ..robot.ik_numeric import solve_ik
from ..robot.kinematics import RM65_6F, ArmModel, fk, link_frames
from ..robot.transforms import apply_T, inv_T, look_at, make_T
from ..robot.errors import DegenerateError
from .phantom_board import BoardPlate
from .session import StreamIntrinsics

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
          extra_points_base: np.ndarray | None = None) -> np.ndarray | None:
    seeds = IK_SEEDS if prev is None else np.vstack([prev, IK_SEEDS])
    sol = solve_ik(model, T_base_flange, seeds)
    if not sol.success or not obstacles.arm_clear(model, sol.q, extra_points_base):
        return None
    return sol.q


def project(intr: StreamIntrinsics, T_base_cam: np.ndarray, points_base: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p_cam = apply_T(inv_T(T_base_cam), points_base)
    uv, _ = cv2.projectPoints(p_cam.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), intr.K, np.asarray(intr.coeffs, float))
    return uv.reshape(-1, 2), p_cam[:, 2]


def in_view(intr: StreamIntrinsics, T_base_cam: np.ndarray, points_base: np.ndarray, margin_px: float = 15.0) -> bool:
    uv, z = project(intr, T_base_cam, points_base)
    return bool(np.all(z > 0.15) and np.all(uv[:, 0] >= margin_px) and np.all(uv[:, 0] <= intr.width - 1 - margin_px)
                and np.all(uv[:, 1] >= margin_px) and np.all(uv[:, 1] <= intr.height - 1 - margin_px))


def _tilted(normal: np.ndarray, tilt_rad: float, azimuth_rad: float) -> np.ndarray:
    n = normal / np.linalg.norm(normal)
    a = np.cross(n, [0.0, 0.0, 1.0]) if abs(n[2]) < 0.9 else np.cross(n, [1.0, 0.0, 0.0])
    a = Rotation.from_rotvec(n * azimuth_rad).apply(a / np.linalg.norm(a))
    return Rotation.from_rotvec(a * tilt_rad).apply(n)


def _with_roll(T: np.ndarray, roll_rad: float) -> np.ndarray:
    return T @ make_T(Rotation.from_rotvec([0.0, 0.0, roll_rad]).as_matrix(), np.zeros(3))


def calib_stations_eye_in_hand(n: int, rng: np.random.Generator, intr: StreamIntrinsics, board: BoardPlate,
                               T_flange_cam: np.ndarray, obstacles: Obstacles, model: ArmModel = RM65_6F,
                               max_tries: int = 4000, visible: callable | None = None) -> list[Placement]:
    """Camera on the flange looks at the board on its stand from 0.33-0.46 m.

    `visible(T_base_cam, points_base)` (optional) says whether the body leaves those board points
    in sight: the board sits low beside the body, and a tilted view can look across the body."""
    centre = apply_T(board.T_base_board, np.r_[np.array(board.size_m) / 2 * board.print_scale, 0.0][None])[0]
    face = -board.T_base_board[:3, 2]  # the printed face looks along -z_board
    outline = apply_T(board.T_base_board, board.outline_board())
    w, h = np.array(board.size_m) * board.print_scale
    probe_points = apply_T(board.T_base_board, np.array([[u * w, v * h, 0.0] for u in (0.05, 0.5, 0.95)
                                                           for v in (0.05, 0.5, 0.95)]))
    out: list[Placement] = []
    prev = None
    tries = last_ok = 0
    while len(out) < n:
        tries += 1
        if tries > max_tries:
            raise DegenerateError(f"phantom: only {len(out)} of {n} calibration stations reachable with the board in view")
        k = len(out)
        fails = tries - 1 - last_ok
        if fails < 40:  # stratified azimuth and tilt (10-40 deg); where that is unreachable, anything
            az = 2 * np.pi * (k * 0.618034 % 1.0) + rng.uniform(-0.2, 0.2)
            tilt = np.radians(10.0 + 30.0 * ((k * 0.381966 + rng.uniform(0, 0.15)) % 1.0))
        else:
            az, tilt = rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(10.0, 40.0))
        eye = centre + rng.uniform(0.33, 0.46) * _tilted(face, tilt, az)
        T_base_cam = look_at(eye, centre + rng.uniform(-0.02, 0.02, 3), up=(0.0, 0.0, 1.0))
        # roll so the board's long side runs along the image's, then up to +-35 deg off it
        x_in_cam = T_base_cam[:3, :3].T @ board.T_base_board[:3, 0]
        T_base_cam = _with_roll(T_base_cam, np.arctan2(x_in_cam[1], x_in_cam[0]) + np.radians(rng.uniform(-35.0, 35.0)))
        if not in_view(intr, T_base_cam, outline):
            continue
        T_base_flange = T_base_cam @ inv_T(T_flange_cam)
        q = reach(model, T_base_flange, obstacles, prev, T_base_cam[:3, 3])
        if q is None or (visible is not None and not visible(T_base_cam, probe_points)):
            continue
        prev = q
        last_ok = tries
        out.append(Placement(q, fk(model, q), fk(model, q) @ T_flange_cam))
    return out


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
