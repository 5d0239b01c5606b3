"""DICOM RT Structure Sets (RTSTRUCT): ugrt's reader against an independent one, and on real-format files.

What is checked, and why:

* pydicom's own real `rtstruct.dcm` (a file ugrt did not write): ugrt's ROI numbers, names, types and
  every contour point agree with dicompyler-core, an RT reader used in the field. Its isocentres are
  no skin targets.
* The test's RTSTRUCT writer (pydicom, contours from skimage's find_contours on voxel masks) is
  checked by dicompyler-core and by a polygon fill with matplotlib, so the fixtures the other tests
  use are validated by readers that are not ugrt's.
* Round trip: a synthetic CT (NIfTI; identity, flipped and rotated in-plane directions) with BODY,
  PTV and GTV contours and MARKER points: read_labels fills the body and the GTV (not the larger
  PTV) onto the CT's grid voxel for voxel, the tumour centroid is where the ball is, the markers
  come back as targets in LPS metres.
* Refusals, each a FormatError naming the file (and ROI): contours between or across slices, no
  body ROI, a tumour cut by the scan range, no reference grid, a CT slice given as a structure set.
* A session's ct/ folder as a planning system exports it: a DICOM CT series with its RS*.dcm
  beside the slices.

dicompyler-core 0.5.6 predates pydicom 3: it imports `pydicom.dicomio.read_file` (removed in
pydicom 3; dicompyler-core issue #380), and for a file without file meta it expects
validate_file_meta to raise ValueError (pydicom 3 raises AttributeError) and then calls
`Dataset.fix_meta_info` (removed). The `dicompyler` fixture supplies read_file and, for such files
only, completes the file meta itself and hands dicompyler the dataset; its structure parsing, which
is what is compared, is its own either way.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pydicom
import pytest
import SimpleITK as sitk
from dicom_ct import write_ct_series
from matplotlib.path import Path as MplPath
from pydicom.data import get_testdata_file
from pydicom.dataelem import RawDataElement
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.sequence import Sequence
from pydicom.tag import Tag
from pydicom.uid import ExplicitVRLittleEndian, ImplicitVRLittleEndian, PYDICOM_IMPLEMENTATION_UID, generate_uid
from skimage.measure import find_contours

from ugrt.datasets.io import FormatError
from ugrt.datasets.labels import BODY_NAMES, TUMOUR_NAMES, find_label
from ugrt.datasets.markups import read_markups
from ugrt.datasets.rtstruct import read_rtstruct
from ugrt.datasets.session import find_ct
from ugrt.registration.ct_io import read_labels, read_volume

# dicompyler-core imports pydicom's deprecated pixel_data_handlers: its warning, not ugrt's
pytestmark = pytest.mark.filterwarnings("ignore:The 'pydicom.pixel_data_handlers' module:DeprecationWarning")

RTSTRUCT_SOP_CLASS = "1.2.840.10008.5.1.4.1.1.481.3"
CONTOUR_DATA = 0x30060050


# ---- an independent reader ------------------------------------------------------------------

@pytest.fixture
def dicompyler(monkeypatch):
    """A function path -> dicompyler-core DicomParser, working around its pydicom 2 imports."""
    import pydicom.dicomio

    monkeypatch.setattr(pydicom.dicomio, "read_file", pydicom.dcmread, raising=False)
    from dicompylercore import dicomparser

    def parse(path):
        ds = pydicom.dcmread(path, force=True)
        if "MediaStorageSOPClassUID" in ds.file_meta:
            return dicomparser.DicomParser(str(path))   # its own file reading
        # no file meta (pydicom's rtstruct.dcm): what its fix_meta_info fallback did under pydicom 2
        ds.file_meta = FileMetaDataset()
        ds.file_meta.MediaStorageSOPClassUID = ds.SOPClassUID
        ds.file_meta.MediaStorageSOPInstanceUID = ds.SOPInstanceUID
        ds.file_meta.TransferSyntaxUID = ImplicitVRLittleEndian if ds.original_encoding[0] else ExplicitVRLittleEndian
        return dicomparser.DicomParser(ds)

    return parse


def _dicompyler_contours(dp, roi_number) -> list[tuple[str, np.ndarray]]:
    """(geometry, N x 3 mm) of each contour dicompyler-core reads for an ROI (it groups them by z)."""
    planes = dp.GetStructureCoordinates(roi_number)
    out = []
    for plist in planes.values():
        for plane in plist:
            pts = np.array([[float(v) for v in p] for p in plane["data"]])
            assert plane["num_points"] == len(pts)
            out.append((str(plane["type"]), pts))
    return out


def _sorted(contours):
    # dicompyler regroups contours by plane: compare as sets, in one canonical order
    return sorted(contours, key=lambda c: (c[0], *np.round(c[1][0], 3), len(c[1])))


# ---- a synthetic CT and its structure set -------------------------------------------------------

SHAPE = (20, 50, 60)                   # k, j, i
SPACING = np.array([1.0, 1.0, 2.5])    # mm along i, j, k
ORIGIN = np.array([-31.7, 18.3, -142.5])
_c, _s = np.cos(np.radians(30)), np.sin(np.radians(30))
DIRECTIONS = {"identity": np.eye(3),
              "flipped-i": np.diag([-1.0, 1.0, 1.0]),    # an improper direction: i runs right to left
              "rotated-30": np.array([[_c, -_s, 0.0], [_s, _c, 0.0], [0.0, 0.0, 1.0]])}
BODY_AXES = ((29.5, 24.2), (25.3, 19.1))   # ellipse centre and semi-axes, in (i, j) voxels
GTV_CENTRE_IJK = np.array([31.4, 21.7, 9.3])
GTV_R, PTV_R = 7.0, 12.0                  # mm
MARKERS_IJK = {"M1": (0.4, 5.0), "M2": (2.5, 13.6)}   # angle on the body ellipse, slice (between slices is fine)


def _T(direction) -> np.ndarray:
    """Continuous (i, j, k) -> LPS mm, ITK's map: origin + D @ diag(spacing) @ ijk."""
    T = np.eye(4)
    T[:3, :3] = direction @ np.diag(SPACING)
    T[:3, 3] = ORIGIN
    return T


