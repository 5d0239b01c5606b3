"""Depth scale/offset from board pixels, and its sensitivity to the poses the fit holds fixed."""

from __future__ import annotations

import numpy as np

from dataclasses import replace

from ugrt.calib.depth_fit import camera_in_board, fit_depth, fit_sensitivity, with_depth_intrinsics
from ugrt.calib.observations import DepthSamples, StationObservation
from ugrt.calib.pixels import depth_rays
from ugrt.datasets.session import StreamIntrinsics
from ugrt.robot.transforms import inv_T, make_T, rot_x, rot_y, rot_z

SCALE, OFFSET = 1.002, 0.0003          # true = SCALE * measured + OFFSET
X = make_T(rot_x(0.1) @ rot_z(-1.5), [0.07, -0.002, 0.045])   # T_flange_cam
W = make_T(rot_z(0.4), [0.3, -0.2, -0.1])                      # T_base_board


def _stations():
    """Cameras square above the board (optical axis along -z_board) at 0.3-0.5 m, spun and shifted."""
    rng = np.random.default_rng(3)
    a, b = np.meshgrid(np.linspace(-0.3, 0.3, 9), np.linspace(-0.2, 0.2, 7))
    rays = np.column_stack([a.ravel(), b.ravel(), np.ones(a.size)])
    obs, flange = [], {}
    for i, h in enumerate(np.linspace(0.3, 0.5, 6)):
        T_board_cam = make_T(np.diag([1.0, -1.0, -1.0]) @ rot_z(rng.uniform(-np.pi, np.pi)),
                             [rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), h])
        F = W @ T_board_cam @ inv_T(X)
        d_true = np.full(len(rays), h)                  # a frontal board: every pixel's z-depth is h
        obs.append(StationObservation(i, F, inv_T(T_board_cam),
                                      depth=DepthSamples(rays, (d_true - OFFSET) / SCALE, np.full(len(rays), 1e-3))))
        flange[i] = F
    return obs, flange


def test_fit_recovers_scale_and_offset():
    obs, flange = _stations()
    fit = fit_depth(obs, {i: camera_in_board("eye-in-hand", X, W, F) for i, F in flange.items()})
    assert abs(fit.scale - SCALE) < 1e-9 and abs(fit.offset_m - OFFSET) < 1e-9


def test_sensitivity_to_the_fixed_poses():
    # Moving the camera forward along its optical axis by t makes the chain predict every board
    # distance t shorter: the offset absorbs exactly -t, the scale nothing. A spin about the axis
    # changes no distance. The board moved along its normal (towards the cameras) does the same.
    obs, flange = _stations()
    fit = fit_depth(obs, {i: camera_in_board("eye-in-hand", X, W, F) for i, F in flange.items()})
    J = fit_sensitivity(obs, "eye-in-hand", X, W, flange, fit)
    assert J.shape == (2, 12)
    assert abs(J[1, 5] + 1.0) < 1e-3 and abs(J[0, 5]) < 1e-3        # X translation along the camera z
    assert np.abs(J[:, 2]).max() < 1e-3                              # X rotation about the camera z
    assert abs(J[1, 11] + 1.0) < 1e-3 and abs(J[0, 11]) < 1e-3      # W translation along the board normal


TRUE_K = StreamIntrinsics(848, 480, 606.9, 607.1, 423.4, 241.2, coeffs=np.array([0.02, -0.05, 0.0, 0.0, 0.01]))


def _tilted_stations(recorded_with: StreamIntrinsics, noise_m: float = 0.0):
    """Boards tilted 25-45 deg to the camera, their pixels' depths made through TRUE_K; the
    samples' rays built through `recorded_with` (what the pipeline does with the intrinsics file)."""
    rng = np.random.default_rng(5)
    u, v = np.meshgrid(np.arange(60, 800, 37.0), np.arange(40, 440, 29.0))
    pix = np.column_stack([u.ravel(), v.ravel()])
    rays_true, rays_given = depth_rays(pix, TRUE_K), depth_rays(pix, recorded_with)
    obs, flange = [], {}
    for i, (tilt, h) in enumerate(zip(np.deg2rad([25, 35, 45, -30, -40, 30]), np.linspace(0.25, 0.55, 6))):
        R = np.diag([1.0, -1.0, -1.0]) @ (rot_x(tilt) if i % 2 else rot_y(tilt)) @ rot_z(0.7 * i)
        T_board_cam = make_T(R, [0.01 * i, -0.02, h])
        T_cam_board = inv_T(T_board_cam)
        n, c = T_board_cam[2, :3], T_board_cam[2, 3]
        d_true = -c / (rays_true @ n) + rng.normal(0.0, noise_m, len(pix))   # z-depth on the tilted plane
        F = W @ T_board_cam @ inv_T(X)
        obs.append(StationObservation(i, F, T_cam_board,
                                      depth=DepthSamples(rays_given, (d_true - OFFSET) / SCALE, np.full(len(pix), 1e-3),
                                                         pixels_px=pix)))
        flange[i] = F
    return obs, flange


def _fit(obs, flange):
    return fit_depth(obs, {i: camera_in_board("eye-in-hand", X, W, F) for i, F in flange.items()})


def test_refined_intrinsics_rebuild_the_depth_rays():
    # The intrinsics file 0.4 % off in fx and fy (the `hard` phantom): through its rays, tilted
    # boards read as a depth scale error; rebuilt through the right intrinsics, the fit is exact.
    factory = replace(TRUE_K, fx=TRUE_K.fx * 1.004, fy=TRUE_K.fy * 0.996)
    obs, flange = _tilted_stations(factory)
    biased = _fit(obs, flange)
    assert abs(biased.scale / SCALE - 1) > 3e-4
    fixed = _fit(with_depth_intrinsics(obs, TRUE_K), flange)
    assert abs(fixed.scale - SCALE) < 1e-9 and abs(fixed.offset_m - OFFSET) < 1e-9


def test_sensitivity_to_the_intrinsics_predicts_their_error():
    # The sensitivity's intrinsics columns, at the right intrinsics, carry a small focal error
    # into the scale as the fit through the wrong rays finds it (noisy depth: the Huber weights
    # of an exact fit would collapse on any change).
    dfx, dfy = 0.3, -0.2                    # px
    obs, flange = _tilted_stations(TRUE_K, noise_m=0.5e-3)
    fit = _fit(obs, flange)
    J = fit_sensitivity(obs, "eye-in-hand", X, W, flange, fit, intrinsics=TRUE_K)
    assert J.shape == (2, 16)
    off = _fit(with_depth_intrinsics(obs, replace(TRUE_K, fx=TRUE_K.fx + dfx, fy=TRUE_K.fy + dfy)), flange)
    predicted = np.array([fit.scale, fit.offset_m]) + J[:, 12:14] @ [dfx, dfy]
    assert abs(off.scale - fit.scale) > 1e-5                     # the focal error does move the scale
    assert abs(off.scale - predicted[0]) < 0.02 * abs(off.scale - fit.scale)
    assert abs(off.offset_m - predicted[1]) < 0.02 * abs(off.offset_m - fit.offset_m) + 1e-9
