"""Damaged or mismatched CT inputs: each is refused with the file named (or read correctly), never
"solved" into a wrong surface or tumour. Tiny volumes written by SimpleITK into tmp_path."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
import SimpleITK as sitk
from test_ct_io import _write_dicom_series

from cli_runner import run_ugrt   # tests/cli_runner.py
from ugrt.datasets.io import FormatError
from ugrt.datasets.markups import read_markups
from ugrt.registration.ct_cache import cached_ct_model, ct_cache_key
from ugrt.registration.ct_io import Volume, read_labels, read_volume, write_volume
from ugrt.registration.ct_surface import extract_ct_model, tumour_stats, write_ct_model
from ugrt.robot.errors import DegenerateError

SP_MM = (2.0, 2.0, 3.0)
SHAPE = (12, 40, 48)   # k, j, i
NAMES = {"1": "body", "2": "tumour"}


def _torso(shape=SHAPE, sp_mm=SP_MM, origin_mm=(0.0, 0.0, 0.0)):
    """HU and labels [k, j, i] sampled at voxel centres: an elliptic cylinder of water in air, off the
    grid's centre along i (a mirrored copy is elsewhere), cut by the scan range; a tumour inside."""
    k, j, i = np.indices(shape).astype(float)
    x, y, z = (origin_mm[0] + i * sp_mm[0], origin_mm[1] + j * sp_mm[1], origin_mm[2] + k * sp_mm[2])
    body = ((x - 40.0) / 28.0) ** 2 + ((y - 40.0) / 20.0) ** 2 <= 1.0
    tumour = (x - 48.0) ** 2 + (y - 38.0) ** 2 + (z - 16.5) ** 2 <= 5.0 ** 2
    hu = np.where(body, 40.0, -1000.0).astype(np.float32)
    lab = body.astype(np.int16) + tumour.astype(np.int16)
    return hu, lab


def _vol(arr, sp_mm=SP_MM, origin_mm=(0.0, 0.0, 0.0)) -> Volume:
    return Volume(np.ascontiguousarray(arr), np.asarray(sp_mm, float) / 1000.0, np.asarray(origin_mm, float) / 1000.0,
                  np.eye(3))


def _labels_dir(tmp_path, name, lab, names=NAMES, **geom):
    d = tmp_path / name
    d.mkdir()
    write_volume(d / "labels.nii.gz", _vol(lab, **geom))
    (d / "labels.json").write_text(json.dumps(names))
    return d / "labels.nii.gz"


@pytest.fixture()
def ct(tmp_path):
    hu, _ = _torso()
    return write_volume(tmp_path / "ct.nii.gz", _vol(hu))


def _names(path):
    return {int(k): v for k, v in json.loads((path.parent / "labels.json").read_text()).items()}


# ---- 1. a label map that is not the CT's ------------------------------------------------------

@pytest.mark.parametrize("damage", ["mirrored", "origin +8 mm", "cropped"])
def test_labels_that_do_not_match_the_ct_are_refused(tmp_path, ct, damage):
    _, lab = _torso()
    if damage == "mirrored":          # array flipped, direction kept: what a lost flip in the header does
        lp = _labels_dir(tmp_path, "l", lab[:, :, ::-1])
    elif damage == "origin +8 mm":
        lp = _labels_dir(tmp_path, "l", lab, origin_mm=(8.0, 0.0, 0.0))
    else:                             # cut 6 mm into the body's right side
        lp = _labels_dir(tmp_path, "l", lab[:, :, :32])
    with pytest.raises(FormatError, match=r"l/labels.nii.gz: the label map's body does not match the CT's "
                                          r"\(.*ct.nii.gz\)"):
        extract_ct_model(ct, lp, _names(lp))


def test_cli_refuses_mismatched_labels_and_writes_nothing(tmp_path, ct, monkeypatch, capsys):
    _, lab = _torso()
    lp = _labels_dir(tmp_path, "l", lab[:, :, ::-1])
    code, out, err = run_ugrt(monkeypatch, capsys, "ct", "extract", ct, "--labels", lp, "-o", tmp_path / "out")
    assert code == 2 and "Traceback" not in out + err
    assert "does not match the CT's" in " ".join(err.split()), err
    assert not (tmp_path / "out").exists()


