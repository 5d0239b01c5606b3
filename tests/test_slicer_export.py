"""`ugrt localize --slicer DIR`: the files 3D Slicer opens on the planning CT, read back with
independent readers (the PLY and VTK headers parsed here, json, SimpleITK), then loaded by 3D
Slicer's own MRML storage nodes (slicer-core) into a scene beside the planning CT, as a user would.

One small phantom (two views, no calibration stations: the calibration is built from the truth,
which only a test may read) goes through the real `ugrt localize --slicer`; every check reads
the files it wrote. The refusals run on a small plan built here and cost no localisation.
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import chi2

from cli_runner import run_ugrt
from slicer_mrml import SlicerScene, on_skin, vtk_points
from ugrt.calib.result import Calibration, write_calibration
from ugrt.datasets.io import FormatError
from ugrt.datasets.phantom import PhantomConfig, make_phantom
from ugrt.datasets.session import read_session
from ugrt.datasets.truth import read_truth
from ugrt.localize import slicer_export as sx
from ugrt.robot.plan import Plan, PlanTarget, RegistrationQuality, Tumor
from ugrt.robot.transforms import make_T, rot_z

CHI2_3_95 = chi2.ppf(0.95, 3)   # scipy's, not ugrt's own quantile
LPS_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])   # LPS <-> RAS: Slicer's scene is RAS, its files LPS
# The calibration the phantom is localised with: the truth's hand-eye with a graph calibration's
# typical spread (0.05 deg, 0.3 mm per axis), so the targets' 95 % radii are of a real run's size.
HAND_EYE_COV = np.diag([np.radians(0.05) ** 2] * 3 + [0.0003 ** 2] * 3)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """`ugrt localize SESSION -c CAL -o plan.json --slicer slicer` on a small phantom: the folder,
    the plan and its scene (base frame), the truth."""
    root = tmp_path_factory.mktemp("slicer")
    ph = make_phantom(root / "ph", PhantomConfig.small(seed=4, n_views=2, frames_per_view=1, n_stations=0))
    truth = read_truth(ph.truth_dir)
    s = read_session(ph.session_dir)
    cal = write_calibration(root / "calibration.json", Calibration(
        "eye-in-hand", "graph", truth.T_flange_cam, HAND_EYE_COV, None, s.intrinsics,
        depth_scale=truth.depth_scale, depth_offset_m=truth.depth_offset_m, depth_measured=True))
    from ugrt.localize.cli import main
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(sys, "argv", ["ugrt", "localize", str(ph.session_dir), "-c", str(cal),
                                 "-o", str(root / "plan.json"), "--slicer", str(root / "slicer")])
        with pytest.raises(SystemExit) as e:
            main()
    assert (e.value.code or 0) == 0
    plan = json.loads((root / "plan.json").read_text())
    return {"dir": root / "slicer", "plan": plan, "T_base_ct": np.array(plan["T_base_ct"]),
            "scene_base_m": _read_ply(root / "plan_scene.ply")["vertex"][:, :3], "truth": truth,
            "session": ph.session_dir}


# ---- independent readers ------------------------------------------------------------------

def _read_ply(path: Path) -> dict:
    """A binary little-endian PLY of double vertex properties and int faces: its comments and elements."""
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    lines = data[:end].decode().splitlines()
    assert lines[0] == "ply" and lines[1] == "format binary_little_endian 1.0"
    out: dict = {"comments": [ln[len("comment "):] for ln in lines if ln.startswith("comment ")]}
    elements = []
    for ln in lines:
        if ln.startswith("element "):
            _, name, n = ln.split()
            elements.append([name, int(n), []])
        elif ln.startswith("property ") and elements:
            elements[-1][2].append(ln.split()[1:])
    at = end
    for name, n, props in elements:
        if name == "vertex":
            assert all(p[0] == "double" for p in props)
            out["vertex_names"] = [p[1] for p in props]
            out["vertex"] = np.frombuffer(data, "<f8", n * len(props), at).reshape(n, len(props))
            at += n * len(props) * 8
        else:
            assert props == [["list", "uchar", "int", "vertex_indices"]]
            rec = np.frombuffer(data, [("n", "u1"), ("i", "<i4", (3,))], n, at)
            assert np.all(rec["n"] == 3)
            out["face"] = rec["i"].copy()
            at += n * 13
    assert at == len(data)
    return out


def _readvtk_points(path: Path) -> tuple[str, np.ndarray, np.ndarray]:
    """A legacy binary VTK polydata file of points and vertex cells: (header line, points, cells)."""
    data = path.read_bytes()
    at = 0

    def line() -> str:
        nonlocal at
        j = data.index(b"\n", at)
        text, at = data[at:j].decode(), j + 1
        return text

    assert line().startswith("# vtk DataFile Version ")
    header = line()
    assert line() == "BINARY" and line() == "DATASET POLYDATA"
    kind, n, dtype = line().split()
    assert kind == "POINTS" and dtype == "double"
    n = int(n)
    pts = np.frombuffer(data, ">f8", 3 * n, at).reshape(n, 3)
    at += 24 * n
    while data[at:at + 1] == b"\n":
        at += 1
    kind, ncells, size = line().split()
    assert kind == "VERTICES"
    cells = np.frombuffer(data, ">i4", int(size), at).reshape(int(ncells), -1)
    return header, pts, cells


def _markups(d: Path) -> dict:
    doc = json.loads((d / sx.TARGETS_FILE).read_text())
    (m,) = doc["markups"]
    return m


def _to_ct_mm(T_base_ct: np.ndarray, p_base_m) -> np.ndarray:
    p = np.atleast_2d(np.asarray(p_base_m, float))
    return (np.linalg.inv(T_base_ct) @ np.c_[p, np.ones(len(p))].T).T[:, :3] * 1000.0


def _plan_points(plan: dict) -> list[dict]:
    """The plan's tumour and targets, as the export should list them."""
    out = [{"name": "tumour", "status": "tumour", **plan["tumor"]}] if plan["tumor"] is not None else []
    for t in plan["targets"]:
        status = t["status"] + (f": {t['message']}" if t["status"] == "refused" and t["message"] else "")
        out.append({"name": t["name"], "status": status, "base_m": t["base_m"], "cov_m2": t["cov_m2"]})
    return out


