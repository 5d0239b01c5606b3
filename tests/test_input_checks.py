"""Bad or degenerate input is refused (or warned about) with a message naming the file and field.

Small inputs built here (a few JSON lines, 30-voxel CTs): fast, no phantom session needed.
"""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from ugrt.datasets.io import FormatError
from ugrt.datasets.session import read_session
from ugrt.robot.errors import DegenerateError
from ugrt.robot.kinematics import MODELS, fk
from ugrt.robot.transforms import inv_T, make_T, rot_x, rot_y, rot_z

Q = np.array([0.1, -0.4, 0.9, 0.2, 0.6, -0.3])


def _stream(w=64, h=48, **kw):
    d = {"width": w, "height": h, "fx": 50.0, "fy": 50.0, "cx": w / 2, "cy": h / 2, "model": "brown_conrady",
         "coeffs": [0.0] * 5}
    d.update(kw)
    return d


def _session(root: Path, intrinsics=None, view_frames=None, view_joints=None, station=False) -> Path:
    """A minimal session: session.json, intrinsics, one scan view (and optionally one station)."""
    (root / "camera").mkdir(parents=True)
    (root / "scan").mkdir()
    (root / "session.json").write_text(json.dumps({"schema": "ugrt.session/1", "created": "2024-01-01T00:00:00Z",
                                                   "robot": "RM65-6F", "mount": "eye-in-hand",
                                                   "depth_units_m": 0.0001}))
    intr = intrinsics or {"color": _stream(), "depth": _stream(), "aligned": True}
    (root / "camera" / "intrinsics.json").write_text(json.dumps(intr))
    T = fk(MODELS["RM65-6F"], Q)
    frames = view_frames or [{"color": "scan/000/color_00.png", "depth": "scan/000/depth_00.png", "t": 0.0}]
    q = Q if view_joints is None else view_joints
    (root / "scan" / "views.jsonl").write_text(json.dumps({"id": 0, "joints_rad": list(q), "T_base_flange": T.tolist(),
                                                          "frames": frames}) + "\n")
    if station:
        (root / "calib").mkdir()
        (root / "calib" / "board.json").write_text(json.dumps({"type": "charuco", "squares": [5, 4], "square_m": 0.03,
                                                               "marker_m": 0.022, "dictionary": "DICT_5X5_100"}))
        (root / "calib" / "stations.jsonl").write_text(json.dumps({"id": 0, "joints_rad": list(Q), "T_base_flange": T.tolist(),
                                                                   "color": "calib/000_color.png"}) + "\n")
    return root


# ---- session files -----------------------------------------------------------------------

def test_view_frame_time_not_a_number(tmp_path):   # item 4
    for bad in ("x", None):
        root = _session(tmp_path / str(bad), view_frames=[{"color": "c.png", "depth": "d.png", "t": bad}])
        with pytest.raises(FormatError, match=r"views.jsonl: field 'views\[0\].frames\[0\].t': expected a finite number"):
            read_session(root)


def test_intrinsics_model_checked(tmp_path):   # item 14
    root = _session(tmp_path / "fish", {"color": _stream(model="fisheye"), "depth": _stream()})
    with pytest.raises(FormatError, match=r"intrinsics.json: field 'color.model': unknown camera model 'fisheye'"):
        read_session(root)
    root = _session(tmp_path / "inv", {"color": _stream(model="inverse_brown_conrady", coeffs=[0.1, 0, 0, 0, 0]),
                                       "depth": _stream()})
    with pytest.raises(FormatError, match=r"field 'color.model': 'inverse_brown_conrady' with non-zero"):
        read_session(root)
    # what a D435i reports: the colour stream's inverse_brown_conrady with zero coefficients
    root = _session(tmp_path / "d435i", {"color": _stream(model="inverse_brown_conrady"), "depth": _stream()})
    assert read_session(root).intrinsics.color.model == "inverse_brown_conrady"


def test_intrinsics_aligned_must_be_boolean(tmp_path):   # item 14
    root = _session(tmp_path / "a", {"color": _stream(), "depth": _stream(), "aligned": "false"})
    with pytest.raises(FormatError, match=r"intrinsics.json: field 'aligned': expected true or false"):
        read_session(root)


def test_joints_disagreeing_with_reported_pose_refused(tmp_path):   # item 16
    root = _session(tmp_path / "v", view_joints=Q + np.array([0.3, 0, 0, 0, 0, 0]))
    with pytest.raises(FormatError, match=r"views.jsonl: field 'views\[0\].T_base_flange': .* by \d+\.\d+ mm"):
        read_session(root)
    root = _session(tmp_path / "s", station=True)
    lines = (root / "calib" / "stations.jsonl").read_text().splitlines()
    row = json.loads(lines[0])
    row["joints_rad"][4] += 0.02   # 1.1 deg at the wrist
    (root / "calib" / "stations.jsonl").write_text(json.dumps(row) + "\n")
    with pytest.raises(FormatError, match=r"stations.jsonl: field 'stations\[0\].T_base_flange'.* deg"):
        read_session(root)
    # within a few tenths of a millimetre (encoder noise): read as it is
    row["joints_rad"][4] -= 0.02 - 1e-4
    (root / "calib" / "stations.jsonl").write_text(json.dumps(row) + "\n")
    assert len(read_session(root).stations) == 1


