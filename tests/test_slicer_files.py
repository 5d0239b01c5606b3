"""Files 3D Slicer itself writes, read by ugrt.

Slicer's own MRML storage nodes (slicer-core: Slicer's MRML libraries, headless) write point
markups (.mrk.json, legacy .fcsv), a CT re-saved as NRRD and segmentations (.seg.nrrd); ugrt's
readers must read what Slicer wrote. So ugrt's Slicer support is checked against Slicer's code,
not against ugrt's own idea of the formats. Expectations come from what the test gives Slicer
(RAS millimetres in the MRML scene, the grids and masks built here) and the LPS <-> RAS flip,
never from ugrt.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk
import slicer_core as sc
import vtk
from slicer_mrml import matrix, store

from ugrt.datasets.markups import read_markups
from ugrt.registration.ct_io import Volume, read_labels, read_volume

RAS_LPS = np.diag([-1.0, -1.0, 1.0])   # its own inverse: MRML's scene is RAS, Slicer's files LPS
STORAGE_SYSTEMS = {"LPS": sc.vtkMRMLStorageNode.CoordinateSystemLPS, "RAS": sc.vtkMRMLStorageNode.CoordinateSystemRAS}
MARKUP_WRITERS = {"mrk.json": sc.vtkMRMLMarkupsJsonStorageNode, "fcsv": sc.vtkMRMLMarkupsFiducialStorageNode}

# Named points, RAS mm. The label with quotes and a comma and the non-ASCII description are what
# Slicer's .fcsv writer has to quote; the padded label keeps its spaces in Slicer's files.
POINTS = [("GTV centre", (10.0, -20.5, 30.25), "planned target, from CT"),
          ('skin "A", left', (-74.125, 3.5, -120.0), "Läsion rechts; 5 µm"),
          (" P3 ", (0.0, 88.8, 1.5), "")]

# The grid of the CT and the label maps: 40 x 30 x 20 voxels, anisotropic, off-origin, rotated
# 20 degrees about S; "flipped" also reverses j, so the index frame is left-handed.
SHAPE_KJI = (20, 30, 40)
SPACING_MM = (0.9, 1.3, 2.5)
ORIGIN_MM = (-12.5, 40.0, 101.0)


def _direction(flipped: bool) -> np.ndarray:
    a = np.radians(20.0)
    rot = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    return rot @ np.diag([1.0, -1.0 if flipped else 1.0, 1.0])


def _index_to_lps_mm(direction: np.ndarray) -> np.ndarray:
    """The grid's 4x4 (i, j, k) -> LPS mm, from the numbers given to SimpleITK."""
    T = np.eye(4)
    T[:3, :3] = direction @ np.diag(SPACING_MM)
    T[:3, 3] = ORIGIN_MM
    return T


def _write_image(path: Path, array_kji: np.ndarray, direction: np.ndarray) -> Path:
    img = sitk.GetImageFromArray(array_kji)
    img.SetSpacing(SPACING_MM)
    img.SetOrigin(ORIGIN_MM)
    img.SetDirection(direction.ravel().tolist())
    sitk.WriteImage(img, str(path), True)
    return path


# ---- markups ------------------------------------------------------------------------------------

def _fiducials(scene, points, not_defined: dict[int, str] | None = None):
    """A point list as Slicer holds it (RAS mm). `not_defined`: point index -> position status
    "missing" (the user skipped the point), "undefined" (not placed yet) or "preview" (being
    placed); Slicer keeps such a point's label, its position is no target."""
    node = sc.vtkMRMLMarkupsFiducialNode()
    scene.AddNode(node)
    node.SetName("targets")
    for n, (label, ras, desc) in enumerate(points):
        node.AddControlPoint(list(ras), label)
        node.SetNthControlPointDescription(n, desc)
    for n, status in (not_defined or {}).items():
        if status == "missing":
            node.SetNthControlPointPositionMissing(n)
        else:
            code = {"undefined": node.PositionUndefined, "preview": node.PositionPreview}[status]
            node.SetNthControlPointPosition(n, *points[n][1], code)
        assert node.GetNthControlPointPositionStatus(n) != node.PositionDefined
    return node