def _apply(T, pts):
    return np.asarray(pts, float) @ T[:3, :3].T + T[:3, 3]


def _masks(T, n_slices=SHAPE[0], centre_ijk=GTV_CENTRE_IJK):
    """body, GTV and PTV masks [k, j, i] on the grid; balls measured in mm at the voxel centres."""
    k, j, i = np.meshgrid(*(np.arange(n) for n in (n_slices, *SHAPE[1:])), indexing="ij")
    (ci, cj), (a, b) = BODY_AXES
    body = ((i - ci) / a) ** 2 + ((j - cj) / b) ** 2 <= 1.0
    d = np.linalg.norm(_apply(T, np.stack([i, j, k], -1).reshape(-1, 3)) - _apply(T, centre_ijk), axis=1)
    d = d.reshape(body.shape)
    return body, d <= GTV_R, d <= PTV_R


def _marker_mm(T) -> dict[str, np.ndarray]:
    (ci, cj), (a, b) = BODY_AXES
    return {n: _apply(T, [ci + a * np.cos(t), cj + b * np.sin(t), k]) for n, (t, k) in MARKERS_IJK.items()}


def outline(mask_kji, T, dz_slices=0.0):
    """Each slice's mask outlined by find_contours at 0.5 (between in and out voxel centres), as
    CLOSED_PLANAR contours in LPS mm; `dz_slices` moves them off their slice planes."""
    out = []
    for k in range(mask_kji.shape[0]):
        if not mask_kji[k].any():
            continue
        # padded so that no outline runs into the array's edge and stays open
        for c in find_contours(np.pad(mask_kji[k], 1).astype(float), 0.5):
            c = c - 1.0
            if np.allclose(c[0], c[-1]):
                c = c[:-1]          # DICOM closes the polygon itself: no repeated first point
            ijk = np.column_stack([c[:, 1], c[:, 0], np.full(len(c), k + dz_slices)])   # rows are j
            out.append(("CLOSED_PLANAR", _apply(T, ijk)))
    return out


