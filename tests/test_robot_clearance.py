"""The batched clearance check against brute force: exact near the scene, lower bounds far away,
the right sign at mesh rims, and the batched descent check against the one-configuration one."""

import numpy as np
import pytest

from ugrt.datasets.phantom_body import box_mesh
from ugrt.robot.approach import clearance_at, plan_approach
from ugrt.robot.collision import capsule_segments, load_collision_model, point_segment_distance
from ugrt.robot.demo_scene import TorsoOnCouch
from ugrt.robot.ik import IKConfig, ProbeIK
from ugrt.robot.kinematics import RM65_6F, default_probe_tool
from ugrt.robot.scene import WATCH_M, Scene
from ugrt.robot.simulator import DEFAULT_HOME_RAD

BODY = TorsoOnCouch()
TOOL = default_probe_tool().T_flange_tool
CM = load_collision_model()
RADII = np.array([c.radius_m for c in CM.capsules])


def _configurations(scene: Scene, n: int, seed: int) -> np.ndarray:
    """(n,C,2,3) capsule axes of random arm configurations that bring some capsule near the scene
    (random ones are mostly far, which tests nothing)."""
    Q = RM65_6F.random_configurations(30 * n, np.random.default_rng(seed))
    segs = np.array([capsule_segments(RM65_6F, CM, q, TOOL) for q in Q])
    near = scene.quick_distances(segs).min(axis=1) < 0.08
    assert near.sum() >= n
    return segs[near][:n]


@pytest.fixture(scope="module")
def torso_points():
    phi, y = np.meshgrid(np.linspace(-np.pi, np.pi, 300), np.linspace(-0.15, 0.15, 101))
    return BODY.surface(phi.ravel(), y.ravel())


def test_cloud_clearances_are_exact_near_the_scene_and_lower_bounds_far(torso_points):
    P, _ = torso_points
    cloud = Scene.from_points(P)
    segs = _configurations(cloud, 40, seed=1)
    got = cloud.capsule_clearances(segs, RADII)                   # (B,C) in one batched call
    brute = np.array([[point_segment_distance(P, s[0], s[1]).min() for s in cfg] for cfg in segs]) - RADII
    near = brute < WATCH_M
    assert near.sum() > 40 and (~near).sum() > 40
    assert np.abs(got[near] - brute[near]).max() < 1e-12         # exact where it matters
    assert np.all(got[~near] <= brute[~near] + 1e-12)             # far: never more than the truth
    assert np.all(got[~near] > WATCH_M - 0.01)                    # ... and still clearly far
    # One configuration at a time gives the same numbers as the batch.
    assert np.array_equal(np.array([cloud.capsule_clearances(s, RADII) for s in segs[:5]]), got[:5])


def test_cloud_inside_test_uses_the_normals(torso_points):
    P, N = torso_points
    cloud = Scene.from_points(P, N)
    centre = np.array([BODY.centre_x_m, 0.0, BODY.axis_z_m])
    inside = np.array([[centre - [0, 0.05, 0], centre + [0, 0.05, 0]]])       # along the torso axis
    above = inside + [0.0, 0.0, BODY.half_depth_m + 0.06]
    c_in, c_above = cloud.capsule_clearances(np.concatenate([inside, above]), np.array([0.01, 0.01]))
    assert c_in < -BODY.half_depth_m + 0.005
    assert c_above == pytest.approx(0.05, abs=2e-3)


def test_mesh_clearances_match_dense_exact_sampling():
    scene = BODY.scene()
    segs = _configurations(scene, 30, seed=2).reshape(-1, 2, 3)
    r = np.tile(RADII, len(segs) // len(RADII))
    got = scene.capsule_clearances(segs, r)
    near = np.nonzero((got > 0) & (got < WATCH_M))[0]
    assert len(near) > 20
    for i in near:
        a, b = segs[i]
        X = a + np.linspace(0, 1, int(np.linalg.norm(b - a) / 2.5e-4) + 2)[:, None] * (b - a)
        _, signed = scene._closest(X)
        dense = signed.min() - r[i]                # every 0.25 mm: within ~1 um of the true minimum
        assert got[i] == pytest.approx(dense, abs=5e-6)


def _cube(centre, half):
    c = np.asarray(centre, float)
    return box_mesh(c - half, c + half)


def test_mesh_sign_is_right_next_to_edges_and_corners():
    # Points just off a face, within float32 resolution of the edge: Open3D may name the
    # neighbouring face, whose normal is perpendicular to the offset. They are outside.
    V, F = _cube(np.zeros(3), 0.1)
    scene = Scene.from_mesh(V, F, ik_voxel_m=0.01)
    rng = np.random.default_rng(3)
    d = 10.0 ** rng.uniform(-7, -4, 200)
    z = rng.uniform(-0.09, 0.09, 200)
    X = np.stack([0.1 - d, np.full(200, 0.13), z], axis=1)          # 30 mm above the +y face
    closest, signed = scene._closest(X)
    assert np.all(signed > 0)
    assert np.allclose(signed, 0.03, atol=1e-6)
    # Capsules: beside an edge (diagonal), over a corner, and through the box.
    segs = np.array([[[0.13, 0.13, -0.05], [0.13, 0.13, 0.05]],
                     [[0.12, 0.12, 0.12], [0.12, 0.12, 0.12]],
                     [[-0.05, 0.0, 0.0], [0.05, 0.0, 0.0]]])
    c = scene.capsule_clearances(segs, np.full(3, 0.01))
    assert c[0] == pytest.approx(0.03 * np.sqrt(2) - 0.01, abs=1e-6)
    assert c[1] == pytest.approx(0.02 * np.sqrt(3) - 0.01, abs=1e-6)
    assert c[2] < -0.05


def test_batched_descent_check_equals_one_configuration_at_a_time():
    scene = BODY.scene()
    ik = ProbeIK(RM65_6F, TOOL, CM, scene, IKConfig())
    p, n = BODY.surface(0.25, 0.03)
    r = ik.solve(p, n, DEFAULT_HOME_RAD)
    assert r.success
    app = plan_approach(ik, r.q, r.T_base_probe)
    assert app.ok and len(app.descent_q) == 16
    one_by_one = [clearance_at(ik, q) for q in app.descent_q[:-1]]     # the contact is excluded
    assert app.min_clearance_m == pytest.approx(min(one_by_one), abs=1e-12)
    # A margin above the descent's clearance makes it fail at the first step from the contact.
    ik.margin_m = app.min_clearance_m + 1e-4
    low = plan_approach(ik, r.q, r.T_base_probe)
    assert not low.ok and "comes within" in low.message
    k = len(low.descent_q)
    assert clearance_at(ik, low.q_approach) < ik.margin_m
    assert all(clearance_at(ik, q) >= ik.margin_m for q in app.descent_q[::-1][1:k])
