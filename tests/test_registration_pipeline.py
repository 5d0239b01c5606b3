"""The registration pipeline end to end on the synthetic world (a session folder with no truth next to it)."""

from __future__ import annotations

import dataclasses
import json
import shutil

import gtsam
import numpy as np
import pytest
from test_registration_world import A_M, B_M, L_M, T_FLANGE_CAM, make_ct, world_calibration, write_world_session

from ugrt.calib.result import write_calibration
from ugrt.datasets.session import read_session
from ugrt.registration.alignment import align_ct_to_scan
from ugrt.calib import keys as K
from ugrt.registration.joint import DepthModel, DepthPrior, DepthRays, numerical_check, surface_factor
from ugrt.registration.pipeline import RegistrationConfig, register_session
from ugrt.registration.result import read_registration, write_registration
from ugrt.robot.errors import NotConvergedError
from ugrt.robot.transforms import apply_T, make_T, pose_error, rot_x, rot_z


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    d = tmp_path_factory.mktemp("world")
    root, T_bct, _ = write_world_session(d / "made" / "session", n_views=4, frames=4, seed=1)
    # The pipeline sees only a copy of the session folder: nothing else is next to it.
    shutil.copytree(root, d / "copy" / "session")
    return read_session(d / "copy" / "session"), T_bct


@pytest.fixture(scope="module")
def result(world):
    s, _ = world
    return register_session(s, world_calibration())


def _tre_mm(T, T_ref, p_ct):
    return 1e3 * np.linalg.norm(apply_T(T, p_ct[None])[0] - apply_T(T_ref, p_ct[None])[0])


def test_registration_accuracy_and_quality(world, result):
    s, T_bct = world
    r = result
    assert r.converged and r.failure == ""
    tum = r.ct_model.tumour_centroid_ct
    assert _tre_mm(r.T_base_ct, T_bct, tum) < 0.6
    for t in r.ct_model.targets:
        assert _tre_mm(r.T_base_ct, T_bct, t.ct_m) < 0.8
    assert r.fitness > 0.95 and r.rmse_m < 1e-3 and r.overlap > 0.3
    # covariance: symmetric positive definite, sub-millimetre, and in the right ballpark of the error
    C = r.cov_T_base_ct
    assert np.allclose(C, C.T) and np.linalg.eigvalsh(C).min() > 0
    assert np.sqrt(np.diag(C)[3:]).max() < 1e-3
    assert set(r.timing_s) >= {"fuse", "stitch", "coarse", "joint", "total"}
    assert len(r.body_cloud_base) > 1000
    # surface normal at each skin target from the scan, against the CT's
    assert [t.name for t in r.target_normals] == [t.name for t in r.ct_model.targets]
    from test_registration_world import skin_point_normal
    from ugrt.registration.normals import angle_deg
    for t, (x, z) in zip(r.target_normals, [(0.0, 0.0), (-0.06, 0.05)]):
        n_true_base = T_bct[:3, :3] @ skin_point_normal(x, z)[1]
        # this small world samples the skin every ~5 mm (320x200 px, stride 2); on the phantom's
        # 848x480 scans the same estimate is within 1.5 deg of the analytic normal (bench notes)
        assert angle_deg(t.normal_base_scan, n_true_base)[0] < 4.0
        assert np.isfinite(t.angle_deg)


def test_joint_graph_beats_surface_icp_alone(world, result):
    _, T_bct = world
    tum = result.ct_model.tumour_centroid_ct
    assert _tre_mm(result.T_base_ct, T_bct, tum) <= _tre_mm(result.T_base_ct_icp, T_bct, tum) + 0.05


