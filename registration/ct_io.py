"""CT volumes and label maps through SimpleITK, in CT physical coordinates (LPS, metres).

ITK reads NIfTI (RAS on disk) into LPS itself, and NRRD / MHA / DICOM are LPS already, so one
index-to-physical map serves every format: p_lps_mm = origin + D @ (spacing * ijk).
3D Slicer `.seg.nrrd` files carry segment names and label values in `SegmentN_*` header keys and
may stack overlapping segments as layers (a vector image); both are flattened into one label map,
the smaller segment winning where two overlap.
SimpleITK is imported by the readers and writers, not by this module: a localisation that the CT
cache serves reads no volume and need not load it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..datasets.io import FormatError
from ..datasets.labels import TUMOUR_NAMES, find_label, slicer_segments  # noqa: F401  (find_label: re-exported)

VOLUME_SUFFIXES = (".nii", ".nii.gz", ".nrrd", ".mha", ".mhd", ".seg.nrrd")


@dataclass
class Volume:
    """A scalar volume: `array` indexed [k, j, i] (SimpleITK's numpy order), geometry in metres."""

    array: np.ndarray
    spacing_m: np.ndarray     # (3,) along i, j, k
    origin_m: np.ndarray      # (3,) LPS
    direction: np.ndarray     # 3x3, columns are the i, j, k axes in LPS
    path: Path | None = None
    names: dict[int, str] = field(default_factory=dict)  # label value -> name (label maps)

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
            reader.SetFileNames(files)
            return reader.Execute()
        return sitk.ReadImage(str(path))
    except RuntimeError as e:
        msg = str(e).strip().splitlines()
        raise FormatError(path, None, f"SimpleITK cannot read it ({msg[-1] if msg else 'unknown error'})") from None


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

    With `reference`, a label map on another grid is resampled onto it (nearest neighbour).
    """
    import SimpleITK as sitk

    path = Path(path)
    img = _read_image(path)
    segs = slicer_segments(img)
    ncomp = img.GetNumberOfComponentsPerPixel()
    seg_names: dict[int, str] = {}
    if ncomp > 1:
        # Layered .seg.nrrd: each component is a layer; (layer, value) pairs map to segments.
        layers = [sitk.VectorIndexSelectionCast(img, c, sitk.sitkInt32) for c in range(ncomp)]
        out = sitk.Image(layers[0].GetSize(), sitk.sitkInt32)
        out.CopyInformation(layers[0])
        arr = np.zeros(sitk.GetArrayViewFromImage(layers[0]).shape, np.int32)
        views = [sitk.GetArrayViewFromImage(la) for la in layers]
        where = {}
        for n, s in enumerate(segs, start=1):
            where[n] = (int(s.get("Layer", 0)), int(s.get("LabelValue", 1)))
            seg_names[n] = s.get("Name", s.get("ID", f"segment{n}"))
        # Layers exist because segments overlap (a tumour inside the body): where they do, the
        # smaller, more specific segment wins, so paint the largest first. (Masks are recomputed
        # rather than kept: a few dozen organs at full CT size would not fit in memory.)
        size = {n: int(np.count_nonzero(views[la] == v)) for n, (la, v) in where.items()}
        for n in sorted(where, key=lambda n: -size[n]):
            la, v = where[n]
            arr[views[la] == v] = n
        img2 = sitk.GetImageFromArray(arr)
        img2.CopyInformation(layers[0])
        img = img2
    else:
        img = sitk.Cast(img, sitk.sitkInt32)
        for s in segs:
            seg_names[int(s.get("LabelValue", 1))] = s.get("Name", s.get("ID", ""))
    all_names = {**seg_names, **(names or {})}
    vol = _to_volume(img, path)
    vol.names = all_names
    check_tumour_not_cut(vol)   # on its own grid: a label map cropped through the tumour
    if reference is not None and not vol.same_grid(reference):
        _check_tumour_inside(vol, reference)
        _check_labels_cover(vol, reference)
        ref = sitk.Image([int(x) for x in reference.array.shape[::-1]], sitk.sitkInt32)
        ref.SetSpacing((reference.spacing_m * 1000.0).tolist())
        ref.SetOrigin((reference.origin_m * 1000.0).tolist())
        ref.SetDirection(reference.direction.ravel().tolist())
        img = sitk.Resample(img, ref, sitk.Transform(), sitk.sitkNearestNeighbor, 0, sitk.sitkInt32)
        vol = _to_volume(img, path)
        vol.names = all_names
    vol.array = vol.array.astype(np.int32)
    lo = int(vol.array.min())
    if lo < 0:   # a label map holds 0 and label values; HU go down to -1000
        raise FormatError(path, None, f"not a label map: it holds negative values (down to {lo}); label maps hold "
                                      "0 for background and positive label values (is this the CT itself?)")
    if not (vol.array > 0).any():
        raise FormatError(path, None, "label map is empty (no voxel > 0)")
    return vol


def _tumour_voxels(labels: Volume) -> tuple[int | None, np.ndarray]:
    """The tumour's label value (by name) and its voxels' (k, j, i) indices."""
    val = find_label(labels.names, *TUMOUR_NAMES)
    if val is None:
        return None, np.zeros((0, 3), int)
    return val, np.argwhere(labels.array == val)


def _cut_message(labels: Volume, val: int, detail: str) -> FormatError:
    where = labels.path if labels.path is not None else "label map"   # an in-memory volume has no file
    return FormatError(where, "labels", f"tumour label {val} ({labels.names[val]!r}) extends beyond the CT's "
                                        f"scan range: {detail}")


def check_tumour_not_cut(labels: Volume) -> None:
    """Refuse a tumour label that touches the volume's boundary: the tumour goes on beyond it, so
    its centroid and extent would be wrong. The body (or an organ) cut by the scan range is normal
    and not checked."""
    val, kji = _tumour_voxels(labels)
    if len(kji) == 0:
        return
    edge = np.count_nonzero(np.any((kji == 0) | (kji == np.array(labels.array.shape) - 1), axis=1))
    if edge:
        raise _cut_message(labels, val, f"{edge} of its {len(kji)} voxels lie on the edge of the volume, "
                                        "the rest of it is cut off")


def _check_tumour_inside(labels: Volume, reference: Volume) -> None:
    """Refuse a tumour label that reaches outside the CT's grid: resampling would drop those voxels
    and move the centroid."""
    val, kji = _tumour_voxels(labels)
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
