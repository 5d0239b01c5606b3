"""docs/formats.md stays honest: every top-level key ugrt's own writers put in a JSON file is
named (as `key`) in that file's section of the doc, and for calibration.json and plan.json every
key the doc's table lists is one some writer puts there.

No phantom: the calibrations come from the library's own small synthetic board session and
pose pairs (the real pipeline, which adds most of calibration.json's keys), the other records are
built directly and written with the real writers (registration.json through
RegistrationResult.to_record, plan.json through localization_to_plan and write_plan_with_scene,
as `ugrt localize` writes them).

The doc is parsed simply: a section runs from its `### ` heading to the next `## ` or `### `
heading; a key is "named" when it appears in backticks there; a table's keys are the backticked
first cells of its rows (`targets[].name` for a field of each target).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from ugrt.calib.poses_io import PosePair
from ugrt.calib.result import Calibration, DepthFitRecord, MeasuredNoise, write_calibration
from ugrt.calib.station_check import ArmReadingCheck
from ugrt.calib.synthetic import camera_poses_around, write_synthetic_session
from ugrt.datasets.io import atomic_write_json
from ugrt.datasets.session import (BoardSpec, CameraIntrinsics, ScanFrame, ScanView, SessionInfo, Station,
                                   StreamIntrinsics, read_session, write_board, write_intrinsics, write_session_info,
                                   write_stations, write_views)
from ugrt.localize.evaluate import Evaluation
from ugrt.localize.metrics import ErrorStats
from ugrt.localize.pipeline import Localization, PointEstimate
from ugrt.localize.planning import localization_to_plan
from ugrt.localize.slicer_export import MARKER, write_slicer_export
from ugrt.registration.ct_surface import CTModel, CTTarget, write_ct_model
from ugrt.registration.joint import JointSolution
from ugrt.registration.pipeline import RegistrationResult, TargetNormal
from ugrt.registration.result import write_registration
from ugrt.robot.collision import load_collision_model
from ugrt.robot.plan_inputs import record_collision, write_plan_with_scene
from ugrt.robot.room import Room
from ugrt.robot.transforms import inv_T, make_T, rot_x, rot_y, rot_z

DOC = Path(__file__).resolve().parents[1] / "docs" / "formats.md"


# ---- the doc ------------------------------------------------------------------------------

def _section(heading: str) -> str:
    lines = DOC.read_text(encoding="utf-8").splitlines()
    starts = [i for i, ln in enumerate(lines) if ln.strip() == heading]
    assert starts, f"docs/formats.md has no section {heading!r}"
    i = starts[0]
    end = next((j for j in range(i + 1, len(lines)) if lines[j].startswith(("## ", "### "))), len(lines))
    return "\n".join(lines[i + 1:end])


def _named(text: str) -> set[str]:
    return set(re.findall(r"`([^`\n]+)`", text))


def _table_keys(text: str) -> set[str]:
    keys = set()
    for ln in text.splitlines():
        m = re.match(r"\s*\|\s*`([^`]+)`\s*\|", ln)
        if m:
            keys.add(m.group(1))
    return keys


def _top(keys: set[str]) -> set[str]:
    return {k for k in keys if "." not in k and "[" not in k}


def _fields(keys: set[str], prefix: str) -> set[str]:
    return {k[len(prefix):] for k in keys if k.startswith(prefix) and "." not in k[len(prefix):]}


def _assert_documented(written: dict[str, set[str]], heading: str, prefix: str = "") -> None:
    """Every key written to each file (name -> keys) is named in the doc's section `heading`."""
    named = _named(_section(heading))
    missing = sorted({(f, k) for f, keys in written.items() for k in keys if prefix + k not in named})
    assert not missing, "written but not documented in docs/formats.md, section " + repr(heading) + ": " + \
        "; ".join(f"key `{prefix}{k}` of {f}" for f, k in missing)