# ---- the files ----------------------------------------------------------------------------

def test_scan_is_the_plans_scene_mapped_into_the_ct_in_millimetres(run):
    header, pts, cells = _readvtk_points(run["dir"] / sx.SCAN_FILE)
    # Slicer takes the first SPACE= it finds (RAS before LPS): only LPS may be there
    assert "SPACE=LPS" in header and "SPACE=RAS" not in header and "millimetres" in header
    expected = _to_ct_mm(run["T_base_ct"], run["scene_base_m"])
    assert pts.shape == expected.shape
    np.testing.assert_allclose(pts, expected, rtol=0, atol=1e-9)
    # one vertex cell a point: what makes Slicer draw them
    assert np.array_equal(cells, np.c_[np.ones(len(pts), int), np.arange(len(pts))])


def test_markups_are_the_plans_points_in_the_ct_and_hold_the_truth(run):
    m = _markups(run["dir"])
    assert m["type"] == "Fiducial" and m["coordinateSystem"] == "LPS" and m["coordinateUnits"] == "mm"
    want = _plan_points(run["plan"])
    cps = m["controlPoints"]
    assert [c["label"] for c in cps] == [p["name"] for p in want]
    statuses = set()
    for c, p in zip(cps, want):
        np.testing.assert_allclose(c["position"], _to_ct_mm(run["T_base_ct"], p["base_m"])[0], rtol=0, atol=1e-9)
        got = re.fullmatch(r"95 % radius ([0-9.]+) mm; status (.+)", c["description"])
        assert got, c["description"]
        radius = np.sqrt(CHI2_3_95 * np.linalg.eigvalsh(np.array(p["cov_m2"])).max()) * 1000.0
        assert abs(float(got.group(1)) - radius) <= 0.0005, c["label"]
        assert got.group(2) == p["status"], c["label"]
        statuses.add(p["status"].split(":")[0])
    assert {"tumour", "planned", "refused"} <= statuses   # every kind of point is in this plan

    # Against the truth: the CT point each markup sits on (the planned marker, the tumour's label
    # centroid) is where the truth's CT holds it, and where the arm will go (the plan's base point)
    # lands on the true anatomy within the point's 95 % radius.
    truth = run["truth"]
    true_ct = {t.name: t.ct_m for t in truth.targets} | {"tumour": truth.tumor_ct_m}
    radius = {c["label"]: float(re.search(r"radius ([0-9.]+)", c["description"]).group(1)) for c in cps}
    lands = {p["name"]: _to_ct_mm(truth.T_base_ct, p["base_m"])[0] for p in want}
    checked = 0
    for c in cps:
        if c["label"] in true_ct:
            assert np.linalg.norm(np.array(c["position"]) - 1000.0 * true_ct[c["label"]]) < radius[c["label"]]
            checked += 1
        assert np.linalg.norm(np.array(c["position"]) - lands[c["label"]]) < radius[c["label"]], c["label"]
    assert checked == len(truth.targets) + 1