def write_rtstruct(path, rois, frame_uid, study_uid=None, ct_series_uid=None):
    """An RT Structure Set written with pydicom; rois: (name, RTROIInterpretedType, contours), each
    contour (ContourGeometricType, N x 3 LPS mm). ROI numbers count from 1 in list order."""
    sop_uid = generate_uid()
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = RTSTRUCT_SOP_CLASS
    meta.MediaStorageSOPInstanceUID = sop_uid
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    meta.ImplementationClassUID = PYDICOM_IMPLEMENTATION_UID
    ds = Dataset()
    ds.file_meta = meta
    ds.SOPClassUID, ds.SOPInstanceUID = RTSTRUCT_SOP_CLASS, sop_uid
    ds.Modality = "RTSTRUCT"
    ds.PatientName, ds.PatientID = "Test^Phantom", "UGRT0001"
    ds.StudyInstanceUID = study_uid or generate_uid()
    ds.SeriesInstanceUID = generate_uid()    # a structure set is a series of its own, never the CT's
    ds.SeriesNumber, ds.InstanceNumber = 99, 1
    ds.StructureSetLabel, ds.StructureSetDate, ds.StructureSetTime = "ugrt test", "20240101", "120000"
    ref_series = Dataset()
    ref_series.SeriesInstanceUID = ct_series_uid or generate_uid()   # the CT it was drawn on
    ref_study = Dataset()
    ref_study.ReferencedSOPClassUID = "1.2.840.10008.3.1.2.3.1"   # Detached Study Management (retired, as TPSs write)
    ref_study.ReferencedSOPInstanceUID = ds.StudyInstanceUID
    ref_study.RTReferencedSeriesSequence = Sequence([ref_series])
    frame = Dataset()
    frame.FrameOfReferenceUID = frame_uid
    frame.RTReferencedStudySequence = Sequence([ref_study])
    ds.ReferencedFrameOfReferenceSequence = Sequence([frame])
    ss_rois, roi_contours, observations = [], [], []
    for n, (name, kind, contours) in enumerate(rois, start=1):
        r = Dataset()
        r.ROINumber, r.ReferencedFrameOfReferenceUID, r.ROIName, r.ROIGenerationAlgorithm = n, frame_uid, name, "MANUAL"
        ss_rois.append(r)
        items = []
        for geometry, pts in contours:
            c = Dataset()
            c.ContourGeometricType = geometry
            c.NumberOfContourPoints = len(pts)
            # the DS text as the file holds it (16 characters a value at most), even length; set raw,
            # since pydicom's conversion of 10^5 values one by one takes seconds
            text = "\\".join(f"{v:.4f}" for v in np.asarray(pts, float).ravel()).encode()
            text += b" " * (len(text) % 2)
            c[CONTOUR_DATA] = RawDataElement(Tag(CONTOUR_DATA), "DS", len(text), text, 0, False, True)
            items.append(c)
        rc = Dataset()
        rc.ReferencedROINumber, rc.ROIDisplayColor = n, [255, 0, 0]
        rc.ContourSequence = Sequence(items)
        roi_contours.append(rc)
        o = Dataset()
        o.ObservationNumber, o.ReferencedROINumber, o.RTROIInterpretedType, o.ROIInterpreter = n, n, kind, ""
        observations.append(o)
    ds.StructureSetROISequence = Sequence(ss_rois)
    ds.ROIContourSequence = Sequence(roi_contours)
    ds.RTROIObservationsSequence = Sequence(observations)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # the writer converts each value it writes; as numpy arrays, unvalidated (they are ours), 10x faster
    mode, as_numpy = pydicom.config.settings.writing_validation_mode, pydicom.config.use_DS_numpy
    pydicom.config.settings.writing_validation_mode = pydicom.config.IGNORE
    pydicom.config.DS_numpy(True)
    try:
        ds.save_as(path, enforce_file_format=True)
    finally:
        pydicom.config.settings.writing_validation_mode = mode
        pydicom.config.DS_numpy(as_numpy)
    return path


