"""Phantom frames through the whole capture path: software_device -> .db3 -> playback, the arm
simulator driven by the official SDK -> session. What comes out is what went in."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pyrealsense2")
pytest.importorskip("Robotic_Arm.rm_robot_interface")

from ugrt.datasets.phantom import PhantomConfig, make_phantom  # noqa: E402
from ugrt.datasets.session import read_session  # noqa: E402
from ugrt.localize.capture import CaptureConfig, capture_calibration, capture_scan  # noqa: E402
from ugrt.localize.realsense import RealSenseCamera  # noqa: E402
from ugrt.localize.recording import session_to_recording  # noqa: E402
from ugrt.robot.realman import RealmanArm  # noqa: E402
from ugrt.robot.simulator import ArmSimulator  # noqa: E402
from ugrt.robot.transforms import pose_error  # noqa: E402

FAST = CaptureConfig(speed_frac=1.0, settle_time_s=0.1, poll_s=0.02)
WIRE_RAD = np.radians(0.001)   # the controller reports joints in 0.001 deg


@pytest.fixture(scope="module")
def phantom(tmp_path_factory):
    cfg = PhantomConfig.small(n_stations=3, n_views=2, frames_per_view=2, write_ct=False)
    res = make_phantom(tmp_path_factory.mktemp("phantom"), cfg)
    return read_session(res.session_dir)


def test_phantom_session_recaptured_through_the_sdks(phantom, tmp_path):
    scan_rec, _ = session_to_recording(phantom.root, tmp_path / "scan.db3", part="scan")
    calib_rec, _ = session_to_recording(phantom.root, tmp_path / "calib.db3", part="calib")
    views_q = np.array([v.joints_rad for v in phantom.views])
    stations_q = np.array([s.joints_rad for s in phantom.stations])
    out = tmp_path / "session"
    with ArmSimulator(host="127.0.0.1", port=0, q0_rad=views_q[0], time_scale=0.05) as sim, \
            RealmanArm.connect(sim.uri, timeout_s=0.5) as arm:
        with RealSenseCamera(recording=scan_rec) as cam:
            capture_scan(out, arm, cam, views_q, frames_per_view=len(phantom.views[0].frames), config=FAST)
        with RealSenseCamera(recording=calib_rec) as cam:
            capture_calibration(out, arm, cam, stations_q, config=FAST)
    s = read_session(out)
    assert s.info.depth_units_m == phantom.info.depth_units_m == 0.0001
    assert s.info.camera_serial == phantom.info.camera_serial
    c, c_src = s.intrinsics.color, phantom.intrinsics.color
    assert np.allclose(c.K, c_src.K, rtol=1e-6) and np.allclose(c.coeffs, c_src.coeffs, atol=1e-7)
    for v, v_src in zip(s.views, phantom.views, strict=True):
        for f, f_src in zip(v.frames, v_src.frames, strict=True):
            assert np.abs(s.load_depth_m(f.depth) - phantom.load_depth_m(f_src.depth)).max() <= phantom.info.depth_units_m
            assert np.array_equal(s.load_color(f.color), phantom.load_color(f_src.color))
        assert np.max(np.abs(v.joints_rad - v_src.joints_rad)) <= WIRE_RAD
        rot, pos = pose_error(v.T_base_flange, v_src.T_base_flange)
        assert pos < 2e-5 and rot < 1e-4
    for st, st_src in zip(s.stations, phantom.stations, strict=True):
        assert np.array_equal(s.load_color(st.color), phantom.load_color(st_src.color))
        assert np.abs(s.load_depth_m(st.depth) - phantom.load_depth_m(st_src.depth)).max() <= phantom.info.depth_units_m
        assert np.max(np.abs(st.joints_rad - st_src.joints_rad)) <= WIRE_RAD