def _assert_exists(listed: set[str], written: dict[str, set[str]], heading: str, what: str) -> None:
    """Every key the doc's table lists is written by at least one of the writers' files."""
    union = set().union(*written.values())
    ghosts = sorted(listed - union)
    assert not ghosts, (f"docs/formats.md, section {heading!r}, lists {what} no writer puts there: "
                        f"{ghosts} (written: {sorted(union)})")


def _keys(path: Path) -> set[str]:
    return set(json.loads(Path(path).read_text()))


def _row_keys(path: Path) -> set[str]:
    return set().union(*(json.loads(ln) for ln in Path(path).read_text().splitlines() if ln.strip()))


# ---- the files, written by ugrt's writers --------------------------------------------------

T_FLANGE_CAM = make_T(rot_z(np.deg2rad(90.5)) @ rot_x(np.deg2rad(1.2)), [0.032, -0.061, 0.045])
T_BASE_CT = make_T(rot_z(np.pi) @ rot_x(np.pi / 2), [0.27, -0.2, -0.045])
COV6 = np.diag([1e-8] * 3 + [1e-8] * 3)
COV3 = np.diag([1e-8, 2e-8, 3e-8])


def _pose_pairs_eye_to_hand(n: int = 10) -> list[PosePair]:
    """Exact (T_base_flange, T_cam_board) pairs of a static camera watching a board on the flange."""
    X = make_T(rot_x(np.deg2rad(-150)) @ rot_z(0.2), [0.60, 0.35, 0.55])    # T_base_cam
    W = make_T(rot_y(np.deg2rad(3.0)), [-0.13, -0.09, 0.012])                # T_flange_board
    T_board_cams = camera_poses_around(np.array([0.135, 0.09, 0.0]), n, np.random.default_rng(3))
    return [PosePair(i, X @ inv_T(T) @ inv_T(W), inv_T(T)) for i, T in enumerate(T_board_cams)]


def _stats() -> ErrorStats:
    return ErrorStats(3, 0.1, 0.1, 0.1, 0.2, 0.1, 0.3, 0.5, 0.9, 1.0)


def _ct_model() -> CTModel:
    V = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.1, 0.0], [0.0, 0.0, 0.1]])
    F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    return CTModel(V, V / np.maximum(np.linalg.norm(V, axis=1, keepdims=True), 1e-9), V, F,
                   np.array([0.02, 0.02, 0.02]), np.array([0.01, 0.01, 0.01]), np.eye(3), np.full(3, 0.003),
                   [CTTarget("R1-1", np.array([0.05, 0.0, 0.0]), np.array([0.0, -1.0, 0.0]))],
                   body_volume_m3=1e-3, source={"volume": "ct.nii.gz", "labels": "labels.nii.gz"},
                   skin_above_tumour_ct=np.array([0.02, 0.0, 0.02]), tumour_centroid_cov_ct=COV3,
                   warnings=["a warning"])


def _registration() -> RegistrationResult:
    joint = JointSolution(T_BASE_CT, COV6, T_FLANGE_CAM, COV6, 1e-4, 100, 7e-5, 2, True, 10.0, 9.0,
                          per_view_rmse_m=[1e-4, 2e-4], T_base_flange_views=[np.eye(4), np.eye(4)],
                          depth_in_graph=True, depth_scale_offset=(1.0, 0.0), cov_depth=np.eye(2) * 1e-8,
                          view_checks=[ArmReadingCheck(0, 4.0, 20.0, 5, 0.01, 0.02)])
    return RegistrationResult(
        T_BASE_CT, COV6, T_FLANGE_CAM, COV6, 0.99, 6e-5, 0.9, True, {"fuse": 1.0, "total": 2.0},
        np.array([[0.3, -0.2, 0.07], [0.31, -0.2, 0.07], [0.3, -0.21, 0.07]]), _ct_model(), warnings=["w"],
        T_base_ct_icp=T_BASE_CT, stitch_corrections=[np.eye(4), np.eye(4)], joint=joint,
        cpu_s={"fuse": 1.0, "total": 2.0},
        target_normals=[TargetNormal("R1-1", np.zeros(3), np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 1.0]), 0.1)],
        cov_includes_depth=True)


