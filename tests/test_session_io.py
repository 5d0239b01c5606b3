"""Session and truth I/O: write -> read round trips, and every validation error names file and field."""

import json
from pathlib import Path

import numpy as np
import pytest

from ugrt.datasets.io import FormatError
from ugrt.datasets.markups import Markup, read_markups, write_mrk_json
from ugrt.datasets.session_check import check_session
from ugrt.datasets.session import (BoardSpec, CameraIntrinsics, ScanFrame, ScanView, SessionInfo, Station,
                                   StreamIntrinsics, read_session, write_board, write_depth_png, write_intrinsics,
                                   write_png, write_session_info, write_stations, write_views)
from ugrt.datasets.truth import Truth, TruthTarget, read_truth, write_truth
from ugrt.robot.kinematics import RM65_6F, fk
from ugrt.robot.transforms import make_T, rot_x, rot_z


def _intr() -> StreamIntrinsics:
    return StreamIntrinsics(64, 48, 50.0, 51.0, 31.5, 23.5, "brown_conrady", np.array([0.01, -0.02, 0.001, 0.0, 0.0]))


def _write_session(root: Path, rng: np.random.Generator) -> dict:
    """A tiny but complete session written through the public writers; returns what was written."""
    info = SessionInfo(created="2026-01-01T00:00:00+00:00", camera_serial="X1", depth_units_m=0.0001, notes="t")
    intr = CameraIntrinsics(_intr(), _intr(), make_T(rot_z(0.01), [0.015, 0, 0]), True)
    write_session_info(root, info)
    write_intrinsics(root, intr)
    write_board(root, BoardSpec())
    q = RM65_6F.random_configurations(3, rng, 0.2)
    stations = []
    for i in range(3):
        img = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
        write_png(root / f"calib/{i:03d}_color.png", img)
        depth = rng.uniform(0.3, 0.6, (48, 64))
        write_depth_png(root / f"calib/{i:03d}_depth.png", depth, info.depth_units_m)
        stations.append(Station(i, q[i], fk(RM65_6F, q[i]), f"calib/{i:03d}_color.png", f"calib/{i:03d}_depth.png"))
    write_stations(root, stations)
    frames = []
    for j in range(2):
        write_png(root / f"scan/000/color_{j:02d}.png", rng.integers(0, 255, (48, 64, 3), dtype=np.uint8))
        write_depth_png(root / f"scan/000/depth_{j:02d}.png", rng.uniform(0.3, 0.6, (48, 64)), info.depth_units_m)
        frames.append(ScanFrame(f"scan/000/color_{j:02d}.png", f"scan/000/depth_{j:02d}.png", j / 30))
    write_views(root, [ScanView(0, q[0], fk(RM65_6F, q[0]), frames)])
    return {"info": info, "intr": intr, "stations": stations, "depth": depth}


@pytest.fixture()
def session(tmp_path):
    root = tmp_path / "session"
    written = _write_session(root, np.random.default_rng(3))
    return root, written


def test_session_round_trip(session):
    root, w = session
    s = read_session(root)
    assert s.info.created == w["info"].created and s.info.camera_serial == "X1"
    assert np.allclose(s.intrinsics.color.K, w["intr"].color.K)
    assert np.allclose(s.intrinsics.color.coeffs, w["intr"].color.coeffs)
    assert np.allclose(s.intrinsics.T_color_depth, w["intr"].T_color_depth)
    assert s.board == BoardSpec()
    assert len(s.stations) == 3
    for a, b in zip(s.stations, w["stations"]):
        assert np.allclose(a.joints_rad, b.joints_rad) and np.allclose(a.T_base_flange, b.T_base_flange)
    d = s.load_depth_m(s.stations[2].depth)
    assert np.abs(d - w["depth"]).max() <= 0.5e-4 + 1e-7  # quantised to 0.1 mm
    assert s.views[0].frames[1].t == pytest.approx(1 / 30)
    assert check_session(root)["frames"] == 2


