"""The official Realman SDK against our protocol simulator, through the `RealmanArm` driver.

Everything talks to 127.0.0.1 only; every simulator and connection is closed by its fixture.
"""

import threading
import time

import numpy as np
import pytest

pytest.importorskip("Robotic_Arm.rm_robot_interface")

from ugrt.robot.arm import Arm, ArmError  # noqa: E402
from ugrt.robot.kinematics import RM65_6F, RM65_B, default_probe_tool, fk  # noqa: E402
from ugrt.robot.realman import RealmanAddress, RealmanArm, raw_stop  # noqa: E402
from ugrt.robot.simulator import ArmSimulator  # noqa: E402
from ugrt.robot.transforms import pose_error  # noqa: E402

TIME_SCALE = 0.25   # motions 4x faster than the real arm, to keep the tests short


@pytest.fixture
def sim():
    with ArmSimulator(host="127.0.0.1", port=0, time_scale=TIME_SCALE) as s:
        yield s


@pytest.fixture
def arm(sim):
    a = RealmanArm.connect(sim.uri, timeout_s=0.5)
    yield a
    a.close()


def test_sdk_connects_and_reports_state(sim, arm):
    assert isinstance(arm, Arm)
    # The SDK asked everything a real controller is asked at connect.
    asked = [m["command"] for m in sim.log]
    for cmd in ("get_arm_software_info", "get_joint_min_pos", "get_joint_max_speed", "get_DH_data"):
        assert cmd in asked
    st = arm.state()
    assert np.allclose(st.joints_rad, sim.joints_rad, atol=np.radians(0.002))
    rot, pos = pose_error(st.T_base_flange, fk(RM65_6F, sim.joints_rad))
    assert pos < 2e-6 and rot < 2e-3   # wire resolution: 0.001 mm, 0.001 rad
    assert st.error_codes == [0]


def test_movej_reaches_target_within_speed_limits(sim, arm):
    q0 = arm.state().joints_rad
    q1 = q0 + np.radians([30.0, -10.0, 15.0, 20.0, -25.0, 40.0])
    t0 = time.monotonic()
    arm.move_joints(q1, speed_frac=0.5)
    elapsed = time.monotonic() - t0
    assert np.allclose(sim.joints_rad, q1, atol=np.radians(0.01))
    # No joint may have exceeded half its rated speed (scaled to simulated time).
    fastest = np.max(np.abs(q1 - q0) / (0.5 * RM65_6F.max_speed_rad_s)) * TIME_SCALE
    assert elapsed >= fastest


def test_out_of_limit_targets_are_refused(sim, arm):
    q = arm.state().joints_rad.copy()
    q[2] = np.radians(140.0)    # limit is 135 deg
    with pytest.raises(ArmError, match="outside the joint limits"):
        arm.move_joints(q, 0.2)
    # The controller refuses it too, when a client skips the check.
    assert arm._arm.rm_movej(np.degrees(q).tolist(), 20, 0, 0, 0) == 1
    assert not sim.moving


def test_tool_frame_and_straight_line_move(sim, arm):
    tool = default_probe_tool(0.16)
    arm.set_tool("probe", tool.T_flange_tool, payload_kg=0.4)
    assert sim.tool_name == "probe"
    assert np.allclose(sim.T_flange_tool(), tool.T_flange_tool, atol=1e-6)
    T0 = fk(RM65_6F, sim.joints_rad, tool.T_flange_tool)
    T1 = T0.copy()
    T1[:3, 3] += [0.03, 0.0, -0.04]
    samples = []

    def watch():
        while not done.is_set():
            samples.append(fk(RM65_6F, sim.joints_rad, tool.T_flange_tool)[:3, 3])
            time.sleep(0.01)
    done = threading.Event()
    t = threading.Thread(target=watch)
    t.start()
    try:
        arm.move_linear(T1, speed_frac=0.2)
    finally:
        done.set()
        t.join(timeout=2)
    rot, pos = pose_error(fk(RM65_6F, sim.joints_rad, tool.T_flange_tool), T1)
    assert pos < 0.1e-3 and rot < np.radians(0.05)
    d = (T1[:3, 3] - T0[:3, 3]) / np.linalg.norm(T1[:3, 3] - T0[:3, 3])
    off_line = [np.linalg.norm(np.cross(p - T0[:3, 3], d)) for p in samples]
    assert len(samples) >= 5 and max(off_line) < 0.5e-3