def _hu(body, gtv):
    hu = np.full(body.shape, -1000, np.int16)
    hu[body] = 40
    hu[gtv] = 70
    return hu


def _itk_image(hu, direction):
    img = sitk.GetImageFromArray(hu)
    img.SetSpacing(SPACING.tolist())
    img.SetOrigin(ORIGIN.tolist())
    img.SetDirection(direction.ravel().tolist())
    return img


def _case(tmp_path, direction, body_type="EXTERNAL", body_name="BODY", gtv_dz=0.0, markers=True):
    """A NIfTI CT and its structure set; returns (ct path, rt path, T, body, gtv, ptv)."""
    T = _T(direction)
    body, gtv, ptv = _masks(T)
    ct = tmp_path / "ct.nii.gz"
    img = _itk_image(_hu(body, gtv), direction)
    # the test's own index map is ITK's (so the contours lie where the CT's voxels are)
    np.testing.assert_allclose(img.TransformContinuousIndexToPhysicalPoint((1.5, 2.0, 3.0)),
                               _apply(T, [1.5, 2.0, 3.0]), atol=1e-9)
    sitk.WriteImage(img, str(ct))
    rois = [(body_name, body_type, outline(body, T)),
            ("PTV_1", "PTV", outline(ptv, T)),          # before the GTV: the GTV is chosen by type, not order
            ("GTV_1", "GTV", outline(gtv, T, gtv_dz))]
    if markers:
        rois += [(n, "MARKER", [("POINT", p[None])]) for n, p in _marker_mm(T).items()]
    rt = write_rtstruct(tmp_path / "RS.test.dcm", rois, generate_uid())
    return ct, rt, T, body, gtv, ptv


def _fill(contours_mm, T, shape):
    """Voxels whose centres lie inside an odd number of a slice's contours (matplotlib's point in
    polygon, not ugrt's fill)."""
    inv = np.linalg.inv(T)
    j, i = np.mgrid[:shape[1], :shape[2]]
    centres = np.column_stack([i.ravel(), j.ravel()]).astype(float)
    mask = np.zeros(shape, bool)
    for _, pts in contours_mm:
        ijk = _apply(inv, pts)
        k = int(round(ijk[0, 2]))
        assert np.allclose(ijk[:, 2], k, atol=1e-3)     # on a slice plane
        inside = MplPath(ijk[:, :2]).contains_points(centres).reshape(shape[1:])
        mask[k] ^= inside
    return mask


def _refused(path, *patterns):
    """pytest.raises for a FormatError whose message names `path` and matches each pattern."""
    return pytest.raises(FormatError, match=re.escape(str(path)) + ".*" + ".*".join(patterns))


# ---- 1. a real structure set ------------------------------------------------------------------------

def test_pydicom_rtstruct_matches_dicompyler(dicompyler):
    path = get_testdata_file("rtstruct.dcm")
    rt = read_rtstruct(path)
    dp = dicompyler(path)
    assert dp.GetSOPClassUID() == "rtss"
    structures = dp.GetStructures()
    assert sorted(r.number for r in rt.rois) == sorted(structures) == [1, 2, 3]
    for roi in rt.rois:
        s = structures[roi.number]
        assert roi.name == str(s["name"]).strip()
        assert roi.interpreted_type == str(s["type"]).strip().upper()
        theirs = _dicompyler_contours(dp, roi.number)
        ours = [(c.geometry, c.points_lps_m) for c in roi.contours]
        assert len(ours) == len(theirs) > 0
        for (g1, p1), (g2, p2) in zip(_sorted(ours), _sorted(theirs)):
            assert g1 == g2
            np.testing.assert_allclose(p1, p2 / 1000.0, rtol=0, atol=1e-12)   # mm -> m, DICOM's LPS kept
    assert [(r.number, r.interpreted_type) for r in rt.rois] == [(1, "EXTERNAL"), (2, "ISOCENTER"), (3, "ISOCENTER")]
    assert rt.body().number == 1 and rt.tumour() is None
    assert sum(len(c.points_lps_m) for c in rt.body().closed) == 17
    assert rt.frame_of_reference_uid == "1.2.826.0.1.3680043.8.498.2010020400001.2"


