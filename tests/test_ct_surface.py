"""CT -> body surface, outward normals, tumour, skin targets; `ugrt ct extract`."""

from __future__ import annotations

import json

import numpy as np
import pytest
from slicer_mrml import SlicerScene
from test_registration_world import A_M, B_M, make_ct

from ugrt.datasets.markups import Markup, write_mrk_json
from ugrt.registration.ct_io import Volume, read_volume, write_volume
from ugrt.registration.ct_surface import extract_ct_model, tumour_stats


@pytest.fixture(scope="module")
def ct_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("ct")
    hu, lab = make_ct(spacing=(0.0025, 0.0025, 0.004))
    write_volume(d / "ct.nrrd", hu)
    write_volume(d / "labels.nii.gz", Volume(lab.array, lab.spacing_m, lab.origin_m, lab.direction))
    (d / "labels.json").write_text(json.dumps({"1": "body", "2": "tumor"}))
    return d


def _ellipse_error(p):
    """Distance-like error of side points (|x| large, flat back excluded) from the analytic ellipse."""
    sel = (np.abs(p[:, 2]) < 0.08) & (np.abs(p[:, 1]) < 0.05) & (np.abs(p[:, 0]) > 0.1)
    x_true = A_M * np.sqrt(1 - (p[sel, 1] / B_M) ** 2)
    return np.abs(np.abs(p[sel, 0]) - x_true)


def test_surface_from_hu_is_subvoxel_and_outward(ct_files):
    m = extract_ct_model(ct_files / "ct.nrrd")
    err = _ellipse_error(m.points_ct)
    assert len(err) > 100 and np.median(err) < 0.5e-3       # voxels are 2.5 mm
    c = m.points_ct.mean(axis=0)
    assert np.mean(np.einsum("ij,ij->i", m.normals_ct, m.points_ct - c) > 0) > 0.97
    # the couch (a slab below the flat back) is not part of the body surface
    assert m.points_ct[:, 1].max() < 0.8 * B_M + 0.004
    assert m.tumour_centroid_ct is None and m.targets == []


def test_tumour_and_skin_point_above_it(ct_files):
    m = extract_ct_model(ct_files / "ct.nrrd", ct_files / "labels.nii.gz", {1: "body", 2: "tumor"})
    np.testing.assert_allclose(m.tumour_centroid_ct, [0.03, -0.02, -0.01], atol=1.5e-3)
    assert np.all(np.abs(m.tumour_extent_m - 0.024) < 0.006)
    (t,) = m.targets
    assert t.source == "above-tumour"
    # straight anterior (-y in LPS) of the tumour, on the skin
    np.testing.assert_allclose(t.ct_m[[0, 2]], m.tumour_centroid_ct[[0, 2]], atol=1e-6)
    assert t.ct_m[1] < -0.09 and t.normal_ct[1] < -0.8


def test_targets_from_markups_and_fcsv(ct_files, tmp_path):
    write_mrk_json(tmp_path / "t.mrk.json", [Markup("R1-1", np.array([0.0, -B_M, 0.0]))])
    m = extract_ct_model(ct_files / "ct.nrrd", targets=tmp_path / "t.mrk.json")
    assert [t.name for t in m.targets] == ["R1-1"]
    np.testing.assert_allclose(m.targets[0].ct_m, [0.0, -B_M, 0.0])
    assert m.targets[0].normal_ct[1] < -0.9
    # legacy .fcsv in RAS mm
    (tmp_path / "t.fcsv").write_text("# Markups fiducial file version = 4.11\n# CoordinateSystem = RAS\n"
                                     "# columns = id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,desc,associatedNodeID\n"
                                     f"1,-10.0,{B_M * 1000:.1f},0,0,0,0,1,1,1,0,F-1,,\n")
    m2 = extract_ct_model(ct_files / "ct.nrrd", targets=tmp_path / "t.fcsv")
    np.testing.assert_allclose(m2.targets[0].ct_m, [0.010, -B_M, 0.0], atol=1e-9)


def test_label_only_surface(ct_files):
    m = extract_ct_model(None, ct_files / "labels.nii.gz", {1: "body", 2: "tumor"})
    assert np.median(_ellipse_error(m.points_ct)) < 1.0e-3
    assert m.tumour_centroid_ct is not None