def test_ellipsoids_are_each_points_95_percent_surface_in_ct_millimetres(run):
    ply = _read_ply(run["dir"] / sx.ELLIPSOIDS_FILE)
    assert ply["comments"][0] == "SPACE=LPS" and not any("SPACE=RAS" in c for c in ply["comments"])
    assert ply["vertex_names"] == ["x", "y", "z", "nx", "ny", "nz"]
    want = _plan_points(run["plan"])
    V, N, F = ply["vertex"][:, :3], ply["vertex"][:, 3:], ply["face"]
    n = len(V) // len(want)
    assert n * len(want) == len(V) and len(F) % len(want) == 0
    assert any(c.endswith(", ".join(p["name"] for p in want)) for c in ply["comments"])
    R = run["T_base_ct"][:3, :3]
    per = len(F) // len(want)
    for k, p in enumerate(want):
        mean = _to_ct_mm(run["T_base_ct"], p["base_m"])[0]
        C = R.T @ np.array(p["cov_m2"]) @ R * 1e6        # R_ct_base C_base R_ct_base^T, mm^2
        d = V[k * n:(k + 1) * n] - mean
        m2 = np.einsum("ij,jk,ik->i", d, np.linalg.inv(C), d)
        np.testing.assert_allclose(m2, CHI2_3_95, rtol=1e-9, err_msg=p["name"])
        # its own faces, wound outward, with outward unit normals
        f = F[k * per:(k + 1) * per] - k * n
        assert f.min() == 0 and f.max() == n - 1
        a, b, c = (V[k * n:(k + 1) * n][f[:, i]] for i in range(3))
        assert np.all(np.einsum("ij,ij->i", np.cross(b - a, c - a), (a + b + c) / 3 - mean) > 0), p["name"]
        nk = N[k * n:(k + 1) * n]
        np.testing.assert_allclose(np.linalg.norm(nk, axis=1), 1.0, rtol=1e-12)
        assert np.all(np.einsum("ij,ij->i", nk, d) > 0), p["name"]