def _plan(reg: RegistrationResult):
    """The plan as `ugrt localize` makes it: localization_to_plan, then what the planner fills."""
    tumor = PointEstimate("tumour", np.array([0.02, 0.02, 0.02]), np.array([0.26, -0.16, -0.04]), COV3)
    targets = [PointEstimate("R1-1", np.array([0.05, 0.0, 0.0]), np.array([0.27, -0.24, 0.07]), COV3,
                             np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.01, 1.0]) / np.hypot(0.01, 1.0), 0.6),
               PointEstimate("above-tumour", np.array([0.02, 0.0, 0.02]), np.array([0.26, -0.16, 0.086]), COV3,
                             np.array([0.0, 0.0, 1.0]), source="above-tumour")]
    loc = Localization(reg, tumor, targets, np.zeros((2, 3)), {"registration": 1.0, "targets": 0.1}, ["w"], COV6)
    plan = localization_to_plan(loc, make_T(np.eye(3), [0.0, 0.0, 0.16]))
    q = np.zeros(6)
    for t in plan.targets:   # what robot/planner.py fills for a planned target
        T = make_T(rot_x(np.pi), t.base_m)
        t.T_base_probe, t.approach_T_base_probe = T, T @ make_T(np.eye(3), [0.0, 0.0, -0.03])
        t.joints_rad, t.approach_joints_rad, t.transit_joints_rad = q, q, [q]
        t.min_clearance_m = t.descent_min_clearance_m = t.approach_head_clearance_m = 0.03
        t.transit_min_clearance_m = t.transit_head_min_clearance_m = 0.03
        t.status, t.message = "planned", "clearance 30.0 mm"
    plan.start_joints_rad, plan.return_min_clearance_m, plan.return_transit_joints_rad = q, 0.03, [q]
    plan.timing_s["plan"] = 0.5
    record_collision(plan, load_collision_model())
    plan.extra["room"] = Room(np.zeros((3, 3)), "room.ply", "0" * 64).record()
    return plan, loc


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, dict[str, set[str]]]:
    """file kind -> {a written file's description -> its top-level keys}."""
    from ugrt.calib.pipeline import CalibConfig, calibrate_pose_pairs, calibrate_session

    root = tmp_path_factory.mktemp("formats")
    out: dict[str, dict[str, set[str]]] = {}

    # the session files, by the session writers (and a small synthetic board session)
    sess = root / "session"
    write_synthetic_session(sess, n_stations=6, seed=1, size=(320, 240))
    s = read_session(sess)
    w = root / "written"
    intr = StreamIntrinsics(320, 240, 300.0, 300.0, 160.0, 120.0)
    write_session_info(w, SessionInfo(created="2026-01-01T00:00:00+00:00", camera_serial="1", notes="n"))
    write_intrinsics(w, CameraIntrinsics(intr, intr))
    write_board(w, BoardSpec(print_scale_sigma=1e-4))
    write_stations(w, [Station(0, np.zeros(6), np.eye(4), "calib/000_color.png", "calib/000_depth.png",
                               ("calib/000_color_1.png",))])
    write_views(w, [ScanView(0, np.zeros(6), np.eye(4), [ScanFrame("scan/000/color_00.png", "scan/000/depth_00.png")])])
    out["session.json"] = {"session.json": _keys(w / "session.json")}
    out["intrinsics.json"] = {"camera/intrinsics.json": _keys(w / "camera" / "intrinsics.json")}
    out["board.json"] = {"calib/board.json": _keys(w / "calib" / "board.json")}
    out["rows"] = {"calib/stations.jsonl": _row_keys(w / "calib" / "stations.jsonl"),
                   "scan/views.jsonl": _row_keys(w / "scan" / "views.jsonl")}

    # calibration.json: the real pipeline on a session (intrinsics calibrated: their RMS too) and on
    # eye-to-hand pose pairs, and a record with every optional field the writer knows set
    cals = {"session, graph, --intrinsics calibrate": calibrate_session(s, "graph", None,
                                                                       CalibConfig(calibrate_intrinsics=True)).calibration,
            "eye-to-hand pose pairs, graph": calibrate_pose_pairs(_pose_pairs_eye_to_hand(), "graph",
                                                                  "eye-to-hand").calibration,
            "built, every optional field": Calibration(
                "eye-in-hand", "graph", T_FLANGE_CAM, COV6, np.eye(4), s.intrinsics, depth_scale=1.001,
                depth_offset_m=1e-4, rms_px=0.1, per_station=[{"id": 0, "rms_px": 0.1}], residual_pixels="virtual",
                stations_used=[0], intrinsics_source="camera", intrinsics_refined=True, depth_measured=True,
                depth_fit=DepthFitRecord(1e-4, 5e-5, np.eye(2) * 1e-8, np.eye(2) * 1e-8, np.zeros((2, 6)), "graph"),
                noise=MeasuredNoise(0.03, 1.0, 0.9))}
    out["calibration.json"] = {}
    for k, (name, cal) in enumerate(cals.items()):
        p = write_calibration(root / f"calibration_{k}.json", cal)
        out["calibration.json"][f"calibration.json ({name})"] = _keys(p)

    reg = _registration()
    p = write_registration(root / "registration.json", reg.to_record())
    out["registration.json"] = {"registration.json": _keys(p)}

    plan, loc = _plan(reg)
    p = root / "plan.json"
    write_plan_with_scene(p, plan, reg.scene_points_base())
    doc = json.loads(p.read_text())
    out["plan.json"] = {"plan.json": set(doc)}
    out["plan.json targets"] = {f"plan.json targets[{i}] ({t['name']})": set(t) for i, t in enumerate(doc["targets"])}

    ev = Evaluation({"1": _stats(), "overall": _stats()}, _stats(), _stats(), rows=[{"run": 0}],
                    random_rows=[{"err_t_mm": 0.1}], view_subsets=[[0, 1]], warnings=["w"])
    p = atomic_write_json(root / "evaluation.json", ev.to_json())   # as `ugrt evaluate` and `ugrt demo` write it
    out["evaluation.json"] = {"evaluation.json": _keys(p)}

    _, js = write_ct_model(root / "ct_model", _ct_model())
    out["ct_model.json"] = {"ct_model.json": _keys(js)}

    sl = write_slicer_export(root / "slicer", plan, reg.scene_points_base())
    out["slicer"] = {MARKER: _keys(sl / MARKER)}
    return out