def test_matching_labels_on_a_coarser_grid_are_accepted(tmp_path, ct):
    sp2 = tuple(2 * s for s in SP_MM)
    _, lab2 = _torso(shape=(6, 20, 24), sp_mm=sp2, origin_mm=tuple(s / 2 for s in SP_MM))
    lp = _labels_dir(tmp_path, "l", lab2, sp_mm=sp2, origin_mm=tuple(s / 2 for s in SP_MM))
    m = extract_ct_model(ct, lp, _names(lp))
    np.testing.assert_allclose(m.tumour_centroid_ct * 1000, [48.0, 38.0, 16.5], atol=2.5)


# ---- 2. a CT without a body -------------------------------------------------------------------

def _speckle():
    hu = np.full(SHAPE, -1000.0, np.float32)
    idx = np.random.default_rng(0).choice(hu.size, hu.size // 1000, replace=False)
    hu.flat[idx] = 100.0
    return hu


def _two_voxels():
    hu = np.full(SHAPE, -1000.0, np.float32)
    hu[6, 20, 20:22] = 500.0
    return hu


def _couch_only():
    hu = np.full(SHAPE, -1000.0, np.float32)
    hu[:, 34:37, :] = 200.0           # a 6 mm slab across the whole field of view
    return hu


@pytest.mark.parametrize("make, why", [(_speckle, r"cm\^3 \(a body is litres"), (_two_voxels, r"cm\^3"),
                                       (_couch_only, r"flat slab 96 mm wide and 6 mm deep.*couch")])
def test_ct_without_a_body_is_refused_and_not_cached(tmp_path, make, why):
    p = write_volume(tmp_path / "ct.nii.gz", _vol(make()))
    with pytest.raises(DegenerateError, match=rf"no body found in CT .*ct.nii.gz: .*{why}"):
        cached_ct_model(p, cache_dir=tmp_path / "cache")
    assert not (tmp_path / "cache").exists() or not list((tmp_path / "cache").iterdir())


# ---- 3. a truncated NIfTI ---------------------------------------------------------------------

@pytest.mark.parametrize("name", ["ct.nii", "ct.nii.gz"])
def test_truncated_nifti_is_refused(tmp_path, name):
    hu, _ = _torso()
    img = sitk.GetImageFromArray(hu.astype(np.int16))
    sitk.WriteImage(img, str(tmp_path / name))
    whole = (tmp_path / name).read_bytes()
    assert read_volume(tmp_path / name).array.shape == SHAPE      # the whole file reads
    (tmp_path / name).write_bytes(whole[: len(whole) // 2])
    n = 352 + hu.size * 2                                       # header + extension flag + int16 voxels
    with pytest.raises(FormatError, match=rf"{re.escape(name)}: file truncated: expected {n} .*bytes.*found \d+"):
        read_volume(tmp_path / name)


# ---- 4. a DICOM series with missing slices ----------------------------------------------------

def test_dicom_series_with_missing_slices_is_refused(tmp_path):
    hu, _ = _torso(shape=(8, 12, 14))
    _write_dicom_series(tmp_path / "dcm", _vol(hu.astype(np.int16)))
    assert read_volume(tmp_path / "dcm").array.shape == (8, 12, 14)
    for k in (3, 4):
        (tmp_path / "dcm" / f"slice{k:03d}.dcm").unlink()
    with pytest.raises(FormatError, match=r"dcm: field 'ImagePositionPatient': DICOM slices are not evenly spaced.*"
                                          r"slice002.dcm -> slice005.dcm is 9.00 mm where the series steps 3.00 mm"):
        read_volume(tmp_path / "dcm")


# ---- 5. the cache key of an Analyze / NIfTI .hdr/.img pair ----------------------------------

def test_hdr_img_pair_changes_the_cache_key(tmp_path):
    hu, _ = _torso()
    sitk.WriteImage(sitk.GetImageFromArray(hu.astype(np.int16)), str(tmp_path / "ct.hdr"))
    keys = [ct_cache_key(tmp_path / "ct.hdr"), ct_cache_key(tmp_path / "ct.img")]
    data = bytearray((tmp_path / "ct.img").read_bytes())
    data[len(data) // 2] ^= 1
    (tmp_path / "ct.img").write_bytes(bytes(data))
    assert ct_cache_key(tmp_path / "ct.hdr") != keys[0]
    hdr = bytearray((tmp_path / "ct.hdr").read_bytes())
    hdr[300] ^= 1                                                # a byte in the header's description
    (tmp_path / "ct.hdr").write_bytes(bytes(hdr))
    assert ct_cache_key(tmp_path / "ct.img") not in keys


# ---- 6, 7, 11. Slicer .seg.nrrd ---------------------------------------------------------------

def _seg(path, layers, keys):
    img = sitk.Compose([sitk.GetImageFromArray(la.astype(np.uint8)) for la in layers]) if len(layers) > 1 \
        else sitk.GetImageFromArray(layers[0].astype(np.uint8))
    img.SetSpacing(SP_MM)
    for k, v in keys.items():
        img.SetMetaData(k, v)
    sitk.WriteImage(img, str(path), True)
    return path


def _layered_keys(*segs):
    keys = {}
    for i, (name, layer, value) in enumerate(segs):
        keys.update({f"Segment{i}_ID": f"Segment_{i + 1}", f"Segment{i}_Name": name})
        if layer is not None:
            keys[f"Segment{i}_Layer"] = str(layer)
        if value is not None:
            keys[f"Segment{i}_LabelValue"] = str(value)
    return keys


def test_legacy_seg_nrrd_has_one_segment_per_layer(tmp_path):
    _, lab = _torso()
    body, tum = lab > 0, lab == 2
    keys = _layered_keys(("body", None, None), ("tumour", None, None))   # no Layer, no LabelValue
    p = _seg(tmp_path / "legacy.seg.nrrd", [body, tum], keys)
    out = read_labels(p)
    assert out.names == {1: "body", 2: "tumour"}
    assert (out.array == 2).sum() == tum.sum() and (out.array == 1).sum() == body.sum() - tum.sum()


def test_tumour_keeps_the_voxels_a_smaller_overlapping_segment_wins(tmp_path):
    _, lab = _torso()
    body, tum = lab > 0, lab == 2
    vessel = tum & (np.indices(SHAPE)[2] * SP_MM[0] >= 50.0)      # a smaller segment over part of the tumour
    assert 0 < vessel.sum() < tum.sum()
    p = _seg(tmp_path / "l.seg.nrrd", [body, tum, vessel],
             _layered_keys(("body", 0, 1), ("tumour", 1, 1), ("vessel", 2, 1)))
    out = read_labels(p)
    assert (out.array == 3).sum() == vessel.sum()                  # the flattened map: the smaller one shows
    c = tumour_stats(out)[0]
    expect = np.argwhere(tum)[:, ::-1].mean(axis=0) * np.array(SP_MM) / 1000.0
    np.testing.assert_allclose(c, expect, atol=1e-9)


@pytest.mark.parametrize("keys, field, expected", [
    ({"Segment1_Layer": "5"}, "Segment1_Layer", r"a layer index 0..1 \(the file has 2 layer\(s\)\), got 5"),
    ({"Segment1_LabelValue": "one"}, "Segment1_LabelValue", r"a positive integer label value, got 'one'"),
])
def test_malformed_seg_nrrd_headers_are_refused(tmp_path, keys, field, expected):
    _, lab = _torso()
    p = _seg(tmp_path / "l.seg.nrrd", [lab > 0, lab == 2], {**_layered_keys(("body", 0, 1), ("tumour", 1, 1)), **keys})
    with pytest.raises(FormatError, match=rf"l.seg.nrrd: field '{field}': expected {expected}"):
        read_labels(p)


# ---- 8. a malformed labels.json -------------------------------------------------------------

@pytest.mark.parametrize("doc, said", [(["body"], "expected an object mapping label values to names"),
                                       ({"body": 1}, "field 'body': keys must be integer label values")])
def test_cli_ct_extract_refuses_a_malformed_labels_json(tmp_path, ct, monkeypatch, capsys, doc, said):
    _, lab = _torso()
    lp = _labels_dir(tmp_path, "l", lab, names=doc)
    code, out, err = run_ugrt(monkeypatch, capsys, "ct", "extract", ct, "--labels", lp, "-o", tmp_path / "out",
                              "--no-ct-cache")
    assert code == 2 and "Traceback" not in out + err
    assert "labels.json" in err and said in " ".join(err.split()), err
    assert not (tmp_path / "out").exists()


# ---- 9, 10, 14. markups ---------------------------------------------------------------------

def _mrk(tmp_path, markups):
    p = tmp_path / "t.mrk.json"
    p.write_text(json.dumps({"@schema": "x", "markups": markups}))
    return p


def _fiducials(points):
    return [{"type": "Fiducial", "coordinateSystem": "LPS", "coordinateUnits": "mm", "controlPoints": points}]


@pytest.mark.parametrize("markups, field, expected", [
    ([1], r"markups\[0\]", "expected a JSON object .*got a number"),
    ({"a": 1}, "markups", "expected a list of markups, got an object"),
    (_fiducials(None), r"markups\[0\].controlPoints", "expected a list of control points, got null"),
    (_fiducials([1, 2]), r"markups\[0\].controlPoints\[0\]", "expected a JSON object .*got a number"),
])
def test_malformed_mrk_json_is_refused(tmp_path, markups, field, expected):
    with pytest.raises(FormatError, match=rf"t.mrk.json: field '{field}': {expected}"):
        read_markups(_mrk(tmp_path, markups))


def test_mrk_json_control_point_without_a_label_gets_slicers_default_name(tmp_path):
    pts = [{"label": None, "position": [1.0, 2.0, 3.0]}, {"label": "", "position": [4.0, 5.0, 6.0]},
           {"position": [7.0, 8.0, 9.0]}, {"label": "R1-1", "description": None, "position": [0.0, 0.0, 0.0]}]
    got = read_markups(_mrk(tmp_path, _fiducials(pts)))
    assert [m.name for m in got] == ["P1", "P2", "P3", "R1-1"]   # "None" before
    assert got[3].description == ""


@pytest.mark.parametrize("rows, message", [
    ("1,nan,20,50,0,0,0,1,1,1,0,top,,\n", r"field 'line 2': x, y, z contain NaN"),
    ("1,60,20,50,0,0,0,1,1,1,0,top,,\n2,61,20,50,0,0,0,1,1,1,0,top,,\n",
     r"field 'line 3 label': target name 'top' is used twice"),
    ("1,60,20,50,0,0,0,1,1,1,0,top,,,7,0\n", r"field 'line 2: field 15 \(position status\)': expected 0 \(undefined\)"),
    ("1,60,20,50,0,0,0,1,1,1,0,top,,,3,0\n", r"no control points"),   # Slicer's "missing": skipped
])
def test_bad_fcsv_rows_are_refused(tmp_path, rows, message):
    p = tmp_path / "t.fcsv"
    p.write_text("# CoordinateSystem = LPS\n" + rows)
    with pytest.raises(FormatError, match=r"t.fcsv: " + message):
        read_markups(p)


def test_fcsv_unknown_coordinate_system_is_refused(tmp_path):
    p = tmp_path / "t.fcsv"
    for system, lps in (("1", [60.0, 20.0, 50.0]), ("0", [-60.0, -20.0, 50.0])):
        p.write_text(f"# CoordinateSystem = {system}\n1,60,20,50,0,0,0,1,1,1,0,top,,\n")
        np.testing.assert_allclose(read_markups(p)[0].lps_m * 1000, lps)
    p.write_text("# CoordinateSystem = 2\n1,60,20,50,0,0,0,1,1,1,0,top,,\n")   # IJK: voxel indices
    with pytest.raises(FormatError, match=r"t.fcsv: field 'line 1: CoordinateSystem': expected RAS, LPS.*got '2'"):
        read_markups(p)



# ---- markups: the units, numbers and names Slicer's schema allows or means ------------------------

def _pts(*positions, labels=None):
    labels = labels or [f"T{i + 1}" for i in range(len(positions))]
    return [{"label": n, "position": list(p)} for n, p in zip(labels, positions)]


@pytest.mark.parametrize("units, per_mm", [("mm", 1.0), ("um", 1000.0), (["mm", "UCUM", "millimeter"], 1.0),
                                           (["um", "UCUM", "micrometer"], 1000.0)])
def test_mrk_json_units_the_schema_allows_are_read(tmp_path, units, per_mm):
    mm = [[10.0, -20.0, 30.0], [1.5, 2.5, -3.5]]
    m = _fiducials(_pts(*(np.array(p) * per_mm for p in mm)))
    m[0]["coordinateUnits"] = units
    got = read_markups(_mrk(tmp_path, m))
    np.testing.assert_allclose([g.lps_m for g in got], np.array(mm) / 1000.0, rtol=1e-12)


BAD_MRK = {   # (edit of one point list, field, what the message says)
    "cm": (lambda m: m[0].__setitem__("coordinateUnits", "cm"), r"markups\[0\].coordinateUnits", "got 'cm'"),
    "cm triplet": (lambda m: m[0].__setitem__("coordinateUnits", ["cm", "UCUM", "centimeter"]),
                   r"markups\[0\].coordinateUnits", r"got \['cm', 'UCUM', 'centimeter'\]"),
    "short triplet": (lambda m: m[0].__setitem__("coordinateUnits", ["mm", "UCUM"]),
                      r"markups\[0\].coordinateUnits", "triplet"),
    "string position": (lambda m: m[0]["controlPoints"][1].__setitem__("position", ["1", "2", "3"]),
                        r"markups\[0\].controlPoints\[1\].position", "expected 3 numbers"),
    "same label": (lambda m: m[0]["controlPoints"][1].__setitem__("label", "T1"),
                   r"markups\[0\].controlPoints\[1\].label", "'T1' is used twice"),
    "same label, two lists": (lambda m: m.append(_fiducials(_pts([0.0, 0.0, 0.0], labels=["T2"]))[0]),
                              r"markups\[1\].controlPoints\[0\].label", r"'T2' is used twice \(first at markups\[0\]"),
}


@pytest.mark.parametrize("case", sorted(BAD_MRK))
def test_mrk_json_outside_the_schema_or_with_one_name_twice_is_refused(tmp_path, ct, monkeypatch, capsys, case):
    edit, field, said = BAD_MRK[case]
    m = _fiducials(_pts([1.0, 2.0, 3.0], [4.0, 5.0, 6.0]))
    edit(m)
    p = _mrk(tmp_path, m)
    with pytest.raises(FormatError, match=rf"t.mrk.json: field '{field}': .*{said}"):
        read_markups(p)
    code, out, err = run_ugrt(monkeypatch, capsys, "ct", "extract", ct, "--targets", p, "-o", tmp_path / "out",
                              "--no-ct-cache")
    assert code == 2 and "Traceback" not in out + err, err
    assert err.strip().count("\n") == 0 and str(p) in err and re.search(rf"field '{field}'", err), err
    assert not (tmp_path / "out").exists()


def test_mrk_json_list_name_is_written_where_slicer_reads_it(tmp_path):
    from ugrt.datasets.markups import Markup, write_mrk_json

    p = tmp_path / "w.mrk.json"
    write_mrk_json(p, [Markup("R1-1", np.array([0.01, 0.02, 0.03]))], list_name="skin")
    doc = json.loads(p.read_text())
    assert doc["markups"][0]["name"] == "skin" and "name" not in doc
    old = dict(doc, name="skin")   # an older ugrt file: the name at the top too, still read
    del old["markups"][0]["name"]
    p.write_text(json.dumps(old))
    np.testing.assert_allclose(read_markups(p)[0].lps_m, [0.01, 0.02, 0.03])


# ---- 12. the body label without voxels; fractional labels ----------------------------------

def test_body_label_without_voxels_is_named(tmp_path, ct):
    _, lab = _torso()
    lp = _labels_dir(tmp_path, "l", np.where(lab == 2, 2, 0))      # labels.json names a body the map lacks
    with pytest.raises(FormatError, match=r"l/labels.nii.gz: field 'labels': the body label 1 \('body'\) has no "
                                          r"voxels; the label map holds the values \[2\]"):
        extract_ct_model(ct, lp, _names(lp))


@pytest.mark.parametrize("value", [0.6, 1.9999])
def test_non_integer_label_values_are_refused(tmp_path, value):
    _, lab = _torso()
    lab = lab.astype(np.float32)
    lab[lab == 1] = value
    p = write_volume(tmp_path / "labels.nii.gz", _vol(lab))
    with pytest.raises(FormatError, match=rf"labels.nii.gz: not a label map: \d+ voxels hold non-integer values "
                                          rf"\(e.g. {value:g}\)"):
        read_labels(p)


# ---- 13. ct extract writes both outputs or neither ------------------------------------------

def test_ct_model_written_all_or_nothing(tmp_path, ct):
    model = extract_ct_model(ct)
    (tmp_path / "out" / "ct_model.json").mkdir(parents=True)   # the second output cannot be written
    with pytest.raises(IsADirectoryError):
        write_ct_model(tmp_path / "out", model)
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["ct_model.json"]
    ply, js = write_ct_model(tmp_path / "out2", model)
    assert ply.is_file() and json.loads(js.read_text())["n_surface_points"] == len(model.points_ct)


# ---- 15. SimpleITK's reason is kept ---------------------------------------------------------

def test_itk_error_keeps_its_reason(tmp_path):
    p = tmp_path / "ct.nrrd"
    sitk.WriteImage(sitk.GetImageFromArray(np.zeros((3, 4, 5), np.int16)), str(p))
    text = p.read_bytes()
    head, sep, voxels = text.partition(b"\n\n")
    head = re.sub(rb"space directions: .*", b"space directions: (1,0,0) (1,0,0) (0,0,1)", head)
    p.write_bytes(head + sep + voxels)
    with pytest.raises(FormatError, match=r"ct.nrrd: SimpleITK cannot read it \(Bad direction, determinant is 0"):
        read_volume(p)



def test_tumour_only_segmentation_cropped_to_its_extent_is_read(tmp_path):
    """Slicer 4.11 saves a segmentation cropped to its segments' bounding box: a tumour alone then
    touches every edge of its grid without being cut, and is read (on the CT's grid) where the
    full-grid map puts it. (A map that also holds the body, cropped through the tumour, is still
    refused: test_ct_io's crop.nrrd. A tumour-only map cropped through it cannot be told apart.)"""
    hu, lab = _torso()
    ct = _vol(hu)
    tumour = lab == 2
    k, j, i = (np.flatnonzero(tumour.any(axis=a)) for a in ((1, 2), (0, 2), (0, 1)))
    box = (slice(k[0], k[-1] + 1), slice(j[0], j[-1] + 1), slice(i[0], i[-1] + 1))
    origin = np.array([i[0], j[0], k[0]]) * np.array(SP_MM)
    write_volume(tmp_path / "tumour.nrrd", _vol(np.where(tumour[box], 2, 0).astype(np.int16), origin_mm=origin))
    full = tumour_stats(read_labels(_labels_dir(tmp_path, "full", lab), {1: "body", 2: "tumour"}, reference=ct))
    cropped = tumour_stats(read_labels(tmp_path / "tumour.nrrd", {2: "tumour"}, reference=ct))
    np.testing.assert_allclose(cropped[0], full[0], atol=1e-9)
    with pytest.raises(FormatError, match="tumour.nrrd.*beyond the CT's scan range"):   # no CT: nothing says it is whole
        read_labels(tmp_path / "tumour.nrrd", {2: "tumour"})
