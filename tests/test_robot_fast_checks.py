"""The plan step's shortcuts against the plain computations they replace: the voxel-hierarchy
cloud distances against brute force, the pruned quick transit bound, the joint descent check,
the all-at-once descent walk, the vectorised FK and capsule axes, and casadi loaded only for Ipopt."""

import subprocess
import sys
import types

import numpy as np
import pytest

from ugrt.robot.analytic_ik import ik_all
from ugrt.robot.approach import _descent_joints, plan_approach
from ugrt.robot.cloud_distance import CloudDistance
from ugrt.robot.collision import capsule_segments, load_collision_model, point_segment_distance
from ugrt.robot.demo_scene import TorsoOnCouch
from ugrt.robot.ik import IKConfig, ProbeIK
from ugrt.robot.kinematics import RM65_6F, _link_transform, default_probe_tool, link_frames
from ugrt.robot.scene import WATCH_M, Scene
from ugrt.robot.simulator import DEFAULT_HOME_RAD

BODY = TorsoOnCouch()
TOOL = default_probe_tool().T_flange_tool
CM = load_collision_model()
RADII = np.array([c.radius_m for c in CM.capsules])


@pytest.fixture(scope="module")
def cloud():
    """A torso-and-couch point cloud (no normals), as `ugrt localize` plans against."""
    rng = np.random.default_rng(5)
    P, _ = BODY.surface(rng.uniform(-np.pi, np.pi, 20000), rng.uniform(-0.15, 0.15, 20000))
    return Scene.from_points(P + rng.normal(0.0, 0.0005, P.shape))


@pytest.fixture(scope="module")
def ik(cloud):
    return ProbeIK(RM65_6F, TOOL, CM, cloud, IKConfig())


def _near_configurations(scene: Scene, n: int, seed: int) -> np.ndarray:
    Q = RM65_6F.random_configurations(40 * n, np.random.default_rng(seed))
    segs = np.array([capsule_segments(RM65_6F, CM, q, TOOL) for q in Q])
    near = scene.quick_distances(segs).min(axis=1) < 0.08
    assert near.sum() >= n
    return segs[near][:n]


def _brute(P: np.ndarray, segs: np.ndarray) -> np.ndarray:
    return np.array([point_segment_distance(P, s[0], s[1]).min() for s in segs.reshape(-1, 2, 3)])


def test_cloud_distance_is_exact_within_watch_and_a_lower_bound_beyond(cloud):
    P = cloud.points_base
    segs = _near_configurations(cloud, 30, seed=7).reshape(-1, 2, 3)
    rng = np.random.default_rng(8)
    # Add degenerate and touching segments: a point, and one through a cloud point.
    p = P[rng.integers(len(P))]
    segs = np.concatenate([segs, [[p + 0.03, p + 0.03], [p - 0.01, p + 0.01]]])
    watch = rng.uniform(0.0, 0.15, len(segs))
    got = CloudDistance(P).distances(segs[:, 0], segs[:, 1], watch)
    brute = _brute(P, segs)
    near = brute <= watch
    assert near.sum() > 40 and (~near).sum() > 40
    assert np.abs(got[near] - brute[near]).max() < 1e-12
    assert np.all(got[~near] <= brute[~near] + 1e-12) and np.all(got[~near] > watch[~near])
    assert got[-1] < 1e-12                                            # touching: zero


def test_grouped_cloud_distances_keep_each_groups_smallest_exact(cloud):
    P = cloud.points_base
    segs = _near_configurations(cloud, 24, seed=9)                   # (B,C,2,3)
    B, C = segs.shape[:2]
    r = np.tile(RADII, B)
    brute = _brute(P, segs) - r
    for group in (np.repeat(np.arange(B), C), np.zeros(B * C, np.int64)):
        flat = segs.reshape(-1, 2, 3)
        got = CloudDistance(P).distances(flat[:, 0], flat[:, 1], WATCH_M + r, r, group) - r
        assert np.all(got <= brute + 1e-12)                           # always a lower bound
        for g in np.unique(group):
            m = group == g
            if brute[m].min() < WATCH_M:
                assert abs(got[m].min() - brute[m].min()) < 1e-12     # the group's smallest: exact
                assert np.all(got[m] >= brute[m].min() - 1e-12)       # nothing undercuts it


def test_min_clearances_equal_the_per_capsule_check(cloud):
    segs = _near_configurations(cloud, 20, seed=10)
    per_capsule = cloud.capsule_clearances(segs, RADII).min(axis=1)
    per_config = cloud.min_clearances(segs, RADII)
    near = per_capsule < WATCH_M
    assert near.sum() > 5
    assert np.array_equal(per_config[near], per_capsule[near])
    joint = cloud.min_clearances(segs, RADII, joint=True)
    assert joint.min() == per_capsule.min()
    assert np.all(joint >= per_capsule.min()) and np.all(joint <= per_capsule + 1e-12)


def test_quick_min_clearance_equals_the_full_quick_distances(cloud, ik):
    rng = np.random.default_rng(12)
    Q = RM65_6F.random_configurations(600, rng)
    near = Q[cloud.quick_distances(ik.segments_batch(Q)).min(axis=1) < 0.1]
    checked = 0
    for _ in range(12):
        q_a, q_b = near[rng.choice(len(near), 2, replace=False)]     # joint lines that pass near the body
        Q = q_a + np.linspace(0.0, 1.0, rng.integers(2, 60))[:, None] * (q_b - q_a)
        segs = ik.segments_batch(Q)
        clr = cloud.quick_distances(segs) - RADII[None]
        want = (float(clr.min()), int(np.argmin(clr.min(axis=1))))
        assert cloud.quick_min_clearance(segs, RADII) == want
        checked += want[0] < 0.1
    assert checked >= 3                                               # some lines come near the body