def test_transform_file_is_the_resampling_transform_slicer_inverts(run):
    import SimpleITK as sitk

    path = run["dir"] / sx.TRANSFORM_FILE
    assert "AffineTransform_double_3_3" in path.read_text()   # a class Slicer's converter reads as linear
    tx = sitk.ReadTransform(str(path))
    T = run["T_base_ct"]
    # ITK's resampling direction, fixed = CT, moving = base: a CT point (mm) -> the base frame (mm)
    ct_mm = np.array(_markups(run["dir"])["controlPoints"][0]["position"])
    np.testing.assert_allclose(tx.TransformPoint(ct_mm.tolist()), (T[:3, :3] @ ct_mm / 1000.0 + T[:3, 3]) * 1000.0,
                               rtol=0, atol=1e-9)
    # What Slicer makes of it (vtkMRMLTransformStorageNode: the file is the node's "from parent",
    # converted LPS -> RAS): its "to parent" is the inverse, and it moves the base-frame scene (mm,
    # read as LPS) onto the scan the export put in the CT.
    aff = sitk.AffineTransform(tx)
    M = np.eye(4)
    M[:3, :3] = np.array(aff.GetMatrix()).reshape(3, 3)
    M[:3, 3] = np.array(aff.GetTranslation()) + np.array(aff.GetCenter()) - M[:3, :3] @ np.array(aff.GetCenter())
    to_parent_ras = np.linalg.inv(LPS_RAS @ M @ LPS_RAS)
    scene_ras = (LPS_RAS @ np.c_[run["scene_base_m"] * 1000.0, np.ones(len(run["scene_base_m"]))].T)
    _, scan_ct_mm, _ = _readvtk_points(run["dir"] / sx.SCAN_FILE)
    np.testing.assert_allclose((LPS_RAS @ to_parent_ras @ scene_ras).T[:, :3], scan_ct_mm, rtol=0, atol=1e-6)


def test_readme_and_marker_name_every_file(run):
    names = sorted(p.name for p in run["dir"].iterdir())
    assert names == sorted([*sx.FILES, sx.MARKER])
    readme = (run["dir"] / sx.README_FILE).read_text()
    for f in sx.FILES[:-1]:
        assert f in readme, f
    assert "millimetres" in readme and "LPS" in readme and "Add Data" in readme
    assert json.loads((run["dir"] / sx.MARKER).read_text())["files"] == list(sx.FILES)


# ---- loaded by 3D Slicer itself (slicer-core's MRML storage nodes, RAS scene) --------------

def _ras(p_lps: np.ndarray) -> np.ndarray:
    return np.asarray(p_lps, float) @ LPS_RAS[:3, :3]


def test_slicer_draws_the_scan_on_the_skin_of_the_planning_ct(run):
    sl = SlicerScene()
    scan_ras = sl.model_points_ras(run["dir"] / sx.SCAN_FILE)
    np.testing.assert_allclose(scan_ras, _ras(_to_ct_mm(run["T_base_ct"], run["scene_base_m"])), rtol=0, atol=1e-6)
    # The CT as Slicer loads it (its own NIfTI reading and RAS geometry, not ugrt's): the scan lies
    # on its skin. A scan read with its axes flipped (RAS for LPS) or 5 mm off does not.
    hu, ras_to_ijk = sl.volume(run["session"] / "ct" / "ct.nii.gz")
    n_inside, share = on_skin(hu, ras_to_ijk, scan_ras, every=5)
    assert n_inside > 0.5 * len(scan_ras) and share > 0.97, (n_inside, share)
    assert on_skin(hu, ras_to_ijk, _ras(scan_ras), every=5)[1] < 0.2
    assert on_skin(hu, ras_to_ijk, scan_ras + [0.0, 5.0, 0.0], every=5)[1] < 0.5


def test_slicer_puts_the_markups_on_the_planners_own_ct_targets(run):
    sl = SlicerScene()
    got = sl.markups(run["dir"] / sx.TARGETS_FILE)
    want = _plan_points(run["plan"])
    assert [g[0] for g in got] == [p["name"] for p in want]
    for (label, p_ras, description), p in zip(got, want):
        np.testing.assert_allclose(p_ras, _ras(_to_ct_mm(run["T_base_ct"], p["base_m"])[0]), rtol=0, atol=1e-6)
        assert description.endswith(f"status {p['status']}"), label
    # The planner's markups (the session's ct/targets.mrk.json), loaded by Slicer the same way: a
    # planned target shows exactly on the point that was marked.
    marked = {label: p for label, p, _ in sl.markups(run["session"] / "ct" / "targets.mrk.json")}
    assert set(marked) <= {g[0] for g in got}
    planned = [(label, p) for (label, p, _), w in zip(got, want) if w["status"] == "planned" and label in marked]
    assert planned
    for label, p_ras in planned:
        np.testing.assert_allclose(p_ras, marked[label], rtol=0, atol=1e-6, err_msg=label)