def test_isocentres_are_no_skin_targets():
    path = get_testdata_file("rtstruct.dcm")
    # an isocentre lies inside the patient, where the probe cannot go
    with _refused(path, "no skin target"):
        read_markups(path)


def test_isocentre_refusal_says_what_the_points_are():
    path = get_testdata_file("rtstruct.dcm")
    with pytest.raises(FormatError) as e:
        read_markups(path)
    assert "no POINT contour" not in str(e.value) and "ISOCENTER" in str(e.value).upper()


# ---- 2. the fixture writer, checked by other readers ------------------------------------------

def test_written_rtstruct_read_by_dicompyler(tmp_path, dicompyler):
    T = _T(DIRECTIONS["rotated-30"])
    body, gtv, ptv = _masks(T)
    markers = _marker_mm(T)
    rois = [("BODY", "EXTERNAL", outline(body, T)), ("PTV_1", "PTV", outline(ptv, T)),
            ("GTV_1", "GTV", outline(gtv, T))] + [(n, "MARKER", [("POINT", p[None])]) for n, p in markers.items()]
    path = write_rtstruct(tmp_path / "RS.test.dcm", rois, generate_uid())
    assert path.read_bytes()[128:132] == b"DICM"     # a Part 10 file, preamble and file meta
    dp = dicompyler(path)
    assert dp.GetSOPClassUID() == "rtss"
    structures = dp.GetStructures()
    assert {n: (s["name"], s["type"], s["empty"]) for n, s in structures.items()} == {
        n: (name, kind, False) for n, (name, kind, _) in enumerate(rois, start=1)}
    for n, (name, kind, written) in enumerate(rois, start=1):
        read = _dicompyler_contours(dp, n)
        assert len(read) == len(written)
        for (g1, p1), (g2, p2) in zip(_sorted(written), _sorted(read)):
            assert g1 == g2
            np.testing.assert_allclose(p2, p1, atol=1e-4)   # the 4 decimals written
    # the contours dicompyler read enclose exactly the masks' voxel centres
    for n, mask in ((1, body), (2, ptv), (3, gtv)):
        assert np.array_equal(_fill(_dicompyler_contours(dp, n), T, SHAPE), mask)
    for n, name in ((4, "M1"), (5, "M2")):
        ((geometry, p),) = _dicompyler_contours(dp, n)
        assert geometry == "POINT"
        np.testing.assert_allclose(p[0], markers[name], atol=1e-4)


# ---- 3. round trip on a synthetic CT -------------------------------------------------------------

@pytest.mark.parametrize("direction", list(DIRECTIONS))
def test_round_trip_body_gtv_and_markers(tmp_path, direction):
    ct_path, rt_path, T, body, gtv, ptv = _case(tmp_path, DIRECTIONS[direction])
    ct = read_volume(ct_path)
    lab = read_labels(rt_path, reference=ct)
    assert lab.same_grid(ct)
    filled = lab.array > 0
    dice = 2 * np.count_nonzero(filled & body) / (np.count_nonzero(filled) + np.count_nonzero(body))
    assert dice > 0.97
    # find_contours' outline runs between in and out voxel centres: the fill gives the mask back exactly
    assert np.count_nonzero(filled ^ body) == 0
    assert np.array_equal(lab.array == 2, gtv)
    assert np.count_nonzero(gtv) < np.count_nonzero(ptv)     # a distinct, larger PTV was not taken
    assert lab.tumour_mask is not None and np.array_equal(lab.tumour_mask, gtv)
    assert find_label(lab.names, *BODY_NAMES) == 1
    assert find_label(lab.names, *TUMOUR_NAMES) == 2
    centroid = lab.ijk_to_ct(np.argwhere(lab.array == 2)[:, ::-1].astype(float)).mean(axis=0)
    true_centre = _apply(T, GTV_CENTRE_IJK) / 1000.0
    assert np.linalg.norm(centroid - true_centre) < 0.2e-3
    got = {m.name: m.lps_m for m in read_markups(rt_path)}
    assert set(got) == {"M1", "M2"}
    for name, p_mm in _marker_mm(T).items():
        np.testing.assert_allclose(got[name], p_mm / 1000.0, atol=1e-7)


