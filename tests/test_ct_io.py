"""CT readers on real-format files written by SimpleITK (NIfTI, NRRD, MHA, DICOM series, .seg.nrrd)."""

from __future__ import annotations

import numpy as np
import pytest
import SimpleITK as sitk
from dicom_ct import image_of, write_ct_series

from ugrt.datasets.io import FormatError
from ugrt.registration.ct_io import Volume, find_label, read_labels, read_volume, write_volume
from ugrt.robot.transforms import rot_z


def _volume(shape=(6, 8, 10)):
    rng = np.random.default_rng(3)
    arr = rng.integers(-1000, 1000, size=shape).astype(np.int16)
    D = rot_z(np.radians(30.0))
    return Volume(arr, np.array([0.0008, 0.0009, 0.0025]), np.array([-0.12, 0.05, 0.3]), D)


def _check_geometry(v: Volume, ref: Volume, atol=1e-9):
    assert v.array.shape == ref.array.shape
    np.testing.assert_allclose(v.array, ref.array)
    np.testing.assert_allclose(v.spacing_m, ref.spacing_m, atol=atol)
    np.testing.assert_allclose(v.origin_m, ref.origin_m, atol=atol)
    np.testing.assert_allclose(v.direction, ref.direction, atol=1e-6)


@pytest.mark.parametrize("name", ["ct.nii.gz", "ct.nrrd", "ct.mha"])
def test_volume_formats_round_trip_in_lps_metres(tmp_path, name):
    ref = _volume()
    write_volume(tmp_path / name, ref)
    v = read_volume(tmp_path / name)
    _check_geometry(v, ref, atol=1e-8)
    # Index -> physical: voxel (i, j, k) = (2, 3, 4) by the ITK formula, in metres.
    img = sitk.ReadImage(str(tmp_path / name))
    p_mm = np.array(img.TransformIndexToPhysicalPoint((2, 3, 4)))
    np.testing.assert_allclose(v.ijk_to_ct(np.array([[2.0, 3.0, 4.0]]))[0], p_mm / 1000.0, atol=1e-9)
    np.testing.assert_allclose(v.ct_to_ijk(p_mm[None] / 1000.0)[0], [2, 3, 4], atol=1e-6)


def test_nifti_is_read_as_lps_not_ras(tmp_path):
    """NIfTI stores RAS; ITK turns it into LPS: a point left-posterior stays left-posterior."""
    ref = _volume()
    ref.direction = np.eye(3)
    write_volume(tmp_path / "a.nii.gz", ref)
    raw = tmp_path / "a.nii.gz"
    import gzip
    import struct
    hdr = gzip.open(raw).read(348)
    # qoffset_x, qoffset_y (RAS) are the negated LPS origin x, y
    qx, qy, qz = struct.unpack("<3f", hdr[268:280])
    np.testing.assert_allclose([qx, qy, qz], [-ref.origin_m[0] * 1000, -ref.origin_m[1] * 1000, ref.origin_m[2] * 1000], atol=1e-3)
    v = read_volume(raw)
    np.testing.assert_allclose(v.origin_m, ref.origin_m, atol=1e-8)


def _write_dicom_series(folder, vol: Volume):
    uid = "1.2.826.0.1.3680043.2.1125.1"
    write_ct_series(folder, image_of(vol.array, vol.spacing_m, vol.origin_m, vol.direction), uid + ".1", uid + ".2",
                    name=lambda k: f"slice{k:03d}.dcm")


def test_dicom_series_folder(tmp_path):
    ref = _volume((5, 8, 10))
    _write_dicom_series(tmp_path / "dicom", ref)
    v = read_volume(tmp_path / "dicom")
    _check_geometry(v, ref, atol=2e-6)


def _name_segments(img, segments) -> None:
    """Slicer's segment header keys for a layered .seg.nrrd: (name, layer) per segment, value 1 each."""
    for i, (name, layer) in enumerate(segments):
        img.SetMetaData(f"Segment{i}_ID", f"Segment_{i + 1}")
        img.SetMetaData(f"Segment{i}_Name", name)
        img.SetMetaData(f"Segment{i}_LabelValue", "1")
        img.SetMetaData(f"Segment{i}_Layer", str(layer))