@pytest.mark.parametrize("fault", ["refuse", "silent", "drop", "delay", "stop_mid_move", "drop_mid_move"])
def test_every_fault_ends_stopped_with_a_clear_error(sim, arm, fault):
    q0 = arm.state().joints_rad
    q1 = q0 + np.radians([90.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    stops_before = sim.stops
    timer = None
    if fault == "refuse":
        sim.faults.refuse.add("movej")
        expect = "refused"
    elif fault == "silent":
        sim.faults.silent.add("movej")
        expect = "no reply"
    elif fault == "drop":
        sim.faults.drop_on.add("movej")
        expect = "no reply|connection"
    elif fault == "delay":
        # The ack comes after the SDK's timeout; the driver's stop is queued behind the late movej
        # on the same connection, so the controller stops right after it starts.
        sim.faults.delay_s, sim.faults.delay_on = 0.8, {"movej"}
        expect = "no reply"
    elif fault == "stop_mid_move":
        sim.faults.stop_after_s = 0.3
        expect = "short of its target"
    else:
        timer = threading.Timer(0.1, sim.drop_connections)
        timer.start()
        expect = "following the motion|connection|no reply"
    try:
        with pytest.raises(ArmError, match=expect) as info:
            arm.move_joints(q1, speed_frac=0.1)     # about 1.6 s: faults strike mid-move
    finally:
        if timer:
            timer.cancel()
    assert "(arm stopped)" in str(info.value)
    assert sim.stops > stops_before
    time.sleep(1.0 if fault == "delay" else 0.05)
    assert not sim.moving
    assert np.max(np.abs(sim.joints_rad - q1)) > np.radians(1.0)   # it never got there


def test_slow_replies_within_the_timeout_still_work(sim, arm):
    sim.faults.delay_s = 0.05
    q1 = arm.state().joints_rad + np.radians([5.0, 0, 0, 0, 0, 0])
    arm.move_joints(q1, 0.5)
    assert np.allclose(sim.joints_rad, q1, atol=np.radians(0.01))


def test_keyboard_interrupt_stops_the_arm(sim, arm):
    q1 = arm.state().joints_rad + np.radians([40.0, 0, 0, 0, 0, 0])
    calls = {"n": 0}
    poll = arm._arm.rm_get_arm_current_trajectory

    def interrupted_poll():   # Ctrl-C arrives while the driver follows the motion
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return poll()
    arm._arm.rm_get_arm_current_trajectory = interrupted_poll
    with pytest.raises(KeyboardInterrupt):
        arm.move_joints(q1, 0.2)
    assert sim.stops >= 1 and not sim.moving
    assert np.max(np.abs(sim.joints_rad - q1)) > np.radians(1.0)


def test_failed_connections_do_not_use_up_the_sdk():
    # A controller that answers the first connect query with silence fails every attempt; the SDK
    # holds only a few arm slots, and a failed attempt must give its slot back.
    with ArmSimulator(host="127.0.0.1", port=0) as mute:
        mute.faults.silent.add("get_arm_software_info")
        for _ in range(4):   # two attempts each: more than the SDK's slots
            with pytest.raises(ArmError, match="could not connect"):
                RealmanArm.connect(mute.uri, timeout_s=0.2, connect_timeout_s=0.2)
    with ArmSimulator(host="127.0.0.1", port=0) as ok, RealmanArm.connect(ok.uri, timeout_s=0.5) as a:
        assert np.allclose(a.state().joints_rad, ok.joints_rad, atol=np.radians(0.002))


def test_a_dropped_controller_does_not_break_the_next_connection():
    for _ in range(3):
        with ArmSimulator(host="127.0.0.1", port=0, time_scale=TIME_SCALE) as s:
            with RealmanArm.connect(s.uri, timeout_s=0.5) as a:
                s.faults.drop_on.add("movej")
                with pytest.raises(ArmError):
                    a.move_joints(a.state().joints_rad + np.radians([20.0, 0, 0, 0, 0, 0]), 0.5)
        with ArmSimulator(host="127.0.0.1", port=0) as s2, RealmanArm.connect(s2.uri, timeout_s=0.5) as b:
            assert b.state().error_codes == [0]


def test_driver_refuses_a_controller_with_other_kinematics():
    with ArmSimulator(model=RM65_B) as other:
        with pytest.raises(ArmError, match="DH table"):
            RealmanArm.connect(other.uri, model=RM65_6F, timeout_s=0.5)


def test_uri_is_strict_and_connection_goes_only_there(sim):
    for bad in ("192.168.1.18:8080", "realman://", "realman://host", "tcp://127.0.0.1:8080", "realman://a:99999"):
        with pytest.raises(ArmError, match="realman://HOST:PORT|out of range"):
            RealmanAddress.parse(bad)
    assert RealmanAddress.parse("realman://127.0.0.1:8080") == RealmanAddress("127.0.0.1", 8080)
    port = sim.port
    sim.stop()    # nothing listens there now: the driver must fail, not look elsewhere
    with pytest.raises(ArmError, match=f"127.0.0.1:{port}"):
        RealmanArm.connect(f"realman://127.0.0.1:{port}", timeout_s=0.3)


def test_raw_stop_works_without_the_sdk(sim):
    assert raw_stop(RealmanAddress("127.0.0.1", sim.port))
    assert sim.stops == 1