def test_cli_ct_extract(ct_files, tmp_path):
    from typer.testing import CliRunner

    from ugrt.localize.cli import app

    r = CliRunner().invoke(app, ["ct", "extract", str(ct_files / "ct.nrrd"), "--labels", str(ct_files / "labels.nii.gz"),
                                 "-o", str(tmp_path / "out")])
    assert r.exit_code == 0, r.output
    doc = json.loads((tmp_path / "out" / "ct_model.json").read_text())
    assert doc["tumor"] is not None and len(doc["targets"]) == 1
    import open3d as o3d
    mesh = o3d.io.read_triangle_mesh(str(tmp_path / "out" / "surface.ply"))
    assert len(mesh.triangles) > 1000
    assert "surface_mm.ply" in " ".join(r.output.split())     # the listing names the Slicer file


def _ply_comments(path) -> list[str]:
    head = path.read_bytes().split(b"end_header\n", 1)[0].decode("ascii")
    return [ln[len("comment "):] for ln in head.splitlines() if ln.startswith("comment ")]


def test_surface_plys_say_frame_and_units_and_slicers_is_in_mm(ct_files, tmp_path):
    """surface.ply: CT frame (LPS), metres, as ugrt's other files; surface_mm.ply: the same mesh in
    millimetres with the comment 3D Slicer reads its axes from (it takes PLY coordinates as mm)."""
    import open3d as o3d

    from ugrt.datasets.ply import read_ply
    from ugrt.registration.ct_surface import write_ct_model

    m = extract_ct_model(ct_files / "ct.nrrd")
    ply, _ = write_ct_model(tmp_path, m)
    mm = tmp_path / "surface_mm.ply"
    metres, milli = _ply_comments(ply), _ply_comments(mm)
    assert any("LPS" in c and "metres" in c for c in metres)
    assert not any("SPACE=" in c for c in metres)   # Slicer would place it silently, 1000x too small
    assert milli[0] == "SPACE=LPS" and any("millimetres" in c for c in milli)
    a, b = read_ply(ply), read_ply(mm)                # ugrt's own reader
    np.testing.assert_array_equal(a.vertices, m.vertices_ct)
    np.testing.assert_array_equal(a.triangles, m.triangles)
    np.testing.assert_allclose(b.vertices, 1000.0 * m.vertices_ct, rtol=1e-15)
    np.testing.assert_array_equal(b.triangles, a.triangles)
    c = m.vertices_ct.mean(axis=0)
    assert np.mean(np.einsum("ij,ij->i", a.normals, a.vertices - c) > 0) > 0.97   # outward, as the model's
    o_m, o_mm = o3d.io.read_triangle_mesh(str(ply)), o3d.io.read_triangle_mesh(str(mm))
    np.testing.assert_allclose(np.asarray(o_mm.vertices), 1000.0 * np.asarray(o_m.vertices), rtol=1e-15)
    np.testing.assert_array_equal(np.asarray(o_m.vertex_normals), a.normals)
    first = ply.read_bytes()
    write_ct_model(tmp_path, m)
    assert ply.read_bytes() == first                  # deterministic bytes

    # 3D Slicer itself (its scene is RAS): the mesh where Slicer's model reader puts it, in the frame
    # Slicer's volume reader puts the CT in; both are ugrt's CT frame, so the mesh lies on the CT
    sl = SlicerScene()
    mm_ras = 1000.0 * m.vertices_ct * [-1.0, -1.0, 1.0]
    np.testing.assert_allclose(sl.model_points_ras(mm), mm_ras, rtol=0,
                               atol=np.finfo(np.float32).eps * np.abs(mm_ras).max())   # Slicer keeps floats
    hu, ras_to_ijk = sl.volume(ct_files / "ct.nrrd")
    ct = read_volume(ct_files / "ct.nrrd")
    np.testing.assert_array_equal(hu, ct.array)
    np.testing.assert_allclose(np.linalg.inv(ras_to_ijk), np.diag([-1.0, -1.0, 1.0, 1.0]) @ np.diag([1e3] * 3 + [1])
                               @ ct.index_to_ct, rtol=0, atol=1e-9)