def test_calib_refuses_images_of_another_size(tmp_path):   # item 15
    import cv2

    from ugrt.calib.pipeline import calibrate_session

    root = _session(tmp_path / "s", {"color": _stream(640, 480), "depth": _stream(640, 480)}, station=True)
    cv2.imwrite(str(root / "calib" / "000_color.png"), np.zeros((48, 64, 3), np.uint8))
    with pytest.raises(FormatError, match=r"000_color.png: image is 64x48, .*intrinsics.json says 640x480"):
        calibrate_session(read_session(root))


def _pairs(n=10, seed=3):
    from ugrt.calib.poses_io import PosePair

    rng = np.random.default_rng(seed)
    X = make_T(rot_x(0.1) @ rot_z(0.3), [0.03, -0.05, 0.08])
    W = make_T(rot_z(0.2), [0.45, 0.05, 0.0])
    pairs = []
    for i in range(n):
        a = rng.uniform(-0.5, 0.5, 3)
        F = make_T(rot_x(np.pi + a[0]) @ rot_y(a[1]) @ rot_z(a[2]), [0.4 + rng.uniform(-0.1, 0.1),
                                                                      rng.uniform(-0.1, 0.1), 0.4])
        pairs.append(PosePair(i, F, inv_T(X) @ inv_T(F) @ W))
    return pairs


def test_calibration_with_implausible_residual_refused():   # item 12
    from ugrt.calib.pipeline import calibrate_pose_pairs

    run = calibrate_pose_pairs(_pairs(), "graph", "eye-in-hand")
    assert run.calibration.rms_px < 0.01
    with pytest.raises(DegenerateError, match=r"reprojection RMS of .* px, above the 3 px limit.*--mount"):
        calibrate_pose_pairs(_pairs(), "graph", "eye-to-hand")
    with pytest.raises(DegenerateError, match=r"Other methods on the same stations: tsai"):
        calibrate_pose_pairs(_pairs(), "all", "eye-to-hand")


# ---- CT, labels, markups -------------------------------------------------------------------

def _vol(arr, spacing_mm=(2.0, 2.0, 2.0), origin_mm=(0.0, 0.0, 0.0)):
    from ugrt.registration.ct_io import Volume

    return Volume(np.ascontiguousarray(arr), np.asarray(spacing_mm, float) / 1000, np.asarray(origin_mm, float) / 1000,
                  np.eye(3))


def _phantom(n=(24, 40, 40)):
    """HU volume [k, j, i]: an ellipsoid of water in air; labels 1 (body) and 2 (a small tumour)."""
    k, j, i = np.meshgrid(*[np.arange(m) for m in n], indexing="ij")
    c = (np.array(n) - 1) / 2
    body = ((k - c[0]) / 9) ** 2 + ((j - c[1]) / 14) ** 2 + ((i - c[2]) / 16) ** 2 <= 1
    tum = ((k - c[0]) ** 2 + (j - c[1]) ** 2 + (i - c[2]) ** 2) <= 9
    hu = np.where(body, 0.0, -1000.0).astype(np.float32)
    lab = body.astype(np.int32) + tum.astype(np.int32)
    return hu, lab


def _write_ct(tmp_path, hu, lab=None, names=None, **geom):
    from ugrt.registration.ct_io import write_volume

    ct = write_volume(tmp_path / "ct.nii.gz", _vol(hu, **{k: v for k, v in geom.items() if k != "label_origin_mm"}))
    lp = None
    if lab is not None:
        lgeom = dict(geom)
        if "label_origin_mm" in lgeom:
            lgeom["origin_mm"] = lgeom.pop("label_origin_mm")
        lp = write_volume(tmp_path / "labels.nii.gz", _vol(lab.astype(np.int16), **lgeom))
    if names is not None:
        (tmp_path / "labels.json").write_text(json.dumps(names))
    return ct, lp


def test_ct_without_air_refused(tmp_path):   # item 8
    from ugrt.registration.ct_surface import extract_ct_model

    hu, _ = _phantom()
    ct, _ = _write_ct(tmp_path, np.zeros_like(hu))            # all water, or a truncated file read as zeros
    with pytest.raises(DegenerateError, match=r"ct.nii.gz: the body mask fills the whole volume.*in HU \(air at -1000\)"):
        extract_ct_model(ct)
    ct, _ = _write_ct(tmp_path, hu + 1024)                     # uint16 storage without the -1024 shift
    with pytest.raises(DegenerateError, match=r"fills the whole volume.*is this CT in HU \(air at -1000\)"):
        extract_ct_model(ct)


def test_ct_spacing_in_metres_refused(tmp_path):   # item 11
    from ugrt.registration.ct_io import read_volume, write_volume

    hu, _ = _phantom()
    p = write_volume(tmp_path / "ct.nii.gz", _vol(hu, spacing_mm=(0.001, 0.001, 0.0025)))
    with pytest.raises(FormatError, match=r"ct.nii.gz: field 'spacing': .*header's spacing is in mm"):
        read_volume(p)
    p = write_volume(tmp_path / "ct2.nii.gz", _vol(hu, spacing_mm=(1000, 1000, 2500)))
    with pytest.raises(FormatError, match=r"ct2.nii.gz: field 'spacing'"):
        read_volume(p)