def test_views_fused_in_a_process_pool_equal_a_direct_fusion_and_keep_their_errors(session):
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    from ugrt.registration.rgbd import fuse_depth_files, fused_view_key, prefetch_fused_views

    root, _ = session
    s = read_session(root)
    view = s.views[0]
    direct = fuse_depth_files([s.path(f.depth) for f in view.frames], s.info.depth_units_m, "weighted", 2,
                              s.intrinsics.color.fx * 2)
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("fork")) as pool:
        prefetch_fused_views(s, s.intrinsics, pool)
        ahead = s.take(fused_view_key(view.id, "weighted", 2))
        assert ahead is not None and s.take(fused_view_key(view.id, "weighted", 2)) is None   # handed over once
        got = ahead.result()
        np.testing.assert_array_equal(got.depth_m, direct.depth_m)
        np.testing.assert_array_equal(got.n_valid, direct.n_valid)
        assert s.take(fused_view_key(view.id, "median", 2)) is None    # other settings: not prefetched
    (root / view.frames[1].depth).write_bytes(b"not a png")
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("fork")) as pool:
        prefetch_fused_views(s, s.intrinsics, pool)
        with pytest.raises(FormatError, match="depth_01.png") as err:
            s.take(fused_view_key(view.id, "weighted", 2)).result()
    assert err.value.field is None and "decoded" in str(err.value)   # the error crossed the process intact


def _edit_jsonl(path: Path, line: int, fn) -> None:
    rows = [json.loads(r) for r in path.read_text().splitlines()]
    fn(rows[line])
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))


def _edit_json(path: Path, fn) -> None:
    d = json.loads(path.read_text())
    fn(d)
    path.write_text(json.dumps(d))


def _raises(root: Path, filename: str, field: str | None, match: str, reader=read_session):
    with pytest.raises(FormatError, match=match) as e:
        reader(root)
    assert Path(e.value.path).name == filename
    if field is not None:
        assert e.value.field == field


def test_files_are_read_as_utf8_whatever_the_c_locale(tmp_path):
    """Reading a DICOM series (GDCM) sets the C locale's LC_CTYPE to "C", and Python's default text
    encoding with it: files read after a CT must still be UTF-8, as Slicer writes them."""
    import locale

    mrk = tmp_path / "targets.mrk.json"
    write_mrk_json(mrk, [Markup("Nabel-süd", np.array([0.01, 0.02, 0.03]), "über dem Tumor")])
    text = mrk.read_text(encoding="utf-8").replace("\\u00fc", "ü")   # Slicer writes the characters themselves
    mrk.write_bytes(text.encode("utf-8"))
    fcsv = tmp_path / "targets.fcsv"
    fcsv.write_bytes("# Markups fiducial file version = 4.11\n# CoordinateSystem = LPS\n"
                     "# columns = id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,desc,associatedNodeID\n"
                     "1,10,20,30,0,0,0,1,1,1,0,Nabel-süd,über dem Tumor,\n".encode("utf-8"))
    saved = locale.setlocale(locale.LC_CTYPE)
    try:
        locale.setlocale(locale.LC_CTYPE, "C")
        assert locale.getpreferredencoding(False) != "UTF-8"
        for path in (mrk, fcsv):
            (m,) = read_markups(path)
            assert m.name == "Nabel-süd" and m.description == "über dem Tumor"
    finally:
        locale.setlocale(locale.LC_CTYPE, saved)


def test_missing_file(session):
    root, _ = session
    (root / "camera" / "intrinsics.json").unlink()
    _raises(root, "intrinsics.json", None, "required")
    (root / "session.json").unlink()
    _raises(root, "session.json", None, "not found")


def test_missing_image_found_by_check(session):
    root, _ = session
    (root / "scan" / "000" / "depth_01.png").unlink()
    _raises(root, "depth_01.png", None, "not found", reader=check_session)