# ---- the checks --------------------------------------------------------------------------

SECTIONS = {
    "session.json": "### session.json",
    "intrinsics.json": "### camera/intrinsics.json",
    "board.json": "### calib/board.json",
    "rows": "### calib/stations.jsonl and scan/views.jsonl",
    "calibration.json": "### calibration.json",
    "registration.json": "### registration.json",
    "plan.json": "### plan.json",
    "evaluation.json": "### evaluation.json",
    "ct_model.json": "### ugrt ct extract: surface.ply, surface_mm.ply, ct_model.json",
    "slicer": "### The --slicer folder",
}


@pytest.mark.parametrize("kind", sorted(SECTIONS))
def test_every_written_key_is_documented(files, kind):
    _assert_documented(files[kind], SECTIONS[kind])


def test_every_plan_target_field_is_documented(files):
    _assert_documented(files["plan.json targets"], SECTIONS["plan.json"], prefix="targets[].")


@pytest.mark.parametrize("kind", ["calibration.json", "plan.json"])
def test_the_docs_table_names_no_key_that_is_not_written(files, kind):
    listed = _top(_table_keys(_section(SECTIONS[kind])))
    assert listed, f"no key table found in section {SECTIONS[kind]!r}"
    _assert_exists(listed, files[kind], SECTIONS[kind], "top-level keys")


def test_the_docs_target_table_names_no_field_that_is_not_written(files):
    listed = _fields(_table_keys(_section(SECTIONS["plan.json"])), "targets[].")
    assert listed, "no targets[] rows in the plan.json table"
    _assert_exists(listed, files["plan.json targets"], SECTIONS["plan.json"], "target fields")
