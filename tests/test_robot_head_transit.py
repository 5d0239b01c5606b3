"""The probe head on joint moves: excepted at the contact and on the straight descent, checked on
transits (QA: a movej took the tip within 1.7 mm of the skin while the plan said 22.8 mm)."""

import numpy as np

from ugrt.robot.approach import _body_path_clearance, joint_path_check, joint_path_clearance
from ugrt.robot.collision import load_collision_model
from ugrt.robot.ik import ProbeIK
from ugrt.robot.kinematics import RM65_6F, default_probe_tool, fk
from ugrt.robot.planner import PlannerConfig, _transit
from ugrt.robot.scene import Scene
from ugrt.robot.simulator import DEFAULT_HOME_RAD


def _setup():
    tool = default_probe_tool().T_flange_tool
    q_a = DEFAULT_HOME_RAD.copy()
    q_b = q_a + np.radians([40.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    q_mid = 0.5 * (q_a + q_b)
    T = fk(RM65_6F, q_mid, tool)
    # a small patch of "skin" 4 mm in front of the probe tip halfway along the move
    c = T[:3, 3] + 0.004 * T[:3, 2]
    u, v = np.meshgrid(np.linspace(-0.01, 0.01, 5), np.linspace(-0.01, 0.01, 5))
    P = c + u.reshape(-1, 1) * T[:3, 0] + v.reshape(-1, 1) * T[:3, 1]
    ik = ProbeIK(RM65_6F, tool, load_collision_model(), Scene.from_points(P))
    return ik, q_a, q_b


def test_transit_head_near_skin_is_caught():
    ik, q_a, q_b = _setup()
    n = 21
    Q = q_a + np.linspace(0, 1, n)[:, None] * (q_b - q_a)
    assert _body_path_clearance(ik, Q) > ik.margin_m + 0.02   # without the head: ample clearance
    chk = joint_path_check(ik, q_a, q_b)
    assert not chk.ok and abs(chk.head_m - 0.004) < 1e-4      # the face (in the tip plane) 4 mm from the patch
    assert joint_path_clearance(ik, q_a, q_b) < ik.margin_m   # the defect: this reported > 40 mm
    # no lifted waypoints, no sampled route: refused
    ways, c = _transit(ik, q_a, None, q_b, np.inf, q_a, PlannerConfig(lift_m=(), rrt_max_checks=0))
    assert ways is None and not c.ok
    # the sampled route goes around the patch, every line of it checked with the head
    ways, c = _transit(ik, q_a, None, q_b, np.inf, q_a, PlannerConfig(lift_m=()))
    assert ways is not None and len(ways) >= 2 and np.array_equal(ways[-1], q_b) and c.ok
    for p, q in zip([q_a] + ways[:-1], ways):
        assert joint_path_check(ik, p, q).ok


def test_head_exempt_near_approach_end_only_as_close_as_the_approach():
    ik, q_a, q_b = _setup()
    chk = joint_path_check(ik, q_a, q_b, end_b_m=0.0)
    assert not chk.ok                                         # mid-move the head is held to the margin
