"""Calibration end to end on a phantom session (detection on rendered images), run on a copy of the
session folder alone, so nothing can reach the ground truth."""

from __future__ import annotations

import shutil

import gtsam
import numpy as np
import pytest

from ugrt.calib.pipeline import calibrate_session
from ugrt.calib.uncertainty import ellipsoid_mahalanobis2
from ugrt.datasets.session import read_session
from ugrt.datasets.truth import read_truth
from ugrt.robot.transforms import pose_error

phantom = pytest.importorskip("ugrt.datasets.phantom")


@pytest.fixture(scope="session")
def ideal_phantom(tmp_path_factory):
    out = tmp_path_factory.mktemp("calib_phantom")
    res = phantom.make_phantom(out / "world", phantom.PhantomConfig.small(seed=2, noise="ideal", n_views=0, n_stations=10))
    alone = out / "alone" / "session"
    shutil.copytree(res.session_dir, alone)
    return alone, read_truth(res.truth_dir)


def test_ideal_phantom_recovered_almost_exactly(ideal_phantom):
    session_dir, truth = ideal_phantom
    run = calibrate_session(read_session(session_dir), "all")
    cal = run.calibration
    dr, dt = pose_error(cal.T_flange_cam, truth.T_flange_cam)
    # ideal = no image, depth or encoder noise; what is left is the detector's sub-pixel error
    # (~0.09 px) through 10 stations: the graph's own sigma is ~0.01 deg / 0.03 mm
    assert np.rad2deg(dr) < 0.03 and dt < 0.1e-3
    xi = gtsam.Pose3.Logmap(gtsam.Pose3(truth.T_flange_cam).between(gtsam.Pose3(cal.T_flange_cam)))
    assert ellipsoid_mahalanobis2(cal.cov_T_flange_cam, xi) < 22.5      # chi2(6) at 99.9 %
    assert abs(cal.depth_scale * truth.depth_scale - 1.0) < 5e-4         # phantom: measured = scale * true
    best_classical = min(pose_error(m.T_hand_eye, truth.T_flange_cam)[1] for m in run.methods[1:] if m.T_hand_eye is not None)
    assert dt < best_classical
    assert cal.rms_px < 0.3 and len(cal.stations_used) == 10