def test_wrong_schema(session):
    root, _ = session
    _edit_json(root / "session.json", lambda d: d.update(schema="ugrt.session/0"))
    _raises(root, "session.json", "schema", "ugrt.session/1")


def test_non_orthonormal_rotation(session):
    root, _ = session

    def skew(r):
        r["T_base_flange"][0][1] += 0.01
    _edit_jsonl(root / "calib" / "stations.jsonl", 1, skew)
    _raises(root, "stations.jsonl", "stations[1].T_base_flange", "orthonormal")


def test_mismatched_lengths(session):
    root, _ = session
    _edit_jsonl(root / "calib" / "stations.jsonl", 2, lambda r: r.update(joints_rad=r["joints_rad"][:5]))
    _raises(root, "stations.jsonl", "stations[2].joints_rad", "6 numbers")


def test_millimetres_for_metres(session):
    root, _ = session

    def to_mm(r):
        for i in range(3):
            r["T_base_flange"][i][3] *= 1000.0
    _edit_jsonl(root / "scan" / "views.jsonl", 0, to_mm)
    _raises(root, "views.jsonl", "views[0].T_base_flange", "millimetres")
    root2 = root.parent / "s2"
    _write_session(root2, np.random.default_rng(3))
    _edit_json(root2 / "calib" / "board.json", lambda d: d.update(square_m=30.0))
    _raises(root2, "board.json", "square_m", "millimetres")


def test_board_print_scale_sigma_round_trip_and_range(session, tmp_path):
    root, _ = session
    spec = BoardSpec(print_scale_sigma=1e-4)
    write_board(tmp_path, spec)
    d = json.loads((tmp_path / "calib" / "board.json").read_text())
    assert BoardSpec.from_json(d, tmp_path / "calib" / "board.json") == spec
    assert "print_scale_sigma" not in BoardSpec().to_json()
    _edit_json(root / "calib" / "board.json", lambda d: d.update(print_scale_sigma=0.5))
    _raises(root, "board.json", "print_scale_sigma", "fraction")


def test_degrees_for_radians(session):
    root, _ = session
    _edit_jsonl(root / "calib" / "stations.jsonl", 0, lambda r: r.update(joints_rad=[float(np.degrees(v)) + 400 for v in r["joints_rad"]]))
    _raises(root, "stations.jsonl", "stations[0].joints_rad", "degrees")


def test_pose_disagreeing_with_joints_found_by_check(session):
    root, _ = session
    _edit_jsonl(root / "calib" / "stations.jsonl", 1, lambda r: r.update(joints_rad=list(np.array(r["joints_rad"])[::-1])))
    _raises(root, "stations.jsonl", "stations[1].T_base_flange", "forward kinematics", reader=check_session)


def test_station_burst_round_trip_and_validation(session):
    """A station may list several colour frames (the arm still); each is read, validated, checked."""
    root, _ = session
    write_png(root / "calib/001_color_1.png", np.zeros((48, 64, 3), np.uint8))
    _edit_jsonl(root / "calib" / "stations.jsonl", 1, lambda r: r.update(color=[r["color"], "calib/001_color_1.png"]))
    st = read_session(root).stations[1]
    assert st.colors == ("calib/001_color.png", "calib/001_color_1.png") and st.color == "calib/001_color.png"
    assert Station(**{**st.__dict__}).to_json()["color"] == list(st.colors)   # written back as a list
    assert read_session(root).stations[0].colors == ("calib/000_color.png",)
    (root / "calib/001_color_1.png").unlink()
    _raises(root, "001_color_1.png", None, "not found", reader=check_session)
    for bad in ([], ["calib/001_color.png", 3]):
        _edit_jsonl(root / "calib" / "stations.jsonl", 1, lambda r: r.update(color=bad))
        _raises(root, "stations.jsonl", "stations[1].color", "list of image paths")