def _fat_sphere_ct(radius_m: float, spacing=(0.001, 0.001, 0.0025), hu_in: float = -90.0) -> Volume:
    """A sphere of fat (-90 HU) in air at clinical spacing, edges as box-filter partial volume."""
    sp = np.asarray(spacing, float)
    n = np.ceil(2 * (radius_m + 0.012) / sp).astype(int)
    axes = [(np.arange(k) - (k - 1) / 2) * s for k, s in zip(n, sp)]
    X, Y, Z = np.meshgrid(*axes, indexing="ij")
    r = np.sqrt(X ** 2 + Y ** 2 + Z ** 2)
    nrm = np.stack([X, Y, Z]) / np.maximum(r, 1e-12)
    w = np.abs(nrm[0]) * sp[0] + np.abs(nrm[1]) * sp[1] + np.abs(nrm[2]) * sp[2]   # voxel extent along the normal
    frac = np.clip(0.5 - (r - radius_m) / w, 0.0, 1.0)
    hu = (-1000.0 + (hu_in + 1000.0) * frac).transpose(2, 1, 0).astype(np.float32)  # [k, j, i]
    origin = np.array([a[0] for a in axes])
    return Volume(hu, sp, origin, np.eye(3))


def test_skin_level_is_half_way_between_tissue_and_air(tmp_path):
    # Fat under the skin puts the half-way level at -545 HU; a fixed -500 puts the surface inside.
    from ugrt.registration.ct_surface import CTSurfaceConfig

    R = 0.05
    write_volume(tmp_path / "sphere.nii.gz", _fat_sphere_ct(R))
    bias = {}
    for name, cfg in (("measured", CTSurfaceConfig()), ("fixed -500", CTSurfaceConfig(iso_hu=-500.0))):
        m = extract_ct_model(tmp_path / "sphere.nii.gz", config=cfg)
        c = m.vertices_ct.mean(axis=0)
        bias[name] = float(np.mean(np.linalg.norm(m.vertices_ct - c, axis=1)) - R)
    assert abs(bias["measured"]) < 0.01e-3, bias
    assert bias["fixed -500"] < -0.03e-3, bias        # the old level: tens of microns inside


def test_skin_level_is_the_same_on_a_mirrored_grid():
    # The same sphere stored with its i axis reversed (direction determinant -1, as DICOM
    # converters often write): marching cubes winds the other way, the level must not change.
    from ugrt.registration.ct_surface import half_max_level

    v = _fat_sphere_ct(0.05)
    d = np.diag([-1.0, 1.0, 1.0])
    origin = v.origin_m + np.array([(v.array.shape[2] - 1) * v.spacing_m[0], 0.0, 0.0])
    mirrored = Volume(v.array[:, :, ::-1].copy(), v.spacing_m, origin, d)
    assert np.allclose(mirrored.ijk_to_ct([[0.0, 0.0, 0.0]]), v.ijk_to_ct([[v.array.shape[2] - 1.0, 0.0, 0.0]]))
    mask = v.array > -700.0
    level = half_max_level(v, mask)
    assert level < -530.0, level                        # fat in air: half way is about -545, not -500
    assert half_max_level(mirrored, mask[:, :, ::-1]) == pytest.approx(level, abs=0.5)


@pytest.mark.parametrize("spacing_mm", [(1.0, 1.0, 2.5), (0.8, 1.2, 3.0)])
def test_tumour_centroid_covariance_matches_the_voxel_grid(spacing_mm):
    # An ellipsoidal tumour sampled at 80 random sub-voxel positions of the grid: the labelled
    # centroid's errors must be as large as its covariance says, axis by axis (1 when right;
    # the bounds allow the sampling noise of 80 errors and of the covariance's own estimate).
    rng = np.random.default_rng(0)
    spacing = np.array(spacing_mm) * 1e-3
    k, j, i = np.mgrid[0:20, 0:40, 0:48].astype(float)
    centres = np.stack([i, j, k], axis=-1) * spacing
    z2 = []
    for _ in range(80):
        c = np.array([0.02, 0.024, 0.03]) + rng.uniform(-0.5, 0.5, 3) * spacing
        lab = (np.linalg.norm((centres - c) / [1.0, 1.2, 0.9], axis=-1) <= 0.011).astype(np.int16)
        st = tumour_stats(Volume(lab, spacing, np.zeros(3), np.eye(3), names={1: "tumour"}))
        z2.append((st[0] - c) ** 2 / np.diag(st[4]))
    z2 = np.mean(z2, axis=0)
    assert np.all((z2 > 0.5) & (z2 < 2.0)), z2