def test_the_covariance_is_the_one_its_reported_surface_sigma_gives(world):
    """The joint graph re-estimates the surface noise each round; the marginals must come from
    factors at the sigma it reports, not at an earlier round's."""
    s, _ = world
    # one round, from an a-priori sigma far off what the residuals at the ICP answer show
    one = RegistrationConfig(joint=dataclasses.replace(RegistrationConfig().joint, rounds=1, sigma_m=0.005))
    first = register_session(s, world_calibration(), one)
    assert first.joint.sigma_m < 0.5 * one.joint.sigma_m
    fixed = dataclasses.replace(one, joint=dataclasses.replace(one.joint, estimate_noise=False, sigma_m=first.joint.sigma_m))
    again = register_session(s, world_calibration(), fixed)
    sd, sd_again = np.sqrt(np.diag(first.cov_T_base_ct)), np.sqrt(np.diag(again.cov_T_base_ct))
    assert np.allclose(sd, sd_again, rtol=0.02), (sd, sd_again)


def _factor_case(rng):
    """Poses X = T_base_ct, Y = T_flange_cam, F = T_base_flange and 20 camera points, CT points, normals."""
    X = make_T(rot_z(0.3) @ rot_x(-1.2), [0.4, 0.1, 0.05])
    F = make_T(rot_x(2.5), [0.3, -0.1, 0.6])
    p = rng.normal(0, 0.1, (20, 3)) + [0, 0, 0.4]
    q = rng.normal(0, 0.1, (20, 3))
    n = rng.normal(size=(20, 3))
    return X, T_FLANGE_CAM, F, p, q, n / np.linalg.norm(n, axis=1, keepdims=True)


def test_surface_factor_jacobians_match_numerical():
    X, Y, F, p, q, n = _factor_case(np.random.default_rng(0))
    eX, eY, eF = numerical_check(X, Y, F, p, q, n)
    assert eX < 1e-5 and eY < 1e-5 and eF < 1e-5


def _numeric_whitened_jacobian(factor, values, eps=1e-7):
    """d whitened error / d (each key's local coordinates), by forward differences."""
    e0 = factor.whitenedError(values)
    blocks = []
    for key in factor.keys():
        try:
            x0, dim, pose = values.atPose3(key), 6, True
        except RuntimeError:
            x0, dim, pose = values.atVector(key), len(values.atVector(key)), False
        J = np.zeros((len(e0), dim))
        for k in range(dim):
            d = np.zeros(dim)
            d[k] = eps
            v = gtsam.Values(values)
            v.update(key, x0.compose(gtsam.Pose3.Expmap(d)) if pose else x0 + d)
            J[:, k] = (factor.whitenedError(v) - e0) / eps
        blocks.append(J)
    return np.hstack(blocks)


def test_depth_in_the_joint_graph_jacobians_match_numerical():
    # The surface factor with the depth correction an unknown, and the calibration's depth-given-
    # hand-eye prior: GTSAM's linearisation must agree with the errors' own differences.
    rng = np.random.default_rng(1)
    X, Y, F, p, q, n = _factor_case(rng)
    model = DepthModel(1.004, 0.0015, make_T(rot_z(0.01), [0.015, 0.0, 0.0]))
    rays = DepthRays.of(p, model)
    assert np.allclose(rays.points(p, np.array([1.004, 0.0015])), p)   # at (s0, o0) the points are as made
    prior = DepthPrior(np.array([1.004, 0.0015]), rng.normal(0, 0.01, (2, 6)), np.diag([1e-6, 1e-8]), Y)
    v = gtsam.Values()
    v.insert(K.T_BASE_CT, gtsam.Pose3(X))
    v.insert(K.T_FLANGE_CAM, gtsam.Pose3(Y @ make_T(rot_x(0.002), [1e-4, 0, 2e-4])))
    v.insert(K.T_BASE_FLANGE_VIEW(0), gtsam.Pose3(F))
    v.insert(K.DEPTH, np.array([1.002, 0.0011]))
    for factor in (surface_factor(F, p, q, n, 1e-3, None, key_flange=K.T_BASE_FLANGE_VIEW(0), depth=rays),
                   prior.factor()):
        A, _ = factor.linearize(v).jacobian()
        num = _numeric_whitened_jacobian(factor, v)
        assert np.abs(A - num).max() < 1e-4 * np.abs(A).max()


