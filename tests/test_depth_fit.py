"""Depth scale/offset from board pixels, and its sensitivity to the poses the fit holds fixed."""

from __future__ import annotations

import numpy as np

from ugrt.calib.depth_fit import camera_in_board, fit_depth, fit_sensitivity
from ugrt.calib.observations import DepthSamples, StationObservation
from ugrt.robot.transforms import inv_T, make_T, rot_x, rot_z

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