def test_path_cannot_leave_session(session):
    root, _ = session
    _edit_jsonl(root / "calib" / "stations.jsonl", 0, lambda r: r.update(color="../truth/truth.json"))
    _raises(root, "stations.jsonl", "stations[0].color", "leaves the session")


def test_truth_round_trip_and_validation(tmp_path):
    rng = np.random.default_rng(5)
    T = [make_T(rot_x(rng.uniform(-1, 1)) @ rot_z(rng.uniform(-1, 1)), rng.uniform(-0.5, 0.5, 3)) for _ in range(5)]
    t = Truth(T[0], T[1], T[2], np.array([0.01, 0.02, 0.03]), np.array([0.3, 0.0, -0.2]),
              [TruthTarget("R1-1", 1, np.zeros(3), np.ones(3) * 0.1, np.array([0, 0, 1.0]))], [T[3]], [T[4]],
              depth_scale=1.01, noise={"profile": "hard"}, extra={"T_base_cam": T[3], "seed": 4})
    write_truth(tmp_path, t)
    r = read_truth(tmp_path)
    assert np.allclose(r.T_base_ct, T[2]) and r.depth_scale == 1.01 and r.targets[0].name == "R1-1"
    assert np.allclose(r.extra["T_base_cam"], T[3]) and r.extra["seed"] == 4
    _edit_json(tmp_path / "truth.json", lambda d: d["targets"][0].update(base_m=[1, 2]))
    _raises(tmp_path, "truth.json", "targets[0].base_m", "3 numbers", reader=read_truth)


def test_markups_round_trip_lps_mm(tmp_path):
    pts = [Markup("R1-1", np.array([0.01, -0.02, 0.3])), Markup("R4-2", np.array([-0.1, 0.05, 0.0]))]
    write_mrk_json(tmp_path / "t.mrk.json", pts)
    doc = json.loads((tmp_path / "t.mrk.json").read_text())
    assert doc["markups"][0]["controlPoints"][0]["position"] == pytest.approx([10.0, -20.0, 300.0])
    back = read_markups(tmp_path / "t.mrk.json")
    assert [m.name for m in back] == ["R1-1", "R4-2"]
    assert np.allclose(back[1].lps_m, pts[1].lps_m)


def test_markups_skip_unplaced_points_and_refuse_other_types(tmp_path):
    def mrk(mtype, cps):
        return {"markups": [{"type": mtype, "coordinateSystem": "LPS", "coordinateUnits": "mm", "controlPoints": cps}]}

    placed = {"label": "T1", "position": [10.0, 20.0, 30.0], "positionStatus": "defined"}
    skipped = {"label": "T2", "position": "", "positionStatus": "undefined"}      # Slicer's skipped point
    preview = {"label": "T3", "position": [0.0, 0.0, 0.0], "positionStatus": "preview"}
    (tmp_path / "a.mrk.json").write_text(json.dumps(mrk("Fiducial", [placed, skipped, preview])))
    (m,) = read_markups(tmp_path / "a.mrk.json")
    assert m.name == "T1" and np.allclose(m.lps_m, [0.01, 0.02, 0.03])
    (tmp_path / "b.mrk.json").write_text(json.dumps(mrk("Fiducial", [skipped])))
    with pytest.raises(FormatError, match="no control points"):
        read_markups(tmp_path / "b.mrk.json")
    (tmp_path / "c.mrk.json").write_text(json.dumps(mrk("Line", [placed, placed])))
    with pytest.raises(FormatError, match=r"markups\[0\]\.type.*Fiducial.*'Line'"):
        read_markups(tmp_path / "c.mrk.json")