def _write_markups(path: Path, fmt: str, system: str, points, not_defined: dict[int, str] | None = None) -> Path:
    scene = sc.vtkMRMLScene()
    node = _fiducials(scene, points, not_defined)
    storage = MARKUP_WRITERS[fmt]()
    storage.SetCoordinateSystem(STORAGE_SYSTEMS[system])
    store(scene, node, storage, path, write=True)
    return path


def _slicer_reads_back(path: Path, fmt: str) -> list[tuple[str, np.ndarray]]:
    """The defined points Slicer's own reader gets from `path`: label and RAS mm."""
    scene = sc.vtkMRMLScene()
    node = store(scene, sc.vtkMRMLMarkupsFiducialNode(), MARKUP_WRITERS[fmt](), path, write=False)
    return [(node.GetNthControlPointLabel(n), np.array(node.GetNthControlPointPosition(n)))
            for n in range(node.GetNumberOfControlPoints())
            if node.GetNthControlPointPositionStatus(n) == node.PositionDefined]


def _assert_points(got, expected) -> None:
    """ugrt's Markups against (label, RAS mm, description) triplets, in order."""
    assert [m.name for m in got] == [label for label, _, _ in expected]
    for m, (label, ras, desc) in zip(got, expected, strict=True):
        np.testing.assert_allclose(m.lps_m, RAS_LPS @ np.array(ras) / 1000.0, atol=1e-9, err_msg=label)
        assert m.description == desc


@pytest.mark.parametrize("system", ["LPS", "RAS"])
@pytest.mark.parametrize("fmt", ["mrk.json", "fcsv"])
def test_markups_written_by_slicer(tmp_path, fmt, system):
    path = _write_markups(tmp_path / f"targets.{fmt}", fmt, system, POINTS)
    # the file says the system asked for (else both runs would check the default twice)
    head = path.read_text(encoding="utf-8")[:2000]
    assert (f'"coordinateSystem": "{system}"' if fmt == "mrk.json" else
            f"# CoordinateSystem = {system}") in head
    _assert_points(read_markups(path), POINTS)


@pytest.mark.parametrize(("system", "status"),
                         [("LPS", "missing"), ("RAS", "missing"), ("LPS", "undefined"), ("RAS", "preview")])
@pytest.mark.parametrize("fmt", ["mrk.json", "fcsv"])
def test_point_not_defined_left_out(tmp_path, fmt, system, status):
    """A point whose position is not defined is no target. Slicer writes it with an empty
    position (.mrk.json) or its stale one (.fcsv), and its own reader brings it back not defined."""
    skipped = ("skipped", (1.0, 2.0, 3.0), "not placed")
    path = _write_markups(tmp_path / f"targets.{fmt}", fmt, system, [POINTS[0], skipped, POINTS[1]], {1: status})
    defined = [POINTS[0], POINTS[1]]
    # what the file means, by Slicer's own reading of it
    back = _slicer_reads_back(path, fmt)
    assert [label for label, _ in back] == [label for label, _, _ in defined]
    for (_, ras), (_, want, _) in zip(back, defined, strict=True):
        np.testing.assert_allclose(ras, want, atol=1e-9)
    _assert_points(read_markups(path), defined)


# ---- CT volume ----------------------------------------------------------------------------------

def _hu(shape) -> np.ndarray:
    """Distinct HU per voxel (a ramp, so a reversed or swapped axis cannot match by chance)."""
    return (np.arange(np.prod(shape)).reshape(shape) % 3001 - 1000).astype(np.int16)