def test_seg_nrrd_names_and_layers(tmp_path):
    """A 3D Slicer segmentation: two layers (overlapping segments), names in SegmentN_* keys."""
    shape = (4, 6, 8)
    l0 = np.zeros(shape, np.uint8)
    l0[1:3, 1:5, 1:7] = 1           # body (layer 0, value 1)
    l1 = np.zeros(shape, np.uint8)
    l1[2, 2:4, 3:5] = 1             # tumour overlaps the body (layer 1, value 1)
    img = sitk.Compose([sitk.GetImageFromArray(l0), sitk.GetImageFromArray(l1)])
    img.SetSpacing((1.0, 1.0, 2.0))
    img.SetOrigin((10.0, -20.0, 5.0))
    _name_segments(img, [("Body", 0), ("Tumor", 1)])
    sitk.WriteImage(img, str(tmp_path / "labels.seg.nrrd"), True)
    lab = read_labels(tmp_path / "labels.seg.nrrd")
    body, tumour = find_label(lab.names, "body"), find_label(lab.names, "tumor")
    assert body is not None and tumour is not None and body != tumour
    assert (lab.array == tumour).sum() == l1.sum()
    assert (lab.array == body).sum() == l0.sum() - l1.sum()
    np.testing.assert_allclose(lab.origin_m, [0.010, -0.020, 0.005])

    # single-layer seg.nrrd: label values carry the segments
    one = sitk.GetImageFromArray((l0 + l1).astype(np.uint8))
    for i, (name, val) in enumerate([("skin", 1), ("GTV", 2)]):
        one.SetMetaData(f"Segment{i}_ID", f"S{i}")
        one.SetMetaData(f"Segment{i}_Name", name)
        one.SetMetaData(f"Segment{i}_LabelValue", str(val))
        one.SetMetaData(f"Segment{i}_Layer", "0")
    sitk.WriteImage(one, str(tmp_path / "one.seg.nrrd"), True)
    lab1 = read_labels(tmp_path / "one.seg.nrrd")
    assert lab1.names[2] == "GTV" and find_label(lab1.names, "gtv") == 2


def test_seg_nrrd_overlap_keeps_the_smaller_segment(tmp_path):
    """Layers in any segment order: where the tumour lies inside the body, the tumour wins."""
    shape = (4, 6, 8)
    body = np.zeros(shape, np.uint8)
    body[:, 1:5, 1:7] = 1
    tum = np.zeros(shape, np.uint8)
    tum[2, 2:4, 3:5] = 1
    img = sitk.Compose([sitk.GetImageFromArray(body), sitk.GetImageFromArray(tum)])
    # the tumour is segment 0, the body segment 1: painted in order, the body would cover it
    _name_segments(img, [("tumor", 1), ("body", 0)])
    sitk.WriteImage(img, str(tmp_path / "labels.seg.nrrd"), True)
    lab = read_labels(tmp_path / "labels.seg.nrrd")
    t, b = find_label(lab.names, "tumor"), find_label(lab.names, "body")
    assert (lab.array == t).sum() == tum.sum()
    assert (lab.array == b).sum() == body.sum() - tum.sum()


def test_labels_resampled_onto_ct_grid(tmp_path):
    ct = _volume((6, 8, 10))
    ct.direction = np.eye(3)
    lab = Volume(np.zeros((3, 4, 5), np.int16), ct.spacing_m * 2, ct.origin_m + ct.spacing_m / 2, np.eye(3))
    lab.array[1, 1:3, 1:4] = 2
    write_volume(tmp_path / "lab.nrrd", lab)
    out = read_labels(tmp_path / "lab.nrrd", {2: "tumor"}, reference=ct)
    assert out.array.shape == ct.array.shape and (out.array == 2).sum() > 0
    assert out.names == {2: "tumor"}