def test_labels_off_the_ct_grid_refused(tmp_path):   # item 10
    from ugrt.registration.ct_io import read_labels, read_volume

    hu, lab = _phantom()
    lab[lab == 2] = 1                                         # a body only: the tumour check does not apply
    ct, lp = _write_ct(tmp_path, hu, lab, label_origin_mm=(30.0, 0.0, 0.0))   # 30 mm along i: a third of the body out
    with pytest.raises(FormatError, match=r"labels.nii.gz: the label map does not cover the same region as the CT"):
        read_labels(lp, {1: "body"}, reference=read_volume(ct))
    ct, lp = _write_ct(tmp_path, hu, lab, label_origin_mm=(2.0, 0.0, 0.0))    # one voxel: still inside
    assert read_labels(lp, {1: "body"}, reference=read_volume(ct)).array.any()


def test_labels_without_names_warned_and_no_nan_tumour(tmp_path):   # item 9
    from ugrt.registration.ct_surface import extract_ct_model

    hu, lab = _phantom()
    ct, lp = _write_ct(tmp_path, hu, lab)
    m = extract_ct_model(ct, lp, None)
    assert m.tumour_centroid_ct is None
    assert any("labels.nii.gz" in w and "label 1 taken as the body" in w for w in m.warnings)
    assert any("labels.nii.gz" in w and "labels.json" in w and "tumour" in w for w in m.warnings)
    m = extract_ct_model(ct, lp, {1: "body", 2: "tumour"})
    assert m.tumour_centroid_ct is not None and not m.warnings


def test_plan_without_tumour_is_null_not_nan(tmp_path):   # item 9
    from ugrt.localize.planning import localization_to_plan
    from ugrt.robot.plan import plan_to_json, read_plan, write_plan

    reg = SimpleNamespace(T_base_ct=np.eye(4), cov_T_base_ct=np.eye(6) * 1e-8, T_flange_cam=np.eye(4), overlap=0.9,
                          converged=True, fitness=0.9, rmse_m=0.001)
    loc = SimpleNamespace(registration=reg, tumor=None, targets=[], timing_s={}, warnings=["no tumour"],
                          cov_T_base_ct=None)
    plan = localization_to_plan(loc, np.eye(4))
    assert plan_to_json(plan)["tumor"] is None
    write_plan(tmp_path / "plan.json", plan)
    assert json.loads((tmp_path / "plan.json").read_text())["tumor"] is None
    assert read_plan(tmp_path / "plan.json").tumor is None


def test_skin_targets_off_the_skin(tmp_path):   # item 17
    from ugrt.datasets.markups import Markup, write_mrk_json
    from ugrt.localize.pipeline import ct_targets
    from ugrt.registration.ct_surface import extract_ct_model

    hu, lab = _phantom()
    ct, _ = _write_ct(tmp_path, hu)
    m = extract_ct_model(ct)
    top = m.vertices_ct[np.argmin(m.vertices_ct[:, 1])]        # most anterior skin point
    out = np.array([0.0, -1.0, 0.0])
    mk = tmp_path / "targets.mrk.json"
    write_mrk_json(mk, [Markup("on", top), Markup("near", top + 0.01 * out)])
    warnings: list[str] = []
    got = ct_targets(m, mk, warnings)
    assert [t.name for t in got] == ["on", "near"]
    assert len(warnings) == 1 and "'near'" in warnings[0] and "targets.mrk.json" in warnings[0]
    write_mrk_json(mk, [Markup("on", top), Markup("air", top + 0.04 * out)])
    with pytest.raises(FormatError, match=r"targets.mrk.json: field 'label': target 'air' lies 4\d\.\d mm from"):
        ct_targets(m, mk, [])
    with pytest.raises(FormatError, match=r"targets.mrk.json: field 'label': target 'air'"):
        extract_ct_model(ct, targets=mk)


# ---- evaluation ----------------------------------------------------------------------------

def test_evaluation_names_unmatched_targets_and_refuses_empty_truth():   # item 21
    from ugrt.localize.evaluate import evaluate_session, unmatched_targets

    truth = SimpleNamespace(targets=[], path=Path("/x/truth/truth.json"))
    with pytest.raises(FormatError, match=r"truth.json: field 'targets': empty list"):
        evaluate_session(None, truth, None)
    loc = SimpleNamespace(targets=[SimpleNamespace(name="R1-1", source="markups"),
                                   SimpleNamespace(name="R1-2x", source="markups"),
                                   SimpleNamespace(name="above-tumour", source="above-tumour")])
    w = unmatched_targets({"R1-1": 1, "R1-2": 2}, loc, Path("truth.json"))
    assert len(w) == 2 and "['R1-2']" in w[0] and "['R1-2x']" in w[1]
    assert all("truth.json" in x for x in w)