@pytest.mark.parametrize("flipped", [False, True], ids=["rotated", "rotated-flipped"])
def test_ct_resaved_by_slicer(tmp_path, flipped):
    direction = _direction(flipped)
    hu = _hu(SHAPE_KJI)
    original = _write_image(tmp_path / "ct.nii.gz", hu, direction)
    scene = sc.vtkMRMLScene()
    node = store(scene, sc.vtkMRMLScalarVolumeNode(), sc.vtkMRMLVolumeArchetypeStorageNode(), original, write=False)
    resaved = tmp_path / "ct_slicer.nrrd"
    store(scene, node, sc.vtkMRMLVolumeArchetypeStorageNode(), resaved, write=True)

    ours, slicers = read_volume(original), read_volume(resaved)
    # The original as built here: HU and voxel -> LPS as given to SimpleITK.
    np.testing.assert_array_equal(ours.array, hu)
    np.testing.assert_allclose(ours.index_to_ct[:3] * 1000.0, _index_to_lps_mm(direction)[:3], atol=1e-6)
    # Slicer's NRRD holds the same HU at the same LPS places. Slicer may re-order the voxels (it
    # reverses the slices of a left-handed grid), so each of its voxels is looked up by position.
    T_lps = np.vstack([slicers.index_to_ct[:3] * 1000.0, [0.0, 0.0, 0.0, 1.0]])
    kji = np.indices(slicers.array.shape).reshape(3, -1).T
    ijk = np.c_[kji[:, ::-1], np.ones(len(kji))]
    in_original = (np.linalg.inv(_index_to_lps_mm(direction)) @ T_lps @ ijk.T).T[:, :3]
    idx = np.rint(in_original).astype(int)
    np.testing.assert_allclose(in_original, idx, atol=1e-4)   # on the original's voxel centres
    assert slicers.array.shape == hu.shape
    assert len(np.unique(idx, axis=0)) == hu.size               # every voxel once
    np.testing.assert_array_equal(slicers.array[tuple(kji.T)], hu[idx[:, 2], idx[:, 1], idx[:, 0]])
    if not flipped:
        assert ours.same_grid(slicers)   # a right-handed grid comes back as it was

    # One voxel against Slicer's own geometry: its IJK -> RAS (scene) matrix, flipped to LPS, and
    # the voxel's value in Slicer's own image data.
    m = vtk.vtkMatrix4x4()
    node.GetIJKToRASMatrix(m)
    ijk1 = np.array([3.0, 7.0, 11.0])
    lps_mm = RAS_LPS @ (matrix(m) @ np.r_[ijk1, 1.0])[:3]
    np.testing.assert_allclose(slicers.ijk_to_ct(ijk1) * 1000.0, lps_mm, atol=1e-6)
    i, j, k = ijk1.astype(int)
    value = node.GetImageData().GetScalarComponentAsDouble(i, j, k, 0)
    assert slicers.array[k, j, i] == value
    # and the original's HU at that place
    o = np.rint(np.linalg.solve(_index_to_lps_mm(direction), np.r_[lps_mm, 1.0])[:3]).astype(int)
    assert value == hu[o[2], o[1], o[0]]


# ---- segmentations ------------------------------------------------------------------------------

def _body_and_tumour():
    """Masks [k, j, i]: a body box, and a tumour ellipsoid inside it, both off-centre in the grid
    (so a reversed axis or a wrong crop offset moves them)."""
    k, j, i = np.indices(SHAPE_KJI)
    body = np.zeros(SHAPE_KJI, bool)
    body[2:15, 5:25, 6:34] = True
    tumour = ((k - 8) / 4.0) ** 2 + ((j - 13) / 6.0) ** 2 + ((i - 21) / 7.0) ** 2 <= 1.0
    assert tumour.sum() > 100 and not (tumour & ~body).any()
    return body, tumour


def _segmentation_from(tmp_path: Path, labelmaps: list[tuple[np.ndarray, list[str]]], direction, crop: bool) -> Path:
    """A .seg.nrrd as Slicer makes it: each label map read by Slicer, imported by the Segmentations
    logic (one segment per label value, in increasing order), the new segments given `names`;
    `crop`: Slicer's "crop to minimum extent" save option (the segments' bounding box, not the
    reference grid)."""
    scene = sc.vtkMRMLScene()
    seg = sc.vtkMRMLSegmentationNode()
    scene.AddNode(seg)
    segmentation = seg.GetSegmentation()
    for n, (labels, names) in enumerate(labelmaps):
        path = _write_image(tmp_path / f"labels{n}.nrrd", labels, direction)
        volume = store(scene, sc.vtkMRMLLabelMapVolumeNode(), sc.vtkMRMLVolumeArchetypeStorageNode(), path,
                        write=False)
        if n == 0:
            seg.SetReferenceImageGeometryParameterFromVolumeNode(volume)   # as the Segment Editor does
        before = segmentation.GetNumberOfSegments()
        assert sc.vtkSlicerSegmentationsModuleLogic.ImportLabelmapToSegmentationNode(volume, seg)
        assert segmentation.GetNumberOfSegments() == before + len(names)
        for s, name in enumerate(names):
            segment = segmentation.GetSegment(segmentation.GetNthSegmentID(before + s))
            segment.SetName(name)
            segment.SetNameAutoGenerated(False)
    out = tmp_path / "segmentation.seg.nrrd"
    storage = sc.vtkMRMLSegmentationStorageNode()
    storage.SetCropToMinimumExtent(crop)
    store(scene, seg, storage, out, write=True)
    return out