def test_bad_inputs_are_refused_with_the_file_named(tmp_path):
    with pytest.raises(FormatError, match="not found"):
        read_volume(tmp_path / "missing.nii.gz")
    (tmp_path / "junk.nii.gz").write_bytes(b"not a volume")
    with pytest.raises(FormatError, match="junk.nii.gz"):
        read_volume(tmp_path / "junk.nii.gz")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FormatError, match="no DICOM series"):
        read_volume(tmp_path / "empty")
    z = Volume(np.zeros((3, 3, 3), np.int16), np.ones(3) * 1e-3, np.zeros(3), np.eye(3))
    write_volume(tmp_path / "zero.nrrd", z)
    with pytest.raises(FormatError, match="empty"):
        read_labels(tmp_path / "zero.nrrd")


def test_tumour_outside_the_ct_grid_is_refused_body_is_not(tmp_path):
    # labels on a grid longer than the CT (the CT's scan range stops 2 slices in)
    ct = Volume(np.zeros((6, 8, 10), np.float32), np.array([0.001, 0.001, 0.002]), np.zeros(3), np.eye(3))
    lab = Volume(np.zeros((10, 8, 10), np.int16), ct.spacing_m, np.array([0.0, 0.0, -0.008]), np.eye(3))
    lab.array[:, 1:7, 1:9] = 1                  # body: cut by the scan range, as in every CT
    write_volume(tmp_path / "body.nrrd", lab)
    out = read_labels(tmp_path / "body.nrrd", {1: "body"}, reference=ct)
    assert (out.array == 1).sum() == 6 * 6 * 8
    lab.array[2:7, 3:5, 4:6] = 2                # tumour slices 2..6: 2 of them (k = 2, 3) before the CT
    write_volume(tmp_path / "lab.nrrd", lab)
    with pytest.raises(FormatError, match=r"lab\.nrrd.*beyond the CT's scan range: 8 of its 20 voxels"):
        read_labels(tmp_path / "lab.nrrd", {1: "body", 2: "tumor"}, reference=ct)
    # a label map cropped through the tumour: inside the CT, but cut at its own edge
    write_volume(tmp_path / "crop.nrrd", Volume(lab.array[4:], ct.spacing_m, np.zeros(3), np.eye(3)))
    with pytest.raises(FormatError, match=r"crop\.nrrd.*beyond the CT's scan range: 4 of its 12 voxels"):
        read_labels(tmp_path / "crop.nrrd", {1: "body", 2: "tumor"}, reference=ct)


def test_four_d_volume_is_refused_with_the_file_named(tmp_path):
    im = sitk.GetImageFromArray(np.zeros((4, 5, 6), np.int16))
    p = tmp_path / "ct4d.nii.gz"
    sitk.WriteImage(sitk.JoinSeries([im, im]), str(p))
    with pytest.raises(FormatError, match=r"ct4d.nii.gz.*expected a 3-D volume, got 4-D"):
        read_volume(p)


def test_a_ct_given_as_labels_is_refused(tmp_path):
    hu = np.full((4, 6, 8), -1000, np.int16)
    hu[1:3, 2:4, 2:6] = 40
    p = tmp_path / "ct.nii.gz"
    sitk.WriteImage(sitk.GetImageFromArray(hu), str(p))
    with pytest.raises(FormatError, match=r"ct.nii.gz.*not a label map.*-1000"):
        read_labels(p)


@pytest.mark.parametrize("name", ["ct.nhdr", "ct.mhd"])
def test_detached_header_names_its_final_data_file(tmp_path, name):
    vol = Volume(np.arange(24, dtype=np.float32).reshape(2, 3, 4), np.full(3, 0.001), np.zeros(3), np.eye(3))
    write_volume(tmp_path / name, vol)
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []   # no temporaries left
    back = read_volume(tmp_path / name)
    np.testing.assert_array_equal(back.array, vol.array)