def test_flipped_start_is_refused_and_unknown_setup_recovered(world, result):
    s, T_bct = world
    body = result.body_cloud_base
    c = T_bct[:3, 3]
    flip = make_T(np.eye(3), c) @ make_T(rot_z(np.pi), [0, 0, 0]) @ make_T(np.eye(3), -c) @ T_bct
    a = align_ct_to_scan(body, result.ct_model, flip)
    ok = a.converged and _tre_mm(a.T_base_ct, T_bct, result.ct_model.tumour_centroid_ct) < 2.0
    assert not a.converged or ok     # never a silently wrong answer
    assert not a.converged           # a 180 deg start cannot be trusted: reported as failed
    with pytest.raises(NotConvergedError):
        a.raise_if_failed()
    # the default pipeline has no set-up start at all: it recovered the pose (fixture above)
    assert pose_error(result.T_base_ct, T_bct)[0] < np.radians(0.5)
    # and a 40 deg yaw + 60 mm set-up error is recovered from a given start
    off = make_T(np.eye(3), c) @ make_T(rot_z(np.radians(40)), [0.06, -0.04, 0.02]) @ make_T(np.eye(3), -c) @ T_bct
    b = align_ct_to_scan(body, result.ct_model, off)
    assert b.converged and _tre_mm(b.T_base_ct, T_bct, result.ct_model.tumour_centroid_ct) < 1.5


def test_a_scan_far_longer_than_the_ct_registers_from_a_given_start(world, result):
    # A re-scan in the same set-up whose views run 60 cm past the CT's end: the scan's centroid is
    # far from the CT's, and re-centring the start on it alone slid the CT 38 cm along the body,
    # where the plain cylinder fitted as well (reported converged).
    s, T_bct = world
    xs, zs = np.meshgrid(np.linspace(-0.12, 0.12, 120), np.linspace(L_M / 2 + 0.01, L_M / 2 + 0.6, 600))
    y = -B_M * np.sqrt(1 - (xs / A_M) ** 2)          # the same torso, beyond the CT's field of view
    beyond = apply_T(T_bct, np.column_stack([xs.ravel(), y.ravel(), zs.ravel()]))
    scan = np.vstack([result.body_cloud_base, beyond])
    a = align_ct_to_scan(scan, result.ct_model, T_bct)
    assert a.converged and _tre_mm(a.T_base_ct, T_bct, result.ct_model.tumour_centroid_ct) < 1.5


def test_wrong_ct_is_refused(world, tmp_path):
    s, _ = world
    root = tmp_path / "session"
    shutil.copytree(s.root, root)
    from ugrt.registration.ct_io import write_volume
    hu, _ = make_ct(a=0.125, b=0.085)      # another, slimmer body
    write_volume(root / "ct" / "ct.nii.gz", hu)
    (root / "ct" / "labels.nii.gz").unlink()
    with pytest.raises(NotConvergedError, match="fitness|RMSE|ambiguous|flipped"):
        register_session(read_session(root), world_calibration(), RegistrationConfig(head_base=(0.0, 1.0, 0.0)))


