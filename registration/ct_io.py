"""CT volumes and label maps through SimpleITK, in CT physical coordinates (LPS, metres).

ITK reads NIfTI (RAS on disk) into LPS itself, and NRRD / MHA / DICOM are LPS already, so one
index-to-physical map serves every format: p_lps_mm = origin + D @ (spacing * ijk).
3D Slicer `.seg.nrrd` files carry segment names and label values in `SegmentN_*` header keys and
may stack overlapping segments as layers (a vector image); both are flattened into one label map,
the smaller segment winning where two overlap (the tumour keeps its own voxels for its statistics).
SimpleITK is imported by the readers and writers, not by this module: a localisation that the CT
cache serves reads no volume and need not load it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..datasets.io import FormatError, itk_unreadable
from ..datasets.labels import BODY_NAMES, TUMOUR_NAMES, find_label, slicer_segments  # noqa: F401  (find_label: re-exported)
from ..datasets.rtstruct import contour_slices, fill_roi, is_rtstruct, read_rtstruct, series_frame_of_reference


@dataclass
class Volume:
    """A scalar volume: `array` indexed [k, j, i] (SimpleITK's numpy order), geometry in metres."""

    array: np.ndarray
    spacing_m: np.ndarray     # (3,) along i, j, k
    origin_m: np.ndarray      # (3,) LPS
    direction: np.ndarray     # 3x3, columns are the i, j, k axes in LPS
    path: Path | None = None
    names: dict[int, str] = field(default_factory=dict)  # label value -> name (label maps)
    tumour_mask: np.ndarray | None = None  # [k, j, i] the tumour segment's own voxels (layered .seg.nrrd)

    @property
    def index_to_ct(self) -> np.ndarray:
        """4x4 map from continuous (i, j, k) index to LPS metres."""
        T = np.eye(4)
        T[:3, :3] = self.direction @ np.diag(self.spacing_m)
        T[:3, 3] = self.origin_m
        return T

    def ijk_to_ct(self, ijk: np.ndarray) -> np.ndarray:
        T = self.index_to_ct
        return np.asarray(ijk, float) @ T[:3, :3].T + T[:3, 3]

    def ct_to_ijk(self, p_ct: np.ndarray) -> np.ndarray:
        T = np.linalg.inv(self.index_to_ct)
        return np.asarray(p_ct, float) @ T[:3, :3].T + T[:3, 3]

    def same_grid(self, other: "Volume", tol: float = 1e-6) -> bool:
        return (self.array.shape == other.array.shape and np.allclose(self.spacing_m, other.spacing_m, atol=tol)
                and np.allclose(self.origin_m, other.origin_m, atol=tol) and np.allclose(self.direction, other.direction, atol=1e-6))


def _read_image(path: Path) -> sitk.Image:
    import SimpleITK as sitk

    if not path.exists():
        raise FormatError(path, None, "CT file or folder not found")
    try:
        if path.is_dir():
            reader = sitk.ImageSeriesReader()
            series = reader.GetGDCMSeriesIDs(str(path))
            if not series:
                raise FormatError(path, None, "folder holds no DICOM series")
            if len(series) > 1:
                raise FormatError(path, None, f"folder holds {len(series)} DICOM series; keep one per folder")
            files = reader.GetGDCMSeriesFileNames(str(path), series[0])
            if len(files) < 2:
                raise FormatError(path, None, "DICOM series has fewer than 2 slices")
            _check_slice_positions(path, files)
            reader.SetFileNames(files)
            return reader.Execute()
        _check_nifti_length(path)
        return sitk.ReadImage(str(path))
    except RuntimeError as e:
        raise itk_unreadable(path, e) from None


SLICE_STEP_TOL = 0.05   # share of the series' slice step two neighbouring slices may deviate from it


def _check_slice_positions(folder: Path, files: list[str]) -> None:
    """Refuse a DICOM series whose slices are not evenly spaced along the slice normal.

    ITK builds one spacing for the whole volume (and only warns): a missing slice would put every
    slice after the gap at the wrong place. Positions come from each file's ImagePositionPatient
    (0020|0032) projected on the normal of its ImageOrientationPatient (0020|0037); a series that
    has neither (no patient geometry) is left to ITK.
    """
    import SimpleITK as sitk

    pos, normal = [], None
    for f in files:
        r = sitk.ImageFileReader()
        r.SetFileName(f)
        r.ReadImageInformation()
        if not (r.HasMetaDataKey("0020|0032") and r.HasMetaDataKey("0020|0037")):
            return
        try:
            if normal is None:
                o = np.array(r.GetMetaData("0020|0037").split("\\"), float)
                normal = np.cross(o[:3], o[3:6])
            pos.append(np.array(r.GetMetaData("0020|0032").split("\\"), float)[:3])
        except (ValueError, IndexError):
            raise FormatError(Path(f), "ImagePositionPatient/ImageOrientationPatient",
                              "expected 3 and 6 numbers separated by '\\'") from None
    d = np.diff(np.array(pos) @ normal)
    step = float(np.median(d))
    bad = np.abs(d - step) > SLICE_STEP_TOL * abs(step)
    if abs(step) < 1e-6 or bad.any():
        i = int(np.argmax(np.abs(d - step)))
        raise FormatError(folder, "ImagePositionPatient",
                          f"DICOM slices are not evenly spaced along the slice normal: {Path(files[i]).name} -> "
                          f"{Path(files[i + 1]).name} is {abs(d[i]):.2f} mm where the series steps {abs(step):.2f} mm "
                          f"({int(bad.sum())} uneven gap(s) in {len(files)} slices: missing, duplicate or extra "
                          "slices?)")


def _nifti_sizes(header: bytes) -> tuple[int, int] | None:
    """(vox_offset, voxel bytes) a NIfTI-1 / NIfTI-2 / Analyze header announces; None when it is not one."""
    import struct

    for end in "<>":
        n = struct.unpack(end + "i", header[:4])[0] if len(header) >= 4 else 0
        if n == 348 and len(header) >= 348:       # NIfTI-1 and Analyze 7.5
            dim = struct.unpack(end + "8h", header[40:56])
            bitpix = struct.unpack(end + "h", header[72:74])[0]
            offset = struct.unpack(end + "f", header[108:112])[0]
        elif n == 540 and len(header) >= 540:     # NIfTI-2
            bitpix = struct.unpack(end + "h", header[14:16])[0]
            dim = struct.unpack(end + "8q", header[16:80])
            offset = struct.unpack(end + "q", header[168:176])[0]
        else:
            continue
        if not 1 <= dim[0] <= 7 or min(dim[1:dim[0] + 1]) < 0 or bitpix <= 0 or not np.isfinite(offset):
            return None   # let ITK say what is wrong with the header
        return int(offset), (int(np.prod(dim[1:dim[0] + 1], dtype=np.int64)) * bitpix + 7) // 8
    return None


def _check_nifti_length(path: Path) -> None:
    """Refuse a NIfTI (or Analyze .hdr/.img pair) whose voxel data stops before the header's size.

    ITK reads a cut file without a word, the missing voxels as zeros (0 HU: water). For .nii the
    file size tells; for a .gz its trailer, and when that disagrees, decompressing it (streaming)
    to its end or to where its data breaks off.
    """
    import gzip
    import zlib

    name = path.name.lower()
    if name.endswith((".nii", ".nii.gz")):
        data = path
    elif name.endswith((".hdr", ".hdr.gz")):
        stem = path.name[: -len(".hdr.gz")] if name.endswith(".gz") else path.name[: -len(".hdr")]
        found = [f for f in (path.parent / f"{stem}.img", path.parent / f"{stem}.img.gz") if f.is_file()]
        if not found:
            return    # ITK says the data file is missing
        data = found[0]   # vox_offset counts into the .img (0 as a rule)
    else:
        return
    gz = data.name.lower().endswith(".gz")
    head = b""
    try:
        with (gzip.open(path, "rb") if name.endswith(".gz") else open(path, "rb")) as f:
            while len(head) < 540 and (chunk := f.read1(540 - len(head))):
                head += chunk
    except (OSError, EOFError, zlib.error):
        pass          # not gzip, or cut inside the header: judged on what there is
    sizes = _nifti_sizes(head)
    if sizes is None:
        return        # not a NIfTI / Analyze header: ITK's own message names the file
    offset, nbytes = sizes
    expected = offset + nbytes
    if gz:
        # gzip's last 4 bytes give the stream's length mod 2^32: equal to the header's, the file is
        # whole (a cut file ends in compressed data, which matches once in 4e9); else count.
        with open(data, "rb") as f:
            f.seek(0, os.SEEK_END)
            if f.tell() >= 18:   # the smallest gzip stream
                f.seek(-4, os.SEEK_END)
                if int.from_bytes(f.read(4), "little") == expected % 2 ** 32:
                    return
        found_bytes = 0
        try:
            with gzip.open(data, "rb") as f:
                for chunk in iter(lambda: f.read1(1 << 20), b""):   # read1: a cut ends the last call only
                    found_bytes += len(chunk)
        except (OSError, EOFError, zlib.error):
            pass      # the compressed stream breaks off here: what was read is what the file holds
    else:
        found_bytes = data.stat().st_size
    if found_bytes < expected:
        what = "decompressed bytes" if gz else "bytes"
        raise FormatError(data, None, f"file truncated: expected {expected} {what} (header and voxels), found "
                                      f"{found_bytes}: copy the file again")


def _to_volume(img: sitk.Image, path: Path) -> Volume:
    import SimpleITK as sitk

    if img.GetDimension() != 3:
        raise FormatError(path, None, f"expected a 3-D volume, got {img.GetDimension()}-D")
    D = np.array(img.GetDirection(), dtype=float).reshape(3, 3)
    _check_spacing(np.array(img.GetSpacing(), float), path)
    return Volume(sitk.GetArrayFromImage(img), np.array(img.GetSpacing(), float) / 1000.0,
                  np.array(img.GetOrigin(), float) / 1000.0, D, path)


SPACING_RANGE_MM = (0.05, 20.0)   # plausible voxel sizes: micro-CT to the thickest clinical slices


def _check_spacing(spacing_mm: np.ndarray, path: Path) -> None:
    """Refuse voxel sizes no CT has: a header written in metres (1 mm -> 0.001) or in micrometres."""
    lo, hi = SPACING_RANGE_MM
    if not np.all(np.isfinite(spacing_mm)) or np.any(spacing_mm < lo) or np.any(spacing_mm > hi):
        raise FormatError(path, "spacing", f"voxel spacing {[float(f'{v:.6g}') for v in spacing_mm]} is outside "
                                           f"{lo:g}-{hi:g} mm per axis: the header's spacing is in mm (is it written "
                                           "in metres or another unit?)")


def read_volume(path: Path | str) -> Volume:
    """A CT in HU (NIfTI, NRRD, MHA/MHD, or a DICOM series folder) as a float32 Volume."""
    import SimpleITK as sitk

    path = Path(path)
    img = _read_image(path)
    if img.GetDimension() != 3:   # before the cast, which fails on 4-D series with an ITK message
        raise FormatError(path, None, f"expected a 3-D volume, got {img.GetDimension()}-D")
    if img.GetNumberOfComponentsPerPixel() != 1:
        raise FormatError(path, None, f"expected a scalar CT, got {img.GetNumberOfComponentsPerPixel()} components per voxel")
    vol = _to_volume(sitk.Cast(img, sitk.sitkFloat32), path)
    if not np.isfinite(vol.array).all():
        raise FormatError(path, None, "CT holds NaN or infinite values")
    return vol


def read_labels(path: Path | str, names: dict[int, str] | None = None, reference: Volume | None = None) -> Volume:
    """A label map (NIfTI / NRRD / MHA / Slicer .seg.nrrd) as an int32 Volume with value -> name.

    With `reference`, a label map on another grid is resampled onto it (nearest neighbour). A DICOM
    RT structure set has no grid of its own: its contours are filled onto `reference`'s.
    """
    import SimpleITK as sitk

    path = Path(path)
    if is_rtstruct(path):
        return _rtstruct_labels(path, reference)
    img = _read_image(path)
    _check_whole_numbers(img, path)
    segs = slicer_segments(img)
    ncomp = img.GetNumberOfComponentsPerPixel()
    where = _segment_layers(path, segs, ncomp)
    seg_names = {n: s.get("Name", s.get("ID", f"segment{n}")) for n, s in zip(where, segs)}
    views = None
    if ncomp > 1:
        # Layered .seg.nrrd: each component is a layer; (layer, value) pairs map to segments.
        layers = [sitk.VectorIndexSelectionCast(img, c, sitk.sitkInt32) for c in range(ncomp)]
        views = [sitk.GetArrayViewFromImage(la) for la in layers]
        arr = np.zeros(views[0].shape, np.int32)
        # Layers exist because segments overlap (a tumour inside the body): where they do, the
        # smaller, more specific segment wins, so paint the largest first. (Masks are recomputed
        # rather than kept: a few dozen organs at full CT size would not fit in memory.)
        size = {n: int(np.count_nonzero(_in_segment(views, *w))) for n, w in where.items()}
        for n in sorted(where, key=lambda n: -size[n]):
            arr[_in_segment(views, *where[n])] = n
        img = sitk.GetImageFromArray(arr)
        img.CopyInformation(layers[0])
    else:
        img = sitk.Cast(img, sitk.sitkInt32)
        if len(where) == 1 and where[1][1] is None:   # one segment, no label value (Slicer <= 4.10)
            img = sitk.Cast(img != 0, sitk.sitkInt32)
        seg_names = {where[n][1] or 1: name for n, name in seg_names.items()}   # single layer: values as stored
    all_names = {**seg_names, **(names or {})}
    vol = _to_volume(img, path)
    vol.names = all_names
    tval = find_label(all_names, *TUMOUR_NAMES)
    if views is not None and tval in where:
        # the tumour's statistics come from its own voxels, also those a smaller overlapping segment won
        vol.tumour_mask = np.array(_in_segment(views, *where[tval]))
    del views
    # On its own grid: a label map cropped through the tumour. Not when the grid is the labels'
    # bounding box (Slicer 4.11 saves segmentations cropped so): there a tumour alone touches every
    # edge without being cut, and the CT's grid (the scan range) is what can cut it.
    if reference is None or not cropped_to_labels(vol):
        check_tumour_not_cut(vol)
    if reference is not None and not vol.same_grid(reference):
        _check_tumour_inside(vol, reference)
        _check_labels_cover(vol, reference)
        mask = vol.tumour_mask
        vol = _to_volume(_resample_onto(img, reference), path)
        vol.names = all_names
        if mask is not None:
            m = sitk.GetImageFromArray(mask.astype(np.uint8))
            m.CopyInformation(img)
            vol.tumour_mask = sitk.GetArrayFromImage(_resample_onto(m, reference)) > 0
    vol.array = vol.array.astype(np.int32)
    lo = int(vol.array.min())
    if lo < 0:   # a label map holds 0 and label values; HU go down to -1000
        raise FormatError(path, None, f"not a label map: it holds negative values (down to {lo}); label maps hold "
                                      "0 for background and positive label values (is this the CT itself?)")
    if not (vol.array > 0).any():
        raise FormatError(path, None, "label map is empty (no voxel > 0)")
    return vol


def _rtstruct_labels(path: Path, reference: Volume | None) -> Volume:
    """The structure set's body (label 1) and tumour (label 2) filled onto the CT's grid; only the
    two ugrt uses, named so that the body and tumour names find them (the ROI's own name after)."""
    if reference is None:
        raise FormatError(path, None, "an RT structure set has no voxel grid of its own: read it with its CT")
    rt = read_rtstruct(path)
    ct_frame = series_frame_of_reference(reference.path) if reference.path and reference.path.is_dir() else None
    if ct_frame and rt.frame_of_reference_uid and ct_frame != rt.frame_of_reference_uid:
        # a DICOM CT says which patient space it is in: contours drawn in another are another scan's
        raise FormatError(path, "ReferencedFrameOfReferenceSequence", f"frame of reference "
                          f"{rt.frame_of_reference_uid} is not the CT's ({ct_frame}, {reference.path}): "
                          "this structure set was drawn on another CT")
    body = rt.body() or _roi_named(rt, BODY_NAMES)
    if body is None:
        raise FormatError(path, "RTROIObservationsSequence", "no ROI of type EXTERNAL (or named "
                          f"{', '.join(BODY_NAMES)}) with closed contours: the body outline is needed; ROIs: "
                          + ", ".join(f"{r.name} ({r.interpreted_type or 'no type'})" for r in rt.rois))
    tumour = rt.tumour() or _roi_named(rt, TUMOUR_NAMES)
    shape, T = reference.array.shape, reference.index_to_ct
    arr = np.zeros(shape, np.int32)
    body_mask = fill_roi(body, shape, T, path)
    if not body_mask.any():
        raise FormatError(path, f"ROI {body.number} ({body.name})", "its contours cover no voxel of the CT")
    arr[body_mask] = 1
    vol = Volume(arr, reference.spacing_m.copy(), reference.origin_m.copy(), reference.direction.copy(), path,
                 {1: f"body ({body.name})"})
    if tumour is not None and tumour is not body:
        ks = [k for k, _ in contour_slices(tumour, T, path)]
        if min(ks) < 0 or max(ks) >= shape[0]:
            raise FormatError(path, f"ROI {tumour.number} ({tumour.name})",
                              f"the tumour's contours reach slices {min(ks)} to {max(ks)}, beyond the CT's 0 to "
                              f"{shape[0] - 1}: the scan range cuts the tumour, so its centroid would be wrong")
        mask = fill_roi(tumour, shape, T, path)
        if mask.any():
            arr[mask] = 2   # inside the body: the tumour wins where the two overlap
            vol.names[2] = f"tumour ({tumour.name})"
            vol.tumour_mask = mask
            check_tumour_not_cut(vol)
    return vol


def _roi_named(rt, names: tuple[str, ...]):
    """The first ROI with closed contours whose name matches (labels.py's matching), or None."""
    closed = {r.number: r.name for r in rt.rois if r.closed}
    n = find_label(closed, *names)
    return next((r for r in rt.rois if r.number == n), None) if n is not None else None


def _resample_onto(img: sitk.Image, reference: Volume) -> sitk.Image:
    """`img` on the reference's grid, nearest neighbour (label values stay label values), 0 outside."""
    import SimpleITK as sitk

    ref = sitk.Image([int(x) for x in reference.array.shape[::-1]], img.GetPixelID())
    ref.SetSpacing((reference.spacing_m * 1000.0).tolist())
    ref.SetOrigin((reference.origin_m * 1000.0).tolist())
    ref.SetDirection(reference.direction.ravel().tolist())
    return sitk.Resample(img, ref, sitk.Transform(), sitk.sitkNearestNeighbor, 0, img.GetPixelID())


def _check_whole_numbers(img: sitk.Image, path: Path) -> None:
    """Refuse a label map stored as floats with values between the integers: the int cast would
    truncate them (0.6 -> background, 1.9999 -> 1, another label) without a word."""
    import SimpleITK as sitk

    a = sitk.GetArrayViewFromImage(img)
    if not np.issubdtype(a.dtype, np.floating):
        return
    bad = ~np.isfinite(a) | (a != np.round(a))
    if bad.any():
        example = float(a[bad].flat[0])
        raise FormatError(path, None, f"not a label map: {int(bad.sum())} voxels hold non-integer values (e.g. "
                                      f"{example:g}); label values are whole numbers (a probability map or a mask "
                                      "resampled with interpolation? threshold or resample it nearest-neighbour)")


def _in_segment(views: list[np.ndarray], layer: int, value: int | None) -> np.ndarray:
    return views[layer] != 0 if value is None else views[layer] == value


def _segment_layers(path: Path, segs: list[dict[str, str]], ncomp: int) -> dict[int, tuple[int, int | None]]:
    """Where each .seg.nrrd segment lies: segment number (from 1) -> (layer, label value); a value
    of None means every nonzero voxel of the layer.

    Slicer >= 4.11 writes SegmentN_Layer and SegmentN_LabelValue. Slicer <= 4.10 wrote neither: one
    segment per layer (component), its voxels nonzero.
    """
    if ncomp > 1 and not segs:
        raise FormatError(path, None, f"expected a scalar label map or a 3D Slicer .seg.nrrd, got {ncomp} components "
                                      "per voxel without Slicer's SegmentN_* keys")
    out: dict[int, tuple[int, int | None]] = {}
    for i, s in enumerate(segs):
        if "Layer" in s:
            layer = _header_int(path, f"Segment{i}_Layer", s["Layer"], 0, ncomp - 1,
                                f"a layer index 0..{ncomp - 1} (the file has {ncomp} layer(s))")
        elif ncomp == 1 or len(segs) == ncomp:
            layer = 0 if ncomp == 1 else i
        else:
            raise FormatError(path, f"Segment{i}_Layer", f"missing, and the {len(segs)} segments do not have one "
                                                         f"layer each ({ncomp} layer(s)): cannot tell where it lies")
        value = (_header_int(path, f"Segment{i}_LabelValue", s["LabelValue"], 1, None, "a positive integer label value")
                 if "LabelValue" in s else None)
        out[i + 1] = (layer, value)
    for n, (layer, value) in out.items():
        sharing = sum(la == layer for la, _ in out.values())
        if value is None and sharing > 1:
            raise FormatError(path, f"Segment{n - 1}_LabelValue", f"missing, and layer {layer} holds {sharing} "
                                                                  "segments: cannot tell them apart")
    return out


def _header_int(path: Path, key: str, text: str, lo: int, hi: int | None, expected: str) -> int:
    try:
        v = int(text.strip())
    except ValueError:
        raise FormatError(path, key, f"expected {expected}, got {text!r}") from None
    if v < lo or (hi is not None and v > hi):
        raise FormatError(path, key, f"expected {expected}, got {v}")
    return v


def tumour_voxels(labels: Volume) -> tuple[int | None, np.ndarray]:
    """The tumour's label value (by name) and its voxels' (k, j, i) indices (its own voxels, also
    where a layered .seg.nrrd's flattening gave them to an overlapping segment)."""
    val = find_label(labels.names, *TUMOUR_NAMES)
    if val is None:
        return None, np.zeros((0, 3), int)
    return val, np.argwhere(labels.tumour_mask if labels.tumour_mask is not None else labels.array == val)


def _cut_message(labels: Volume, val: int, detail: str) -> FormatError:
    where = labels.path if labels.path is not None else "label map"   # an in-memory volume has no file
    return FormatError(where, "labels", f"tumour label {val} ({labels.names[val]!r}) extends beyond the CT's "
                                        f"scan range: {detail}")


def cropped_to_labels(vol: Volume) -> bool:
    """Whether the grid is the labelled voxels' bounding box: each of its six faces holds a label."""
    inside = vol.array > 0
    for axis in range(3):
        first = np.take(inside, 0, axis=axis)
        last = np.take(inside, -1, axis=axis)
        if not (first.any() and last.any()):
            return False
    return True


def check_tumour_not_cut(labels: Volume) -> None:
    """Refuse a tumour label that touches the volume's boundary: the tumour goes on beyond it, so
    its centroid and extent would be wrong. The body (or an organ) cut by the scan range is normal
    and not checked."""
    val, kji = tumour_voxels(labels)
    if len(kji) == 0:
        return
    edge = np.count_nonzero(np.any((kji == 0) | (kji == np.array(labels.array.shape) - 1), axis=1))
    if edge:
        raise _cut_message(labels, val, f"{edge} of its {len(kji)} voxels lie on the edge of the volume, "
                                        "the rest of it is cut off")


def _check_tumour_inside(labels: Volume, reference: Volume) -> None:
    """Refuse a tumour label that reaches outside the CT's grid: resampling would drop those voxels
    and move the centroid."""
    val, kji = tumour_voxels(labels)
    if len(kji) == 0:
        return
    ijk = reference.ct_to_ijk(labels.ijk_to_ct(kji[:, ::-1].astype(float)))
    n = np.array(reference.array.shape[::-1], float)
    lost = int(np.count_nonzero(np.any((ijk < -0.5) | (ijk > n - 0.5), axis=1)))
    if lost:
        raise _cut_message(labels, val, f"{lost} of its {len(kji)} voxels lie outside the CT grid")


LABELS_OUTSIDE_MAX = 0.05   # share of labelled voxels that may fall outside the CT grid (a margin, rounding)


def _check_labels_cover(labels: Volume, reference: Volume, n_sample: int = 200_000) -> None:
    """Refuse a label map that lies largely outside the CT grid in the slice plane: resampling
    would clip the body (and shift whatever is computed from it) without a word. Beyond the CT's
    scan range (along the slice axis) the body goes on in every CT and is not counted; a tumour
    there is refused by _check_tumour_inside. A sample of the labelled voxels tells the share."""
    kji = np.argwhere(labels.array > 0)
    if len(kji) == 0:
        return
    if len(kji) > n_sample:
        kji = kji[np.linspace(0, len(kji) - 1, n_sample).astype(np.int64)]
    ijk = reference.ct_to_ijk(labels.ijk_to_ct(kji[:, ::-1].astype(float)))
    n = np.array(reference.array.shape[::-1], float)
    in_plane = np.arange(3) != int(np.argmax(np.abs(reference.direction[2, :])))   # index axes other than the slices'
    out = (ijk < -0.5) | (ijk > n - 0.5)
    share = float(np.mean(np.any(out[:, in_plane], axis=1)))
    if share > LABELS_OUTSIDE_MAX:
        where = reference.path if reference.path is not None else "the CT"
        raise FormatError(labels.path if labels.path is not None else "label map", None,
                          f"the label map does not cover the same region as the CT ({where}): {100 * share:.0f} % of "
                          f"its labelled voxels lie beside the CT grid (check the label map's origin, spacing and "
                          f"direction against the CT's)")


def write_volume(path: Path | str, vol: Volume) -> Path:
    """Write a Volume (any SimpleITK format, by suffix) atomically; used by tools and tests."""
    import SimpleITK as sitk

    from ..datasets.io import atomic_write_with

    img = sitk.GetImageFromArray(vol.array)
    img.SetSpacing((vol.spacing_m * 1000.0).tolist())
    img.SetOrigin((vol.origin_m * 1000.0).tolist())
    img.SetDirection(vol.direction.ravel().tolist())
    path = Path(path)
    if path.name.lower().endswith((".nhdr", ".mhd")):
        return _write_detached(path, lambda p: sitk.WriteImage(img, str(p), True))
    return atomic_write_with(path, lambda p: sitk.WriteImage(img, str(p), True))


def _write_detached(path: Path, writer) -> Path:
    """A header + voxel-file pair: the header names its data file, so both are written under their
    final names in a hidden sibling folder, then moved in, the header last (a reader finds either
    the old pair or the new one's data before its header, never a header naming a missing file)."""
    import shutil
    import tempfile

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.tmp."))
    try:
        writer(tmp / path.name)
        header = tmp / path.name
        for f in sorted(tmp.iterdir(), key=lambda f: f == header):   # data files first
            os.replace(f, path.parent / f.name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return path