# ---- 4. refusals ---------------------------------------------------------------------------------

@pytest.mark.parametrize("how", ["half a slice", "tilted"])
def test_contour_off_the_slices_is_refused(tmp_path, how):
    d = DIRECTIONS["identity"]
    if how == "half a slice":
        ct, rt, *_ = _case(tmp_path, d, gtv_dz=0.5)
        roi = "ROI 3 (GTV_1)"
    else:
        T = _T(d)
        body, gtv, ptv = _masks(T)
        sitk.WriteImage(_itk_image(_hu(body, gtv), d), str(tmp_path / "ct.nii.gz"))
        ct = tmp_path / "ct.nii.gz"
        contours = outline(body, T)
        g, p = contours[3]
        p = p.copy()
        p[:, 2] += 0.4 * (p[:, 0] - p[:, 0].min()) / np.ptp(p[:, 0]) * SPACING[2]   # 0.4 slice across the contour
        contours[3] = (g, p)
        rt = write_rtstruct(tmp_path / "RS.test.dcm", [("BODY", "EXTERNAL", contours),
                                                       ("GTV_1", "GTV", outline(gtv, T))], generate_uid())
        roi = "ROI 1 (BODY)"
    with _refused(rt, re.escape(roi), "between or across"):
        read_labels(rt, reference=read_volume(ct))


def test_no_body_roi_is_refused(tmp_path):
    ct, rt, *_ = _case(tmp_path, DIRECTIONS["identity"], body_type="ORGAN", body_name="Liver")
    with _refused(rt, "no ROI of type EXTERNAL", "Liver"):
        read_labels(rt, reference=read_volume(ct))
    # the control: the same outline without a type but named as a body is taken
    ct, rt, _, body, gtv, _ = _case(tmp_path, DIRECTIONS["identity"], body_type="", body_name="Skin")
    lab = read_labels(rt, reference=read_volume(ct))
    assert np.array_equal(lab.array > 0, body) and np.array_equal(lab.array == 2, gtv)


def test_tumour_cut_by_the_scan_range_is_refused(tmp_path):
    d = DIRECTIONS["identity"]
    T = _T(d)
    # drawn on a longer scan: the ball (slices 16-20) reaches past the CT's last slice, 19
    body, gtv, _ = _masks(T, n_slices=SHAPE[0] + 6, centre_ijk=np.array([31.4, 21.7, 18.0]))
    assert gtv[SHAPE[0]:].any() and gtv[:SHAPE[0]].any()
    ct = tmp_path / "ct.nii.gz"
    sitk.WriteImage(_itk_image(_hu(body[:SHAPE[0]], gtv[:SHAPE[0]]), d), str(ct))
    rt = write_rtstruct(tmp_path / "RS.test.dcm", [("BODY", "EXTERNAL", outline(body[:SHAPE[0]], T)),
                                                   ("GTV_1", "GTV", outline(gtv, T))], generate_uid())
    with _refused(rt, re.escape("ROI 2 (GTV_1)"), "beyond the CT's 0 to 19", "cuts the tumour"):
        read_labels(rt, reference=read_volume(ct))


def test_rtstruct_without_reference_grid_is_refused(tmp_path):
    _, rt, *_ = _case(tmp_path, DIRECTIONS["identity"])
    with _refused(rt, "no voxel grid of its own"):
        read_labels(rt)


def test_ct_slice_is_no_rtstruct():
    path = get_testdata_file("CT_small.dcm")
    with _refused(path, "Modality", "expected RTSTRUCT, got 'CT'"):
        read_rtstruct(path)