def test_fcsv_quoted_label_with_comma(tmp_path):
    (tmp_path / "t.fcsv").write_text("# Markups fiducial file version = 4.11\n# CoordinateSystem = LPS\n"
                                     "# columns = id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,desc,associatedNodeID\n"
                                     'vtkMRMLMarkupsFiducialNode_0,1.5,-2,3,0,0,0,1,1,1,0,"T1, left","skin, L",\n')
    (m,) = read_markups(tmp_path / "t.fcsv")
    assert m.name == "T1, left" and m.description == "skin, L"
    assert np.allclose(m.lps_m, [0.0015, -0.002, 0.003])


def test_find_ct_detached_nrrd_and_dicom_without_suffix(tmp_path):
    from ugrt.datasets.session import find_ct

    a = tmp_path / "a"
    a.mkdir()
    (a / "ct.nhdr").write_text("NRRD0004\ndata file: ct.raw\n")
    (a / "ct.raw").write_bytes(b"\0" * 8)
    assert find_ct(a).volume == a / "ct.nhdr"
    (a / "labels.nhdr").write_text("NRRD0004\ndata file: labels.raw\n")
    assert find_ct(a).labels == a / "labels.nhdr"
    b = tmp_path / "b"
    b.mkdir()
    (b / "labels.json").write_text("{}")
    for i in range(3):   # scanner exports: no suffix, the DICOM preamble and magic
        (b / f"IM{i:05d}").write_bytes(b"\0" * 128 + b"DICM" + b"\0" * 16)
    assert find_ct(b).volume == b
    c = tmp_path / "c"
    c.mkdir()
    (c / "IM00000").write_bytes(b"\0" * 200)       # not DICOM
    with pytest.raises(FormatError, match="no CT volume.*DICOM files"):
        find_ct(c)


def test_board_needing_more_markers_than_its_dictionary_is_refused():
    # 30 x 30 squares carry 450 markers; DICT_5X5_100 has 100: detection would find nothing, later
    d = {"type": "charuco", "squares": [30, 30], "square_m": 0.03, "marker_m": 0.022, "dictionary": "DICT_5X5_100"}
    with pytest.raises(FormatError, match=r"'squares'.*450 markers.*DICT_5X5_100's 100"):
        BoardSpec.from_json(d, Path("board.json"))
    d["dictionary"] = "DICT_5X5_1000"
    assert BoardSpec.from_json(d, Path("board.json")).squares == (30, 30)


def test_check_reads_the_ct_as_localisation_does(tmp_path):
    """`ugrt phantom check` takes an oblique CT and a label map on a coarser grid, as the pipeline's
    readers do (the label map resampled onto the CT's grid), not the phantom's axis-aligned reader."""
    import SimpleITK as sitk

    write_session_info(tmp_path, SessionInfo(created="2026-01-01T00:00:00+00:00", camera_serial="X1"))
    (tmp_path / "ct").mkdir()
    k, j, i = np.indices((30, 40, 50))
    body = (abs(i - 25) < 15) & (abs(j - 20) < 12) & (abs(k - 15) < 10)

    def image(arr, spacing_mm):
        img = sitk.GetImageFromArray(arr)
        img.SetSpacing(spacing_mm)
        img.SetOrigin((-25.0, -20.0, -37.5))
        img.SetDirection(rot_z(np.radians(12.0)).ravel().tolist())   # oblique: a tilted gantry's frame
        return img

    sitk.WriteImage(image(np.where(body, 40, -1000).astype(np.int16), (1.0, 1.0, 2.5)), str(tmp_path / "ct" / "ct.nii.gz"))
    coarse = body[::2, ::2, ::2].astype(np.uint8)   # the same body on a grid of twice the spacing
    sitk.WriteImage(image(coarse, (2.0, 2.0, 5.0)), str(tmp_path / "ct" / "labels.nii.gz"))
    (tmp_path / "ct" / "labels.json").write_text(json.dumps({"1": "body"}))
    summary = check_session(tmp_path)
    assert summary["ct"] == "50x40x30 @ 1.00x1.00x2.50 mm"
    assert summary["labels"] == "1:body"