def _header(path: Path) -> dict[str, str]:
    r = sitk.ImageFileReader()
    r.SetFileName(str(path))
    r.ReadImageInformation()
    return {k: r.GetMetaData(k) for k in r.GetMetaDataKeys()} | {"components": str(r.GetNumberOfComponents()),
                                                                  "size": " ".join(map(str, r.GetSize()))}


def _value_of(names: dict[int, str], name: str) -> int:
    found = [v for v, n in names.items() if n == name]
    assert len(found) == 1, f"segment {name!r} in {names}"
    return found[0]


def _ct_reference(tmp_path: Path, direction) -> Volume:
    return read_volume(_write_image(tmp_path / "ct.nii.gz", _hu(SHAPE_KJI), direction))


def _expected_size(labelled: np.ndarray, crop: bool) -> str:
    """The NRRD `sizes` (i j k) Slicer should write: the labelled voxels' bounding box or the grid."""
    kji = np.argwhere(labelled)
    shape = kji.max(axis=0) - kji.min(axis=0) + 1 if crop else np.array(labelled.shape)
    return " ".join(map(str, shape[::-1]))


@pytest.mark.parametrize("crop", [False, True], ids=["reference-grid", "cropped"])
def test_segmentation_one_layer(tmp_path, crop):
    """Body (label 1) with a tumour (label 6) carved out of it: one label map, no overlap, so
    Slicer writes one layer holding both label values."""
    direction = _direction(flipped=True)
    body, tumour = _body_and_tumour()
    labels = np.where(tumour, 6, np.where(body, 1, 0)).astype(np.uint8)
    seg_path = _segmentation_from(tmp_path, [(labels, ["body", "tumour"])], direction, crop)
    h = _header(seg_path)
    assert h["components"] == "1" and h["Segment1_LabelValue"] == "6"
    assert h["size"] == _expected_size(body, crop)

    got = read_labels(seg_path, reference=_ct_reference(tmp_path, direction))
    assert got.array.shape == SHAPE_KJI
    b, t = _value_of(got.names, "body"), _value_of(got.names, "tumour")
    np.testing.assert_array_equal(got.array == t, tumour)
    np.testing.assert_array_equal(got.array == b, body & ~tumour)
    np.testing.assert_array_equal(got.array > 0, body)


@pytest.mark.parametrize("crop", [False, True], ids=["reference-grid", "cropped"])
def test_segmentation_overlapping_layers(tmp_path, crop):
    """Body and tumour imported from two binary label maps, so the body segment includes the
    tumour's voxels: Slicer writes them as two layers. The flattened map gives the overlap to the
    tumour, and `tumour_mask` is the tumour segment's own voxels."""
    direction = _direction(flipped=True)
    body, tumour = _body_and_tumour()
    seg_path = _segmentation_from(tmp_path, [(body.astype(np.uint8), ["body"]),
                                             (tumour.astype(np.uint8), ["tumour"])], direction, crop)
    h = _header(seg_path)
    assert h["components"] == "2" and {h["Segment0_Layer"], h["Segment1_Layer"]} == {"0", "1"}
    assert h["size"] == _expected_size(body, crop)

    got = read_labels(seg_path, reference=_ct_reference(tmp_path, direction))
    assert got.array.shape == SHAPE_KJI
    b, t = _value_of(got.names, "body"), _value_of(got.names, "tumour")
    assert got.tumour_mask is not None
    np.testing.assert_array_equal(got.tumour_mask, tumour)
    np.testing.assert_array_equal(got.array == t, tumour)
    np.testing.assert_array_equal(got.array == b, body & ~tumour)
    np.testing.assert_array_equal(got.array > 0, body)