def _walk(ik, q_contact, Q_all, valid_all, max_step):
    """The step-by-step descent walk (the reference for the all-at-once one)."""
    qs = [q_contact]
    for i in range(len(Q_all)):
        Q = Q_all[i] + 2 * np.pi * np.round((qs[-1] - Q_all[i]) / (2 * np.pi))
        jump = np.max(np.abs(Q - qs[-1]), axis=1) + np.where(valid_all[i], 0.0, np.inf)
        k = int(np.argmin(jump))
        if not np.isfinite(jump[k]) or jump[k] > max_step:
            return qs, (i, qs[-1], "the straight descent is not continuously reachable")
        if np.any(Q[k] < ik.lbx) or np.any(Q[k] > ik.ubx):
            return qs, (i, Q[k], "the straight descent leaves the joint-limit margins")
        qs.append(Q[k])
    return qs, None


def test_descent_walk_all_at_once_equals_step_by_step(ik):
    rng = np.random.default_rng(13)
    P, N = BODY.surface(rng.uniform(0.0, 0.6, 6), rng.uniform(-0.1, 0.1, 6))
    cases = 0
    for p, n in zip(P, N):
        res = ik.solve(p, n, DEFAULT_HOME_RAD)
        assert res.success
        heights = np.linspace(0.0, 0.03, 16)[1:]
        T_all = np.broadcast_to(res.T_base_probe, (15, 4, 4)).copy()
        T_all[:, :3, 3] -= heights[:, None] * res.T_base_probe[:3, 2]
        Q_all, valid = ik_all(RM65_6F, T_all @ ik.T_probe_flange)
        # As planned, with a joint step too small to continue, and with a joint limit in the way.
        band = np.where(np.arange(6) == 0, 1e-6, np.inf)              # joint 0 may not move
        tight = types.SimpleNamespace(lbx=res.q - band, ubx=res.q + band)
        for solver, step, fails in ((ik, np.radians(3.0), None), (ik, 1e-4, "continuously"),
                                    (tight, np.radians(3.0), "margins")):
            fast, slow = _descent_joints(solver, res.q, Q_all, valid, step), _walk(solver, res.q, Q_all, valid, step)
            assert (fails is None) == (fast[1] is None) and (fails is None or fails in fast[1][2])
            assert len(fast[0]) == len(slow[0]) and all(np.array_equal(a, b) for a, b in zip(fast[0], slow[0]))
            assert (fast[1] is None) == (slow[1] is None)
            if fast[1] is not None:
                assert fast[1][0] == slow[1][0] and fast[1][2] == slow[1][2] and np.array_equal(fast[1][1], slow[1][1])
            cases += 1
        app = plan_approach(ik, res.q, res.T_base_probe)
        assert app.ok and np.array_equal(app.descent_q[0], _walk(ik, res.q, Q_all, valid, np.radians(3.0))[0][-1])
    assert cases == 18


def test_link_frames_equal_the_chained_link_transforms():
    rng = np.random.default_rng(14)
    for n in (1, 3, 24, 200):
        Q = rng.uniform(-4.0, 4.0, (n, 6))
        ref = np.empty((n, 7, 4, 4))
        ref[:, 0] = np.eye(4)
        for i, row in enumerate(RM65_6F.dh):
            ref[:, i + 1] = ref[:, i] @ _link_transform(row, Q[:, i])
        assert np.array_equal(link_frames(RM65_6F, Q), ref)
        assert np.array_equal(link_frames(RM65_6F, Q[0]), ref[0])


def test_capsule_axes_of_many_configurations_equal_one_at_a_time(ik):
    Q = RM65_6F.random_configurations(10, np.random.default_rng(15))
    one = np.array([capsule_segments(RM65_6F, CM, q, TOOL) for q in Q])
    assert np.allclose(ik.segments_batch(Q), one, rtol=0.0, atol=1e-15)


def test_casadi_is_imported_and_the_nlp_built_only_when_ipopt_runs():
    code = """
import sys
import numpy as np
from ugrt.robot import ik as ikm
from ugrt.robot.collision import load_collision_model
from ugrt.robot.demo_scene import TorsoOnCouch
from ugrt.robot.kinematics import RM65_6F, default_probe_tool
from ugrt.robot.simulator import DEFAULT_HOME_RAD
body = TorsoOnCouch()
scene, tool, cm = body.scene(), default_probe_tool().T_flange_tool, load_collision_model()
p, n = body.surface(0.3, 0.0)
r = ikm.ProbeIK(RM65_6F, tool, cm, scene).solve(p, n, DEFAULT_HOME_RAD)
assert r.success and r.method == "closed-form", r.method
assert "casadi" not in sys.modules and not ikm._SOLVERS
a = ikm.ProbeIK(RM65_6F, tool, cm, scene, ikm.IKConfig(closed_form_first=False))
b = ikm.ProbeIK(RM65_6F, tool, cm, scene, ikm.IKConfig(closed_form_first=False))
assert a.solve(p, n, DEFAULT_HOME_RAD).method == "ipopt" and b.solve(p, n, DEFAULT_HOME_RAD).method == "ipopt"
assert "casadi" in sys.modules and len(ikm._SOLVERS) == 1 and a._solver is b._solver
print("ok")
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]