def test_slicer_shows_each_95_percent_ellipsoid_around_its_markup(run):
    sl = SlicerScene()
    V = sl.model_points_ras(run["dir"] / sx.ELLIPSOIDS_FILE)
    marks = sl.markups(run["dir"] / sx.TARGETS_FILE)
    want = _plan_points(run["plan"])
    n = len(V) // len(want)
    assert n * len(want) == len(V)
    R = run["T_base_ct"][:3, :3]
    flip = LPS_RAS[:3, :3]
    for k, ((label, centre_ras, _), p) in enumerate(zip(marks, want)):
        C_ras = flip @ (R.T @ np.array(p["cov_m2"]) @ R * 1e6) @ flip
        d = V[k * n:(k + 1) * n] - centre_ras
        m2 = np.einsum("ij,jk,ik->i", d, np.linalg.inv(C_ras), d)
        # Slicer keeps the PLY's doubles as floats: each coordinate rounded by up to half a float32
        # ulp of the largest, which moves the point's Mahalanobis radius by at most this much
        worst = np.sqrt(3) * np.finfo(np.float32).eps / 2 * np.abs(V).max()
        bound = 2 * worst / (np.sqrt(CHI2_3_95) * np.sqrt(np.linalg.eigvalsh(C_ras).min()))
        np.testing.assert_allclose(m2, CHI2_3_95, rtol=2 * bound, err_msg=label)


def test_slicer_moves_a_base_frame_model_onto_the_scan_under_the_transform(run, tmp_path):
    sl = SlicerScene()
    tx = sl.load(sl.sc.vtkMRMLLinearTransformNode(), sl.sc.vtkMRMLTransformStorageNode(),
                 run["dir"] / sx.TRANSFORM_FILE)
    # What the README tells a user: a base-frame model in millimetres, axes read as LPS, put under
    # the transform and hardened, lands where the export's scan lies in the CT.
    base = tmp_path / "scene_base_mm.vtk"
    base.write_bytes(sx.vtk_points_bytes(run["scene_base_m"] * 1000.0, "SPACE=LPS base frame, millimetres"))
    model = sl.load(sl.sc.vtkMRMLModelNode(), sl.sc.vtkMRMLModelStorageNode(), base)
    model.SetAndObserveTransformNodeID(tx.GetID())
    model.HardenTransform()
    np.testing.assert_allclose(vtk_points(model.GetPolyData()), sl.model_points_ras(run["dir"] / sx.SCAN_FILE),
                               rtol=0, atol=1e-6)

# ---- the folder: refusals, replacement, nothing partial -----------------------------------

def _plan() -> Plan:
    T = make_T(rot_z(0.3), [0.4, -0.1, 0.2])
    cov = np.diag([1e-7, 2e-7, 4e-7])
    targets = [PlanTarget("R1-1", np.array([0.42, -0.08, 0.3]), cov, np.array([0.0, 0.0, 1.0]), status="planned")]
    return Plan(np.eye(4), T, np.eye(6) * 1e-8, Tumor(T[:3, 3].copy(), cov), targets, RegistrationQuality(0.9, 4e-4))


SCAN = np.array([[0.40, -0.1, 0.25], [0.41, -0.1, 0.25], [0.40, -0.09, 0.25]])


def _leftovers(parent: Path) -> list[str]:
    return sorted(p.name for p in parent.iterdir() if p.name.startswith("."))


def test_refuses_a_file_and_a_folder_it_did_not_write(tmp_path):
    f = tmp_path / "slicer.txt"
    f.write_text("mine")
    with pytest.raises(FormatError, match="is a file"):
        sx.write_slicer_export(f, _plan(), SCAN)
    assert f.read_text() == "mine"
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep")
    with pytest.raises(FormatError, match="did not write"):
        sx.write_slicer_export(mine, _plan(), SCAN)
    assert sorted(p.name for p in mine.iterdir()) == ["notes.txt"]
    assert _leftovers(tmp_path) == []