def _slab_ct(a_mm=75.0, b_mm=50.0, fov_mm=180.0, couch=None, sp_mm=2.0, n_slices=8) -> Volume:
    """An elliptic cylinder of water in air, cut by the scan range at both ends (every slice full);
    couch: None, "posterior" (supine) or "anterior" (prone), a 16 mm slab across the whole field."""
    n_i, n_j = int(fov_mm / sp_mm), int((2 * b_mm + 40) / sp_mm)
    x = (np.arange(n_i) - (n_i - 1) / 2) * sp_mm
    y = (np.arange(n_j) - (n_j - 1) / 2) * sp_mm
    inside = (x[None, :] / a_mm) ** 2 + (y[:, None] / b_mm) ** 2 <= 1.0
    hu = np.where(inside, 0.0, -1000.0)
    if couch == "posterior":
        inside &= y[:, None] < 0.8 * b_mm          # flat back resting on the couch top
        hu = np.where(inside, 0.0, -1000.0)
        hu[(y > 0.8 * b_mm) & (y < 0.8 * b_mm + 16), :] = 300.0
    elif couch == "anterior":
        inside &= y[:, None] > -0.8 * b_mm
        hu = np.where(inside, 0.0, -1000.0)
        hu[(y < -0.8 * b_mm) & (y > -0.8 * b_mm - 16), :] = 300.0
    arr = np.repeat(hu[None], n_slices, axis=0).astype(np.float32)
    sp = np.array([sp_mm, sp_mm, 2.5]) * 1e-3
    return Volume(arr, sp, np.array([x[0], y[0], 0.0]) * 1e-3, np.eye(3))


def _y_range_mm(vol: Volume, mask: np.ndarray) -> tuple[float, float]:
    rows = np.flatnonzero(mask.any(axis=(0, 2)))
    y = (vol.origin_m[1] + rows * vol.spacing_m[1]) * 1000.0
    return float(y.min()), float(y.max())


def test_couchless_body_filling_the_field_of_view_keeps_its_back():
    # 150 mm wide in a 180 mm field, cut by the scan range: wide and long, but no row of it is
    # wider than the body itself, so nothing is couch (the coverage rule cut it at y = 0).
    from ugrt.registration.ct_surface import CTSurfaceConfig, body_mask

    ct = _slab_ct()
    lo, hi = _y_range_mm(ct, body_mask(ct, None, CTSurfaceConfig()))
    assert lo < -48 and hi > 48, (lo, hi)


def test_arms_beside_the_torso_are_not_a_couch():
    # rows through the arms are wider than the torso, but with air between arm and body
    from ugrt.registration.ct_surface import CTSurfaceConfig, body_mask

    ct = _slab_ct(fov_mm=300.0)
    x = ct.origin_m[0] * 1e3 + np.arange(ct.array.shape[2]) * ct.spacing_m[0] * 1e3
    y = ct.origin_m[1] * 1e3 + np.arange(ct.array.shape[1]) * ct.spacing_m[1] * 1e3
    arms = ((np.abs(x[None, :]) - 105.0) ** 2 + (y[:, None] - 25.0) ** 2) <= 18.0 ** 2
    ct.array[:, arms] = 0.0
    lo, hi = _y_range_mm(ct, body_mask(ct, None, CTSurfaceConfig()))
    assert lo < -48 and hi > 48, (lo, hi)


@pytest.mark.parametrize("side", ["posterior", "anterior"])
def test_couch_is_dropped_on_either_side(side):
    from ugrt.registration.ct_surface import CTSurfaceConfig, body_mask

    ct = _slab_ct(couch=side)
    lo, hi = _y_range_mm(ct, body_mask(ct, None, CTSurfaceConfig()))
    if side == "posterior":
        assert lo < -48 and hi < 0.8 * 50 + 1, (lo, hi)
    else:
        assert hi > 48 and lo > -0.8 * 50 - 1, (lo, hi)


def test_tumour_on_the_volume_edge_is_refused():
    # a label map on the CT's own grid: a tumour reaching the last slice goes on beyond the scan
    from ugrt.datasets.io import FormatError

    lab = np.zeros((8, 10, 10), np.int16)
    lab[:, 1:9, 1:9] = 1
    lab[5:8, 4:6, 4:6] = 2
    vol = Volume(lab, np.full(3, 0.001), np.zeros(3), np.eye(3), names={1: "body", 2: "tumor"})
    with pytest.raises(FormatError, match="beyond the CT's scan range: 4 of its 12 voxels"):
        tumour_stats(vol)
    vol.array[7] = np.where(vol.array[7] == 2, 1, vol.array[7])   # inside: accepted
    assert tumour_stats(vol) is not None
