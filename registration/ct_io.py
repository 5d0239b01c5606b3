"""CT volumes and label maps through SimpleITK, in CT physical coordinates (LPS, metres).

ITK reads NIfTI (RAS on disk) into LPS itself, and NRRD / MHA / DICOM are LPS already, so one
index-to-physical map serves every format: p_lps_mm = origin + D @ (spacing * ijk).
3D Slicer `.seg.nrrd` files carry segment names and label values in `SegmentN_*` header keys and
may stack overlapping segments as layers (a vector image); both are flattened into one label map.
SimpleITK is imported by the readers and writers, not by this module: a localisation that the CT
cache serves reads no volume and need not load it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..datasets.io import FormatError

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
    return Volume(sitk.GetArrayFromImage(img), np.array(img.GetSpacing(), float) / 1000.0,
                  np.array(img.GetOrigin(), float) / 1000.0, D, path)


def read_volume(path: Path | str) -> Volume:
    """A CT in HU (NIfTI, NRRD, MHA/MHD, or a DICOM series folder) as a float32 Volume."""
    import SimpleITK as sitk

    path = Path(path)
    img = _read_image(path)
    if img.GetNumberOfComponentsPerPixel() != 1:
        raise FormatError(path, None, f"expected a scalar CT, got {img.GetNumberOfComponentsPerPixel()} components per voxel")
    vol = _to_volume(sitk.Cast(img, sitk.sitkFloat32), path)
    if not np.isfinite(vol.array).all():
        raise FormatError(path, None, "CT holds NaN or infinite values")
    return vol


def _segment_meta(img: sitk.Image) -> list[dict[str, str]]:
    keys = set(img.GetMetaDataKeys())
    segs = []
    i = 0
    while f"Segment{i}_ID" in keys or f"Segment{i}_Name" in keys:
        segs.append({k: img.GetMetaData(f"Segment{i}_{k}") for k in ("ID", "Name", "LabelValue", "Layer")
                     if f"Segment{i}_{k}" in keys})
        i += 1
    return segs


def read_labels(path: Path | str, names: dict[int, str] | None = None, reference: Volume | None = None) -> Volume:
    """A label map (NIfTI / NRRD / MHA / Slicer .seg.nrrd) as an int32 Volume with value -> name.

    With `reference`, a label map on another grid is resampled onto it (nearest neighbour).
    """
    import SimpleITK as sitk

    path = Path(path)
    img = _read_image(path)
    segs = _segment_meta(img)
    ncomp = img.GetNumberOfComponentsPerPixel()
    seg_names: dict[int, str] = {}
    if ncomp > 1:
        # Layered .seg.nrrd: each component is a layer; (layer, value) pairs map to segments.
        layers = [sitk.VectorIndexSelectionCast(img, c, sitk.sitkInt32) for c in range(ncomp)]
        out = sitk.Image(layers[0].GetSize(), sitk.sitkInt32)
        out.CopyInformation(layers[0])
        arr = np.zeros(sitk.GetArrayViewFromImage(layers[0]).shape, np.int32)
        for n, s in enumerate(segs, start=1):
            layer = int(s.get("Layer", 0))
            value = int(s.get("LabelValue", 1))
            arr[sitk.GetArrayViewFromImage(layers[layer]) == value] = n
            seg_names[n] = s.get("Name", s.get("ID", f"segment{n}"))
        img2 = sitk.GetImageFromArray(arr)
        img2.CopyInformation(layers[0])
        img = img2
    else:
        img = sitk.Cast(img, sitk.sitkInt32)
        for s in segs:
            seg_names[int(s.get("LabelValue", 1))] = s.get("Name", s.get("ID", ""))
    if reference is not None:
        ref = sitk.Image([int(x) for x in reference.array.shape[::-1]], sitk.sitkInt32)
        ref.SetSpacing((reference.spacing_m * 1000.0).tolist())
        ref.SetOrigin((reference.origin_m * 1000.0).tolist())
        ref.SetDirection(reference.direction.ravel().tolist())
        vol0 = _to_volume(img, path)
        if not vol0.same_grid(reference):
            img = sitk.Resample(img, ref, sitk.Transform(), sitk.sitkNearestNeighbor, 0, sitk.sitkInt32)
    vol = _to_volume(img, path)
    vol.array = vol.array.astype(np.int32)
    vol.names = {**seg_names, **(names or {})}
    if not (vol.array > 0).any():
        raise FormatError(path, None, "label map is empty (no voxel > 0)")
    return vol


def write_volume(path: Path | str, vol: Volume) -> Path:
    """Write a Volume (any SimpleITK format, by suffix) atomically; used by tools and tests."""
    import SimpleITK as sitk

    from ..datasets.io import atomic_write_with

    img = sitk.GetImageFromArray(vol.array)
    img.SetSpacing((vol.spacing_m * 1000.0).tolist())
    img.SetOrigin((vol.origin_m * 1000.0).tolist())
    img.SetDirection(vol.direction.ravel().tolist())
    return atomic_write_with(path, lambda p: sitk.WriteImage(img, str(p), True))


def find_label(names: dict[int, str], *candidates: str) -> int | None:
    """The label value whose name matches one of `candidates` (case-insensitive, prefix ok)."""
    low = {v: n.lower() for v, n in names.items()}
    for c in candidates:
        for v, n in low.items():
            if n == c:
                return v
    for c in candidates:
        for v, n in low.items():
            if n.startswith(c):
                return v
    return None