def test_replaces_its_own_export_but_not_one_holding_a_users_files(tmp_path):
    d = tmp_path / "slicer"
    d.mkdir()                                      # an empty folder: nothing to lose
    sx.write_slicer_export(d, _plan(), SCAN)
    first = (d / sx.SCAN_FILE).read_bytes()
    sx.write_slicer_export(d, _plan(), SCAN[:2])   # a previous export: replaced whole
    assert (d / sx.SCAN_FILE).read_bytes() != first and len(_readvtk_points(d / sx.SCAN_FILE)[1]) == 2
    assert _leftovers(tmp_path) == []
    (d / "scene.mrml").write_text("a Slicer scene saved here")
    with pytest.raises(FormatError, match=r"holds files ugrt did not write \(scene.mrml\)"):
        sx.write_slicer_export(d, _plan(), SCAN)
    assert (d / "scene.mrml").is_file() and len(_readvtk_points(d / sx.SCAN_FILE)[1]) == 2


def test_a_failure_leaves_no_partial_folder_and_the_previous_export_whole(tmp_path, monkeypatch):
    def broken(path, T):
        raise OSError(28, "No space left on device", str(path))

    monkeypatch.setattr(sx, "write_itk_transform", broken)
    d = tmp_path / "slicer"
    with pytest.raises(OSError):
        sx.write_slicer_export(d, _plan(), SCAN)
    assert not d.exists() and _leftovers(tmp_path) == []
    monkeypatch.undo()
    sx.write_slicer_export(d, _plan(), SCAN)
    before = {p.name: p.read_bytes() for p in d.iterdir()}
    monkeypatch.setattr(sx, "write_itk_transform", broken)
    with pytest.raises(OSError):
        sx.write_slicer_export(d, _plan(), SCAN[:2])
    assert {p.name: p.read_bytes() for p in d.iterdir()} == before and _leftovers(tmp_path) == []


def _refused_at_once(monkeypatch, capsys, target: Path | str, *args, says: tuple[str, ...] = ()) -> str:
    code, _, err = run_ugrt(monkeypatch, capsys, *args)
    assert code == 2, err
    said = err.strip()
    assert len(said.splitlines()) == 1 and "Traceback" not in said, said
    assert str(target) in said, said
    for words in says:
        assert words in said, said
    if not says:
        assert "is a file" in said or "did not write" in said, said
    return said


@pytest.mark.parametrize("what", ["file", "folder"])
def test_cli_localize_refuses_before_any_work(tmp_path, monkeypatch, capsys, what):
    target = tmp_path / "out"
    if what == "file":
        target.write_text("mine")
    else:
        target.mkdir()
        (target / "notes.txt").write_text("keep")
    # neither the session nor the calibration exists: only a refusal that comes first names the folder
    _refused_at_once(monkeypatch, capsys, target, "localize", tmp_path / "no-session", "-c", tmp_path / "no-cal.json",
                     "-o", tmp_path / "plan.json", "--slicer", target)
    assert not (tmp_path / "plan.json").exists()


def test_cli_demo_refuses_a_slicer_folder_it_did_not_write_before_any_work(tmp_path, monkeypatch, capsys):
    target = tmp_path / "demo" / "slicer"
    target.mkdir(parents=True)
    (target / "notes.txt").write_text("keep")
    _refused_at_once(monkeypatch, capsys, target, "demo", "--out", tmp_path / "demo")
    assert sorted(p.name for p in (tmp_path / "demo").iterdir()) == ["slicer"]


def _no_demo(*a, **k):
    raise AssertionError("the demo started: the refusal must come first")