def test_registration_json_round_trip_and_cli(world, result, tmp_path):
    s, T_bct = world
    p = write_registration(tmp_path / "registration.json", result.to_record())
    doc = json.loads(p.read_text())
    assert doc["schema"] == "ugrt.registration/1"
    for k in ("T_base_ct", "cov_T_base_ct", "T_flange_cam", "fitness", "rmse_m", "overlap", "converged", "timing_s"):
        assert k in doc
    back = read_registration(p)
    np.testing.assert_allclose(back.T_base_ct, result.T_base_ct)
    np.testing.assert_allclose(back.cov_T_base_ct, result.cov_T_base_ct)
    doc["converged"] = "yes"
    (tmp_path / "bad.json").write_text(json.dumps(doc))
    from ugrt.datasets.io import FormatError
    with pytest.raises(FormatError, match="converged"):
        read_registration(tmp_path / "bad.json")

    from typer.testing import CliRunner

    from ugrt.localize.cli import app
    write_calibration(tmp_path / "calibration.json", world_calibration())
    out = tmp_path / "reg_cli.json"
    r = CliRunner().invoke(app, ["register", str(s.root), "--calibration", str(tmp_path / "calibration.json"),
                                 "-o", str(out), "--head", "+y"])
    assert r.exit_code == 0, r.output
    rec = read_registration(out)
    assert rec.converged and pose_error(rec.T_base_ct, T_bct)[1] < 1e-3


def test_paper_pipeline_runs_on_the_same_session(world):
    s, T_bct = world
    cfg = dataclasses.replace(RegistrationConfig.paper(), raise_on_failure=False, head_base=(0.0, 1.0, 0.0))
    two = dataclasses.replace(s, views=s.views[1:3])   # pairwise FPFH stitching is slow: two views
    r = register_session(two, world_calibration(), cfg)
    assert r.joint is None and np.isfinite(r.fitness)
    assert pose_error(r.T_base_ct, T_bct)[1] < 0.02


def test_the_held_calibration_pipeline_covariance_holds_the_truth_and_the_hand_eye(world):
    """`--no-joint` holds the hand-eye and the readings: their errors must be in its covariance,
    which then holds the true pose; a looser hand-eye widens it."""
    s, T_bct = world
    cfg = dataclasses.replace(RegistrationConfig(), use_joint=False, head_base=(0.0, 1.0, 0.0))
    r = register_session(s, world_calibration(), cfg)
    assert r.joint is None and r.converged
    xi = gtsam.Pose3.Logmap(gtsam.Pose3(r.T_base_ct).between(gtsam.Pose3(T_bct)))
    assert xi @ np.linalg.solve(r.cov_T_base_ct, xi) < 22.46   # chi2(6) at 99.9 %
    loose = register_session(s, world_calibration(cov_scale=100.0), cfg)
    assert np.trace(loose.cov_T_base_ct[3:, 3:]) > 4 * np.trace(r.cov_T_base_ct[3:, 3:])


def test_a_view_whose_arm_reading_disagrees_with_its_surface_is_named(world, result, tmp_path):
    s, _ = world
    assert result.joint.view_checks and not any(c.flagged for c in result.joint.view_checks)
    assert not [w for w in result.warnings if "arm reading" in w]
    root = tmp_path / "session"
    shutil.copytree(s.root, root)
    lines = (root / "scan" / "views.jsonl").read_text().splitlines()
    v = json.loads(lines[2])
    v["T_base_flange"] = (np.array(v["T_base_flange"]) @ make_T(rot_x(np.deg2rad(0.3)), [0, 0, 0])).tolist()
    v.pop("joints_rad", None)
    lines[2] = json.dumps(v)
    (root / "scan" / "views.jsonl").write_text("\n".join(lines) + "\n")
    bad = register_session(read_session(root), world_calibration())
    # with 4 views the one bad reading pulls the others past their limits too: it is named first
    named = [w for w in bad.warnings if "arm reading" in w]
    assert len(named) == 1 and named[0].startswith(f"view {v['id']}:"), bad.warnings
    worst = max(bad.joint.view_checks, key=lambda c: c.statistic / c.limit)
    assert worst.id == 2 and worst.flagged
    doc = json.loads(write_registration(tmp_path / "registration.json", bad.to_record()).read_text())
    rows = doc["joint"]["view_arm_test"]
    assert [r["index"] for r in rows] == [0, 1, 2, 3] and rows[2]["statistic"] > rows[2]["limit"]