# ---- 5. a session's ct/ folder as a planning system exports it ---------------------------------

@pytest.mark.parametrize("layout", ["ct/dicom", "ct", "ct/dicom, RS in ct"])
def test_session_ct_folder_with_rtstruct(tmp_path, layout):
    # a proper rotation: a DICOM series has no improper direction, its slice axis is the cross
    # product of ImageOrientationPatient's rows and columns (a flipped i would reverse k)
    d = DIRECTIONS["rotated-30"]
    T = _T(d)
    body, gtv, ptv = _masks(T)
    study, series, frame = generate_uid(), generate_uid(), generate_uid()
    ct_dir = tmp_path / "ct"
    slices = ct_dir if layout == "ct" else ct_dir / "dicom"
    write_ct_series(slices, _itk_image(_hu(body, gtv), d), study, series, frame)
    rois = [("BODY", "EXTERNAL", outline(body, T)), ("PTV_1", "PTV", outline(ptv, T)),
            ("GTV_1", "GTV", outline(gtv, T))] + [(n, "MARKER", [("POINT", p[None])]) for n, p in _marker_mm(T).items()]
    rs = write_rtstruct((ct_dir if layout == "ct/dicom, RS in ct" else slices) / "RS.test.dcm", rois, frame,
                         study_uid=study, ct_series_uid=series)
    # the structure set (a series of its own, no pixels) beside the slices: GDCM lists one series
    assert sitk.ImageSeriesReader.GetGDCMSeriesIDs(str(slices)) == (series,)
    found = find_ct(ct_dir)
    assert found.volume == slices
    assert found.labels == rs and found.targets == rs
    ct = read_volume(found.volume)
    assert ct.array.shape == SHAPE
    np.testing.assert_allclose(ct.index_to_ct[:3] * 1000.0, T[:3], atol=1e-5)
    lab = read_labels(found.labels, reference=ct)
    assert np.array_equal(lab.array > 0, body) and np.array_equal(lab.array == 2, gtv)
    assert sorted(m.name for m in read_markups(found.targets)) == ["M1", "M2"]
    # the same contours in another frame of reference: drawn on another CT of the same slice planes
    other = write_rtstruct(tmp_path / "RS.other.dcm", rois, generate_uid(), study_uid=study, ct_series_uid=series)
    with pytest.raises(FormatError, match="drawn on another CT") as e:
        read_labels(other, reference=ct)
    assert e.value.path == other and e.value.field == "ReferencedFrameOfReferenceSequence"


def test_scanline_fill_is_the_centre_inside_rule():
    """ugrt's vectorised fill against scikit-image's per-pixel point-in-polygon, on concave stars
    and self-crossing polygons (even-odd), partly off the grid."""
    from skimage.draw import polygon

    from ugrt.datasets.rtstruct import polygon_mask

    rng = np.random.default_rng(7)
    for n in range(40):
        m = int(rng.integers(3, 60))
        t = np.sort(rng.uniform(0, 2 * np.pi, m)) if n % 2 else rng.uniform(0, 2 * np.pi, m)   # odd n: simple
        r = rng.uniform(5, 30, m)
        ij = np.column_stack([35 + r * np.cos(t), 25 + r * np.sin(t)]) + rng.uniform(-0.5, 0.5, (m, 2))
        want = np.zeros((50, 70), bool)
        rr, cc = polygon(ij[:, 1], ij[:, 0], want.shape)
        want[rr, cc] = True
        assert np.array_equal(polygon_mask(ij, want.shape), want), n


def test_phantom_from_ct_says_it_takes_a_label_map(tmp_path):
    from ugrt.datasets.phantom_fromct import body_from_ct

    ct, rt, *_ = _case(tmp_path, DIRECTIONS["identity"])
    with pytest.raises(FormatError, match="an RT structure set: `--from-ct` takes a label map") as e:
        body_from_ct(ct, rt, np.random.default_rng(0))
    assert e.value.path == rt