@pytest.mark.parametrize("slicer, plan, says", [
    ("run1", "run1/plan.json", "would hold the plan (-o) run1/plan.json"),
    ("all", "all/run1/plan.json", "would hold the plan (-o) all/run1/plan.json"),   # the plan's folder's folder
    ("run1/../run1", "run1/plan.json", "would hold the plan (-o) run1/plan.json"),  # the same, spelled otherwise
    ("run1/plan.json", "run1/plan.json", "is also the plan (-o) run1/plan.json"),
    ("run1/plan_scene.ply", "run1/plan.json", "is also the plan's scene (-o) run1/plan_scene.ply"),
    ("run1/plan.json/slicer", "run1/plan.json", "would sit inside the plan (-o) run1/plan.json"),
])
def test_cli_localize_refuses_a_slicer_folder_holding_the_plan_before_any_work(tmp_path, monkeypatch, capsys,
                                                                               slicer, plan, says):
    # The export replaces its folder whole: checked only at the end of the run, "-o run1/plan.json
    # --slicer run1" failed after the whole localisation, plan.json and its scene left in run1/,
    # and every re-run refused. Relative paths, as typed.
    monkeypatch.chdir(tmp_path)
    _refused_at_once(monkeypatch, capsys, slicer, "localize", "no-session", "-c", "no-cal.json",
                     "-o", plan, "--slicer", slicer, says=("--slicer", says))
    assert list(tmp_path.iterdir()) == []


def test_cli_localize_refuses_a_slicer_folder_holding_the_rerun_recording(tmp_path, monkeypatch, capsys):
    from ugrt.localize import visualize
    monkeypatch.setattr(visualize, "rerun_available", lambda: True)   # its own check comes first without rerun
    _refused_at_once(monkeypatch, capsys, tmp_path / "run1", "localize", tmp_path / "no-session", "-c",
                     tmp_path / "no-cal.json", "-o", tmp_path / "plan.json", "--rrd", tmp_path / "run1" / "run.rrd",
                     "--slicer", tmp_path / "run1", says=("--slicer", "would hold the rerun recording (--rrd)"))
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("slicer", [".", "..", "$HOME"])
def test_refuses_the_current_folder_its_parents_and_home(tmp_path, monkeypatch, capsys, slicer):
    # From inside an empty folder, "--slicer ." passed, then the swap failed (EBUSY: "." cannot be
    # renamed) and left a hidden ..old.* folder behind, so that every later run was refused.
    here = tmp_path / "here"
    here.mkdir()
    monkeypatch.chdir(here)
    home = tmp_path / "home"
    home.mkdir()
    monkeypatch.setenv("HOME", str(home))
    target = str(home) if slicer == "$HOME" else slicer
    what = "home folder" if slicer == "$HOME" else "current folder"
    with pytest.raises(FormatError, match=what):
        sx.write_slicer_export(target, _plan(), SCAN)
    _refused_at_once(monkeypatch, capsys, target, "localize", "no-session", "-c", "no-cal.json",
                     "-o", tmp_path / "out" / "plan.json", "--slicer", target, says=(what,))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["here", "home"]
    assert list(here.iterdir()) == [] and list(home.iterdir()) == []


def test_cli_demo_refuses_a_slicer_folder_that_is_the_current_one(tmp_path, monkeypatch, capsys):
    here = tmp_path / "demo" / "slicer"
    here.mkdir(parents=True)
    monkeypatch.chdir(here)
    monkeypatch.setattr("ugrt.localize.demo.run_demo", _no_demo)
    _refused_at_once(monkeypatch, capsys, "../slicer", "demo", "--out", "..", says=("current folder",))
    assert list(here.iterdir()) == [] and list(here.parent.iterdir()) == [here]


@pytest.mark.parametrize("fails", ["aside", "into place"])
def test_a_failed_swap_leaves_the_previous_export_whole_and_nothing_aside(tmp_path, monkeypatch, fails):
    d = tmp_path / "slicer"
    sx.write_slicer_export(d, _plan(), SCAN)
    before = {p.name: p.read_bytes() for p in d.iterdir()}
    rename = sx.os.rename

    def busy(src, dst):
        moving = Path(src) == d if fails == "aside" else Path(src).name.startswith(".slicer.tmp.")   # the new one in
        if moving:
            raise OSError(16, "Device or resource busy", str(src), None, str(dst))
        rename(src, dst)

    monkeypatch.setattr(sx.os, "rename", busy)
    with pytest.raises(OSError, match="busy"):
        sx.write_slicer_export(d, _plan(), SCAN[:2])
    monkeypatch.undo()
    assert {p.name: p.read_bytes() for p in d.iterdir()} == before and _leftovers(tmp_path) == []
