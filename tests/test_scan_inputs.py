"""Scan, calibration and truth inputs a review found absorbed or mishandled: each is refused (or
warned about) naming the file and field, and a refused import leaves no session behind.

Reuses the small recording of test_capture.py, the minimal sessions of test_input_checks.py and
the session-scoped phantom of test_localize_pipeline.py (built once when both modules run).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from ugrt.calib.result import Calibration, read_calibration, write_calibration
from ugrt.datasets.io import FormatError
from ugrt.datasets.session import read_session, write_depth_png, write_png
from ugrt.robot.errors import DegenerateError
from ugrt.robot.kinematics import RM65_6F, fk

from cli_runner import run_ugrt   # tests/cli_runner.py
from test_capture import scan_recording, source  # noqa: F401  (fixtures: a small session and its recording)
from test_input_checks import Q, _session, _stream
from test_localize_pipeline import World, world  # noqa: F401  (fixture: the small phantom, calibrated, localised)


def _snapshot(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _calibration(intrinsics, **kw) -> Calibration:
    return Calibration(mount=kw.pop("mount", "eye-in-hand"), method="graph", T_flange_cam=np.eye(4),
                       cov_T_flange_cam=None, T_base_board=None, intrinsics=copy.deepcopy(intrinsics),
                       depth_measured=kw.pop("depth_measured", True), **kw)


# ---- 1, 11: scan import sidecars --------------------------------------------------------------

def _sidecar(src: Path, dst: Path, edit) -> Path:
    rows = [json.loads(r) for r in src.read_text().splitlines()]
    edit(rows)
    dst.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return dst


def _within_limits_but_far(rows):
    q = np.array(rows[1]["joints_rad"])
    q[1] = np.radians(140.0)   # joint 2 is limited to +-130 deg
    rows[1]["joints_rad"], rows[1]["T_base_flange"] = q.tolist(), fk(RM65_6F, q).tolist()


BAD_SIDECARS = {
    "duplicate id": (lambda rows: rows[1].update(id=0), "duplicate id 0"),
    "degrees": (lambda rows: rows[1].update(joints_rad=np.degrees(rows[1]["joints_rad"]).tolist()), "degrees"),
    "joints of another view": (lambda rows: rows[1].update(joints_rad=rows[2]["joints_rad"]), "forward kinematics"),
    "fractional id": (lambda rows: rows[1].update(id=1.5), "whole number"),
    "fractional frames": (lambda rows: rows[1].update(frames=2.5), "whole number"),
    "outside the joint limits": (_within_limits_but_far, "joint limits"),
}


@pytest.mark.parametrize("kind", list(BAD_SIDECARS))
def test_import_refuses_a_bad_sidecar_and_writes_nothing(kind, source, scan_recording, tmp_path):  # noqa: F811
    from ugrt.localize.recording import import_recording, poses_path_for

    edit, match = BAD_SIDECARS[kind]
    bad = _sidecar(poses_path_for(scan_recording), tmp_path / "bad.poses.jsonl", edit)
    with pytest.raises(FormatError, match=match) as e:
        import_recording(scan_recording, tmp_path / "new", poses=bad)
    assert e.value.path == bad
    assert not (tmp_path / "new").exists() and not list(tmp_path.glob(".new*"))
    # an existing calibration session is left exactly as it was
    cal = tmp_path / "cal"
    shutil.copytree(source.root, cal, ignore=shutil.ignore_patterns("scan"))
    before = _snapshot(cal)
    with pytest.raises(FormatError, match=match):
        import_recording(scan_recording, cal, poses=bad)
    assert _snapshot(cal) == before


def test_import_whose_read_back_fails_is_undone(source, scan_recording, tmp_path):  # noqa: F811
    from ugrt.localize.recording import import_recording

    cal = tmp_path / "cal"
    shutil.copytree(source.root, cal, ignore=shutil.ignore_patterns("scan"))
    st = cal / "calib" / "stations.jsonl"
    rows = st.read_text().splitlines()
    st.write_text(rows[0] + "\n" + rows[0] + "\n")   # the session itself is broken: a duplicate station
    before = _snapshot(cal)
    with pytest.raises(FormatError, match="duplicate id") as e:
        import_recording(scan_recording, cal)
    assert e.value.path == st
    assert _snapshot(cal) == before and not (cal / "scan").exists()


def test_cli_import_of_a_duplicate_id_exits_2_without_traceback(scan_recording, monkeypatch, capsys,  # noqa: F811
                                                              tmp_path):
    from ugrt.localize.recording import poses_path_for

    bad = _sidecar(poses_path_for(scan_recording), tmp_path / "dup.jsonl", BAD_SIDECARS["duplicate id"][0])
    code, _, err = run_ugrt(monkeypatch, capsys, "scan", "import", scan_recording, tmp_path / "imp", "--poses", bad)
    assert code == 2 and "Traceback" not in err and "dup.jsonl" in err and "duplicate id" in err
    assert not (tmp_path / "imp").exists()


# ---- 2: the calibration's intrinsics against the session's -------------------------------------

def _scaled(intr, **factors):
    out = copy.deepcopy(intr)
    for k, f in factors.items():
        setattr(out.color, k, getattr(out.color, k) * f)
    return out


def test_calibration_intrinsics_must_be_the_sessions(tmp_path):
    from ugrt.registration.intrinsics_check import calibration_intrinsics

    s = read_session(_session(tmp_path / "s", {"color": _stream(848, 480, fx=606.0, fy=605.0, cx=424.0, cy=240.0),
                                               "depth": _stream(848, 480, fx=606.0, fy=605.0, cx=424.0, cy=240.0),
                                               "aligned": True}))
    ok = _calibration(s.intrinsics)
    assert calibration_intrinsics(ok, s) is ok.intrinsics
    # not refined: anything but float noise is another camera (x1.03: 1.4 mm tumour error, "converged")
    for factors in ({"fx": 1.03, "fy": 1.03}, {"fx": 1.004}, {"cy": 1.01}):
        cal = _calibration(_scaled(s.intrinsics, **factors))
        cal.path = tmp_path / "cal.json"
        with pytest.raises(FormatError, match="intrinsics.json says") as e:
            calibration_intrinsics(cal, s)
        assert e.value.path == cal.path and e.value.field.startswith("intrinsics.color.")
    # refined by the graph: the calibration's own are used, within what a refinement moves
    refined = _calibration(_scaled(s.intrinsics, fx=1.004, fy=0.996, cx=1.003), intrinsics_refined=True)
    assert calibration_intrinsics(refined, s).color.fx == pytest.approx(606.0 * 1.004)
    for factors, field in (({"fx": 1.03}, "fx"), ({"cx": 1.07}, "cx")):
        cal = _calibration(_scaled(s.intrinsics, **factors), intrinsics_refined=True)
        with pytest.raises(FormatError, match="more than a refinement") as e:
            calibration_intrinsics(cal, s)
        assert e.value.field == f"intrinsics.color.{field}"
    # size, alignment, extrinsics and distortion of another camera
    other = copy.deepcopy(s.intrinsics)
    other.color.width = 640
    with pytest.raises(FormatError, match="640x480, but .*848x480"):
        calibration_intrinsics(_calibration(other), s)
    other = copy.deepcopy(s.intrinsics)
    other.aligned = False
    with pytest.raises(FormatError, match="aligned"):
        calibration_intrinsics(_calibration(other), s)
    other = copy.deepcopy(s.intrinsics)
    other.T_color_depth = np.eye(4)
    other.T_color_depth[0, 3] = 0.015
    with pytest.raises(FormatError, match="15.000 mm"):
        calibration_intrinsics(_calibration(other), s)
    other = copy.deepcopy(s.intrinsics)
    other.color.coeffs = np.array([0.1, 0, 0, 0, 0])
    with pytest.raises(FormatError, match="distortion"):
        calibration_intrinsics(_calibration(other, intrinsics_refined=True), s)


def test_cli_localize_refuses_another_cameras_calibration_up_front(world: World, tmp_path,  # noqa: F811
                                                                   monkeypatch, capsys):
    import ugrt.localize.pipeline as pipeline

    d = json.loads(world.calibration_path.read_text())
    for stream in ("color", "depth"):
        d["intrinsics"][stream]["fx"] *= 1.03
        d["intrinsics"][stream]["fy"] *= 1.03
    d["intrinsics_refined"] = False
    cal = tmp_path / "cal103.json"
    cal.write_text(json.dumps(d))
    monkeypatch.setattr(pipeline, "localize_session", _must_not_run)
    code, _, err = run_ugrt(monkeypatch, capsys, "localize", world.session_dir, "-c", cal, "-o", tmp_path / "p.json")
    assert code == 2 and "cal103.json" in err and "intrinsics.color.fx" in err
    assert str(world.session_dir / "camera" / "intrinsics.json") in err and "Traceback" not in err


def _must_not_run(*a, **k):
    raise AssertionError("the run started before the input was refused")


# ---- 3, 8: depth images against the intrinsics, errors naming view and file -------------------

def _depth_session(root: Path, depth_m: np.ndarray, size=(848, 480), units=0.0001) -> Path:
    w, h = size
    _session(root, {"color": _stream(w, h, fx=424.0, fy=424.0), "depth": _stream(w, h, fx=424.0, fy=424.0),
                    "aligned": True})
    info = json.loads((root / "session.json").read_text())
    info["depth_units_m"] = units
    (root / "session.json").write_text(json.dumps(info))
    write_png(root / "scan/000/color_00.png", np.zeros((depth_m.shape[0], depth_m.shape[1], 3), np.uint8))
    write_depth_png(root / "scan/000/depth_00.png", depth_m, units)
    return root


def test_depth_one_pixel_smaller_than_the_intrinsics_is_refused(tmp_path):
    from ugrt.registration.pipeline import RegistrationConfig, view_clouds
    from ugrt.registration.rgbd import depth_to_cloud, fuse_depth_files

    s = read_session(_depth_session(tmp_path / "s", np.full((479, 847), 0.4, np.float32)))
    with pytest.raises(FormatError, match="847x479, .* say 848x480") as e:
        view_clouds(s, _calibration(s.intrinsics), RegistrationConfig())   # every 2nd pixel: both 424x240
    assert e.value.path == s.path("scan/000/depth_00.png") and "scan view 0" in str(e.value)
    with pytest.raises(FormatError, match="847x479"):
        fuse_depth_files([s.path("scan/000/depth_00.png")], 1e-4, "weighted", 2, 848.0, (848, 480))
    with pytest.raises(DegenerateError, match="depth image is 847x479 but the intrinsics say 848x480"):
        depth_to_cloud(np.full((240, 424), 0.4), s.intrinsics.color, stride=2, sampled=True, image_size=(847, 479))
    # a sampled array of the wrong size says it is a sample, and what image it comes from
    with pytest.raises(DegenerateError, match="sampled every 2 pixels is 400x240 .*about 800x480"):
        depth_to_cloud(np.full((240, 400), 0.4), s.intrinsics.color, stride=2, sampled=True)


def test_depth_outside_the_working_range_names_view_file_and_units(tmp_path):
    from ugrt.registration.pipeline import RegistrationConfig, view_clouds

    # depth written in 1 mm counts while session.json says 0.1 mm: everything reads at 0.04 m
    root = _depth_session(tmp_path / "s", np.full((480, 848), 4.0, np.float32), units=0.001)
    info = json.loads((root / "session.json").read_text())
    info["depth_units_m"] = 0.00001
    (root / "session.json").write_text(json.dumps(info))
    s = read_session(root)
    with pytest.raises(DegenerateError) as e:
        view_clouds(s, _calibration(s.intrinsics), RegistrationConfig())
    msg = str(e.value)
    assert "scan view 0" in msg and str(s.path("scan/000/depth_00.png")) in msg and "working range" in msg
    assert "depth_units_m" in msg and str(root / "session.json") in msg


@pytest.mark.parametrize("aligned", [True, False], ids=["aligned", "depth-grid"])
def test_view_clouds_are_in_the_colour_frame(tmp_path, aligned):
    """`cam` is the colour camera's frame (the hand-eye's). Depth aligned to the colour grid is in it
    already, whatever T_color_depth says; depth on the depth camera's own grid is mapped into it by
    T_color_depth (the D435i's colour camera sits ~15 mm beside its depth camera)."""
    from ugrt.registration.pipeline import RegistrationConfig, view_clouds
    from ugrt.robot.transforms import make_T, rot_y

    w, h, z = 848, 480, 0.4
    T_color_depth = make_T(rot_y(np.radians(0.5)), [0.015, -0.0002, 0.0004])
    root = _depth_session(tmp_path / "s", np.full((h, w), z, np.float32))
    doc = json.loads((root / "camera" / "intrinsics.json").read_text())
    doc["T_color_depth"], doc["aligned"] = T_color_depth.tolist(), aligned
    (root / "camera" / "intrinsics.json").write_text(json.dumps(doc))
    s = read_session(root)
    (cloud,) = view_clouds(s, _calibration(s.intrinsics), RegistrationConfig())
    # the plane z = 0.4 m of the camera whose pixel grid the depth is on, in the colour frame
    T = np.eye(4) if aligned else T_color_depth
    n, d = T[:3, 2], T[:3, 2] @ T[:3, 3] + z
    np.testing.assert_allclose(cloud.points @ n, d, rtol=0, atol=1e-6)
    assert len(cloud) > 1000


# ---- 4: evaluation against another session's truth ---------------------------------------------

def test_evaluation_refuses_the_truth_of_another_session(world: World, tmp_path, monkeypatch, capsys):  # noqa: F811
    from ugrt.datasets.truth import write_truth
    from ugrt.localize.evaluate import EvalConfig, check_truth_of_session, evaluate_session

    check_truth_of_session(world.session, world.truth)   # its own truth: within the encoder noise
    moved = [T.copy() for T in world.truth.views_T_base_flange]
    moved[2][:3, 3] += [0.03, -0.01, 0.0]
    other = dataclasses.replace(world.truth, views_T_base_flange=moved, path=tmp_path / "other/truth.json")
    with pytest.raises(FormatError, match="not of the session") as e:
        evaluate_session(world.session, other, world.calibration, EvalConfig(n_repeat=1), full=world.loc)
    assert e.value.field == "views_T_base_flange[2]" and str(world.session_dir / "scan" / "views.jsonl") in str(e.value)
    fewer = dataclasses.replace(world.truth, stations_T_base_flange=world.truth.stations_T_base_flange[:-1])
    with pytest.raises(FormatError, match="stations"):
        check_truth_of_session(world.session, fewer)
    # the command refuses it before solving the calibration
    import ugrt.calib.pipeline as calib_pipeline

    write_truth(tmp_path / "other", other)
    monkeypatch.setattr(calib_pipeline, "calibrate_session", _must_not_run)
    code, _, err = run_ugrt(monkeypatch, capsys, "evaluate", world.session_dir, "--truth", tmp_path / "other",
                            "-o", tmp_path / "ev")
    assert code == 2 and "truth.json" in err and "not of the session" in err and not (tmp_path / "ev").exists()


# ---- 5, 6: optional calibration.json fields ---------------------------------------------------

@pytest.fixture
def cal_json(tmp_path) -> Path:
    s = read_session(_session(tmp_path / "s"))
    cal = _calibration(s.intrinsics, extra={"noise": {"flange_sigma_scale": 1.1}, "depth_sigma": {"scale": 1e-4},
                                            "depth_cov_given_hand_eye": [[1e-8, 0.0], [0.0, 4e-9]],
                                            "depth_sensitivity_hand_eye": np.zeros((2, 6)).tolist()})
    cal.cov_T_flange_cam = np.eye(6) * 1e-8
    return write_calibration(tmp_path / "calibration.json", cal)


BAD_FIELDS = [
    ("depth", [1, 0], "depth"), ("depth", "1.0", "depth"), ("residuals", "bad", "residuals"),
    ("residuals", {"rms_px": "abc"}, "residuals.rms_px"), ("stations_used", 5, "stations_used"),
    ("stations_used", [0, 1.5], "stations_used[1]"), ("residuals", {"per_station": 5}, "residuals.per_station"),
    ("noise", "x", "noise"), ("noise", {"flange_sigma_scale": "x"}, "noise.flange_sigma_scale"),
    ("depth_cov_given_hand_eye", "x", "depth_cov_given_hand_eye"),
    ("depth_cov_given_hand_eye", [[1e-8, 0.0], [0.0]], "depth_cov_given_hand_eye"),
    ("depth_cov_given_hand_eye", [[-1e-8, 0.0], [0.0, 1e-8]], "depth_cov_given_hand_eye"),
    ("depth_cov_given_hand_eye", [[1e-8, None], [None, 1e-8]], "depth_cov_given_hand_eye"),
    ("depth_cov_given_hand_eye", [[1e-8, 5e-9], [0.0, 1e-8]], "depth_cov_given_hand_eye"),
    ("depth_sensitivity_hand_eye", [[0.0] * 6], "depth_sensitivity_hand_eye"),
    ("depth_sigma", "x", "depth_sigma"), ("depth_sigma", {"scale": "x"}, "depth_sigma.scale"),
    ("intrinsics_refined", "false", "intrinsics_refined"),
]


@pytest.mark.parametrize("key,value,field", BAD_FIELDS, ids=[f"{k}={v!r}" for k, v, _ in BAD_FIELDS])
def test_optional_calibration_fields_are_checked_when_read(cal_json, key, value, field):
    assert read_calibration(cal_json).noise.flange_sigma_scale == 1.1   # as written, it reads
    d = json.loads(cal_json.read_text())
    d[key] = value
    cal_json.write_text(json.dumps(d))
    with pytest.raises(FormatError) as e:
        read_calibration(cal_json)
    assert e.value.path == cal_json and e.value.field == field


def test_a_semi_definite_depth_covariance_is_taken(cal_json):
    from ugrt.registration.joint import DepthPrior

    d = json.loads(cal_json.read_text())
    d["depth_cov_given_hand_eye"] = [[1e-8, 0.0], [0.0, 0.0]]   # the offset unmeasured
    cal_json.write_text(json.dumps(d))
    prior = DepthPrior.from_calibration(read_calibration(cal_json))
    assert np.all(np.isfinite(prior.factor().noiseModel().R()))   # not an infinite information


def test_missing_hand_eye_covariance_is_warned_about(world: World):  # noqa: F811
    from ugrt.localize.pipeline import LocalizeConfig, localize_session

    cal = read_calibration(world.calibration_path)
    cal.cov_T_flange_cam = None
    loc = localize_session(world.session, cal, LocalizeConfig(), ct_model=world.loc.registration.ct_model)
    said = [w for w in loc.warnings if "cov_T_flange_cam" in w]
    assert len(said) == 1 and str(world.calibration_path) in said[0] and "assumes" in said[0]
    assert not [w for w in world.loc.warnings if "cov_T_flange_cam" in w]   # a calibration with one: no warning


# ---- 7: mount -------------------------------------------------------------------------------

def test_calibration_of_another_mount_is_refused_naming_both_files(tmp_path):
    from ugrt.registration.pipeline import register_session

    s = read_session(_session(tmp_path / "s"))
    cal = _calibration(s.intrinsics, mount="eye-to-hand")
    cal.T_flange_cam, cal.T_base_cam, cal.path = None, np.eye(4), tmp_path / "cal.json"
    with pytest.raises(FormatError, match="eye-to-hand.*session.json says 'eye-in-hand'") as e:
        register_session(s, cal)
    assert e.value.path == cal.path and e.value.field == "mount" and str(s.root / "session.json") in str(e.value)
    s.info.mount = "eye-to-hand"   # both eye-to-hand: registration solves eye-in-hand only, and says whose file
    with pytest.raises(DegenerateError, match="cal.json: registration needs an eye-in-hand"):
        register_session(s, cal)


# ---- 9: duplicate views -----------------------------------------------------------------------

def _with_views(world: World, dst: Path, edit) -> Path:
    shutil.copytree(world.session_dir, dst)
    vp = dst / "scan" / "views.jsonl"
    rows = [json.loads(r) for r in vp.read_text().splitlines()]
    edit(dst, rows)
    vp.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return dst


def test_duplicate_views_are_refused_or_warned_about(world: World, tmp_path):  # noqa: F811
    from ugrt.registration.pipeline import check_duplicate_views, register_session

    def listed_twice(root, rows):
        rows.append({**rows[0], "id": 9})

    s = read_session(_with_views(world, tmp_path / "twice", listed_twice))
    with pytest.raises(DegenerateError, match="scan views 0 and 9 hold identical depth images"):
        register_session(s, world.calibration, ct_model=world.loc.registration.ct_model)

    def copied(root, rows):   # the same bytes under other names
        shutil.copytree(root / "scan" / "000", root / "scan" / "009")
        rows.append({**rows[0], "id": 9, "frames": [{k: v.replace("scan/000/", "scan/009/") if isinstance(v, str) else v
                                                    for k, v in f.items()} for f in rows[0]["frames"]]})

    with pytest.raises(DegenerateError, match="scan views 0 and 9"):
        check_duplicate_views(read_session(_with_views(world, tmp_path / "copied", copied)))

    def same_pose(root, rows):   # view 1's images, reported at view 0's pose
        rows[1].update(joints_rad=rows[0]["joints_rad"], T_base_flange=rows[0]["T_base_flange"])

    warned = check_duplicate_views(read_session(_with_views(world, tmp_path / "pose", same_pose)))
    assert len(warned) == 1 and "scan views 0 and 1 report the identical arm pose" in warned[0]
    assert check_duplicate_views(world.session) == []


# ---- 10: joint plans --------------------------------------------------------------------------

def test_non_numeric_joint_plan_names_file_line_and_field(tmp_path):
    from ugrt.localize.capture import read_joint_plan

    plan = tmp_path / "plan.jsonl"
    plan.write_text(json.dumps({"joints_rad": list(Q)}) + "\n\n" + json.dumps({"joints_rad": ["a"] * 6}) + "\n")
    with pytest.raises(FormatError, match="expected a list of numbers") as e:
        read_joint_plan(plan)
    assert e.value.path == plan and e.value.field == "line 3.joints_rad"
    lst = tmp_path / "plan.json"
    lst.write_text(json.dumps([list(Q), [0.1, None, 0, 0, 0, 0]]))
    with pytest.raises(FormatError) as e:
        read_joint_plan(lst)
    assert e.value.field == "[1]"


# ---- 12: refused up front; phantom check of empty depth --------------------------------------

def test_cli_localize_refuses_output_folder_and_missing_targets_before_the_run(world: World, tmp_path,  # noqa: F811
                                                                               monkeypatch, capsys):
    import ugrt.localize.pipeline as pipeline

    monkeypatch.setattr(pipeline, "localize_session", _must_not_run)
    (tmp_path / "adir").mkdir()
    code, _, err = run_ugrt(monkeypatch, capsys, "localize", world.session_dir, "-c", world.calibration_path,
                            "-o", tmp_path / "adir")
    assert code == 2 and "adir" in err and "is a directory" in err
    code, _, err = run_ugrt(monkeypatch, capsys, "localize", world.session_dir, "-c", world.calibration_path,
                            "--targets", tmp_path / "missing.mrk.json", "-o", tmp_path / "p.json")
    assert code == 2 and "missing.mrk.json" in err and "not found" in err


def test_localize_session_reads_the_targets_before_registering(world: World, tmp_path, monkeypatch):  # noqa: F811
    import ugrt.localize.pipeline as pipeline

    monkeypatch.setattr(pipeline, "register_session", _must_not_run)
    with pytest.raises(FormatError, match="not found"):
        pipeline.localize_session(world.session, world.calibration, targets_path=tmp_path / "missing.mrk.json")


def test_phantom_check_reports_a_scan_without_depth(tmp_path):
    from ugrt.datasets.session_check import check_session

    root = _depth_session(tmp_path / "s", np.zeros((48, 64), np.float32), size=(64, 48))
    with pytest.raises(FormatError, match="all zeros") as e:
        check_session(root)
    assert e.value.path == root / "scan" / "000" / "depth_00.png"


def test_cli_register_refuses_an_output_folder_before_the_run(tmp_path, monkeypatch, capsys):
    """-o naming a folder is refused before the registration runs (no session or calibration is
    even read: these paths do not exist)."""
    from cli_runner import run_ugrt
    (tmp_path / "out").mkdir()
    code, out, err = run_ugrt(monkeypatch, capsys, "register", tmp_path / "none", "-c", tmp_path / "none.json",
                              "-o", tmp_path / "out")
    assert code == 2 and "is a directory" in err and "Traceback" not in err


def test_phantom_check_says_when_some_depth_images_are_empty(tmp_path, monkeypatch, capsys):
    """A burst with a frame of no depth is usable (fusion takes the others), but not a plain "ok"."""
    import ugrt.datasets.session_check as pc
    from cli_runner import run_ugrt
    monkeypatch.setattr(pc, "check_session", lambda root: {"views": 1, "empty depth images": "1: scan/000/depth_01.png"})
    code, out, _ = run_ugrt(monkeypatch, capsys, "phantom", "check", tmp_path)
    assert code == 0 and "ok, with empty depth images" in out
    monkeypatch.setattr(pc, "check_session", lambda root: {"views": 1})
    code, out, _ = run_ugrt(monkeypatch, capsys, "phantom", "check", tmp_path)
    assert code == 0 and "ok" in out and "empty" not in out
