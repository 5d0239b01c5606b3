"""casadi FK = numpy FK, closed-form IK branches, capsule geometry, scene distances."""

import casadi as ca
import numpy as np
import pytest

from ugrt.datasets.io import FormatError
from ugrt.robot.analytic_ik import ik_all
from ugrt.robot.collision import capsule_segments, capsule_segments_sx, load_collision_model, point_segment_distance
from ugrt.robot.demo_scene import TorsoOnCouch
from ugrt.robot.kinematics import RM65_6F, RM65_B, default_probe_tool, fk
from ugrt.robot.scene import Scene
from ugrt.robot.symbolic import fk_function


@pytest.mark.parametrize("model", [RM65_6F, RM65_B])
def test_casadi_fk_equals_numpy_fk(model):
    tool = default_probe_tool(0.14).T_flange_tool
    f = fk_function(model, tool)
    q = model.random_configurations(200, np.random.default_rng(5))
    T_np = fk(model, q, tool)
    T_ca = np.array([np.asarray(f(qi)) for qi in q])
    assert np.abs(T_ca - T_np).max() < 1e-12


def test_closed_form_ik_returns_the_original_among_8_valid_branches():
    q = RM65_6F.random_configurations(300, np.random.default_rng(6))
    Q, valid = ik_all(RM65_6F, fk(RM65_6F, q))
    assert valid.all()
    T_back = fk(RM65_6F, Q.reshape(-1, 6)).reshape(300, 8, 4, 4)
    assert np.abs(T_back - fk(RM65_6F, q)[:, None]).max() < 1e-9
    wrapped = (q + np.pi) % (2 * np.pi) - np.pi
    d = np.abs((Q - wrapped[:, None] + np.pi) % (2 * np.pi) - np.pi).max(axis=-1)
    assert np.all(d.min(axis=1) < 1e-8)


def test_closed_form_ik_flags_unreachable_poses():
    T = fk(RM65_6F, np.zeros(6))
    T[:3, 3] = [1.5, 0.0, 0.3]
    _, valid = ik_all(RM65_6F, T)
    assert not valid.any()


def test_capsules_from_the_packaged_file_and_both_forms_agree():
    cm = load_collision_model()
    assert {"link", "tool", "camera"} == {c.kind for c in cm.capsules}
    assert cm.margin_m == pytest.approx(0.02)
    tool = default_probe_tool().T_flange_tool
    q = RM65_6F.random_configurations(1, np.random.default_rng(7))[0]
    segs = capsule_segments(RM65_6F, cm, q, tool)
    qs = ca.SX.sym("q", 6)
    f = ca.Function("s", [qs], [ca.horzcat(*[ca.horzcat(a, b) for a, b in capsule_segments_sx(RM65_6F, cm, qs, tool)])])
    S = np.asarray(f(q)).T.reshape(-1, 2, 3)
    assert np.abs(S - segs).max() < 1e-12
    # The probe body ends where the file says: 70 mm above the tip, on the probe axis.
    T_probe = fk(RM65_6F, q, tool)
    i = cm.names().index("probe_body")
    assert np.allclose(segs[i, 1], T_probe[:3, 3] - 0.07 * T_probe[:3, 2], atol=1e-12)


def test_collision_file_errors_name_the_field(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("capsules:\n  - {name: x, kind: wing, frame: 2, a: [0,0,0], b: [0,0,1], radius: 0.1}\n")
    with pytest.raises(FormatError, match=r"capsules\[0\]\.kind"):
        load_collision_model(p)


def test_point_segment_distance():
    a, b = np.zeros(3), np.array([1.0, 0, 0])
    pts = np.array([[0.5, 1, 0], [-1, 0, 0], [2, 0, 2]])
    assert np.allclose(point_segment_distance(pts, a, b), [1.0, 1.0, np.sqrt(5)])


@pytest.fixture(scope="module")
def scene():
    return TorsoOnCouch().scene()


def test_mesh_scene_clearance_is_exact_and_signed(scene):
    body = TorsoOnCouch()
    top = np.array([body.centre_x_m, 0.0, body.axis_z_m + body.half_depth_m])
    # A horizontal capsule axis 50 mm above the top of the torso, radius 10 mm: 40 mm clearance.
    seg = np.array([[top + [-0.02, -0.05, 0.05], top + [-0.02, 0.05, 0.05]]])
    seg[0, :, 0] = body.centre_x_m
    c = scene.capsule_clearances(seg, np.array([0.01]))[0]
    assert c == pytest.approx(0.04, abs=3e-4)     # mesh facets: 256 around the torso
    inside = np.array([[top - [0, 0.05, 0.05], top + [0, 0.05, -0.05]]])
    assert scene.capsule_clearances(inside, np.array([0.01]))[0] < 0


def test_cloud_scene_agrees_with_mesh_scene(scene):
    body = TorsoOnCouch()
    phi, y = np.meshgrid(np.linspace(-np.pi, np.pi, 400), np.linspace(-0.15, 0.15, 151))
    P, N = body.surface(phi.ravel(), y.ravel())
    cloud = Scene.from_points(P, N)
    top = np.array([body.centre_x_m, 0.0, body.axis_z_m + body.half_depth_m])
    seg = np.array([[top + [0, -0.05, 0.06], top + [0, 0.05, 0.06]]])
    assert cloud.capsule_clearances(seg, np.array([0.01]))[0] == pytest.approx(
        scene.capsule_clearances(seg, np.array([0.01]))[0], abs=1e-3)
    assert not scene.quick_clearance(seg[None], np.array([0.07]))[0]
    assert scene.quick_clearance(seg[None], np.array([0.05]))[0]
