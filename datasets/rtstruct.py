"""DICOM RT Structure Sets (RTSTRUCT): the contours a treatment planning system exports with the CT.

A structure set lists regions of interest (StructureSetROISequence: number, name), their contours
(ROIContourSequence: per ROI a list of contours, each CLOSED_PLANAR, OPEN_PLANAR, OPEN_NONPLANAR
or POINT, its points in the patient coordinate system in mm: DICOM's LPS) and what each ROI is
(RTROIObservationsSequence: RTROIInterpretedType EXTERNAL, GTV, CTV, PTV, MARKER, ISOCENTER,
ORGAN, ...). ugrt takes the body from the EXTERNAL ROI, the tumour from a GTV (else CTV, else PTV),
and skin targets from POINT ROIs; closed planar contours are filled onto the CT's voxel grid.

Filling: a voxel is inside an ROI when its centre is inside an odd number of the ROI's contours on
its slice (so an inner contour is a hole, as planning systems write them). Each contour must lie
in one of the CT's slice planes; a contour between slices or tilted against them is refused.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .io import FormatError

TUMOUR_TYPES = ("GTV", "CTV", "PTV")      # most specific first: the visible tumour before its margins
TARGET_TYPE = "MARKER"    # POINT ROIs of this type are skin targets (untyped ones when none is; an isocentre never)
SLICE_TOLERANCE = 0.05                    # of a slice spacing: contour points off their slice plane


@dataclass
class RTContour:
    geometry: str              # ContourGeometricType
    points_lps_m: np.ndarray   # N x 3, patient coordinates (LPS), metres


@dataclass
class RTROI:
    number: int
    name: str
    interpreted_type: str      # "" when the file does not say
    contours: list[RTContour] = field(default_factory=list)

    @property
    def closed(self) -> list[RTContour]:
        return [c for c in self.contours if c.geometry == "CLOSED_PLANAR"]

    @property
    def points(self) -> list[RTContour]:
        return [c for c in self.contours if c.geometry == "POINT"]


@dataclass
class RTStruct:
    path: Path
    rois: list[RTROI]
    frame_of_reference_uid: str | None

    def body(self) -> RTROI | None:
        external = [r for r in self.rois if r.interpreted_type == "EXTERNAL" and r.closed]
        return external[0] if external else None

    def tumour(self) -> RTROI | None:
        for kind in TUMOUR_TYPES:
            found = [r for r in self.rois if r.interpreted_type == kind and r.closed]
            if found:
                return found[0]
        return None

    def targets(self) -> list[RTROI]:
        """The POINT ROIs to take as skin targets: markers, else the untyped ones (an isocentre lies
        inside the body: it is no skin target)."""
        pts = [r for r in self.rois if r.points]
        return [r for r in pts if r.interpreted_type == TARGET_TYPE] or [r for r in pts if not r.interpreted_type]


def is_rtstruct(path: Path | str) -> bool:
    """A DICOM file whose Modality is RTSTRUCT (files without the DICM preamble, as some planning
    systems write, included)."""
    path = Path(path)
    if not path.is_file() or path.suffix.lower() not in (".dcm", ""):   # a NIfTI or NRRD is not parsed as DICOM
        return False
    import pydicom

    try:
        ds = pydicom.dcmread(path, stop_before_pixels=True, force=True, specific_tags=["Modality"])
    except Exception:   # not DICOM at all: another reader's business
        return False
    return str(ds.get("Modality", "")) == "RTSTRUCT"


def find_rtstruct(folder: Path) -> tuple[Path | None, bool]:
    """The structure set among a CT folder's files, as planning systems name it (`rtstruct.dcm`,
    `RS*.dcm`, `*rtstruct*.dcm`), and whether it marks skin targets (ROIs of type MARKER). Only
    the headers are read: the contours can be megabytes."""
    import pydicom

    names = [folder / "rtstruct.dcm"] + sorted(p for p in folder.glob("*.dcm")
                                             if p.name.lower().startswith("rs") or "rtstruct" in p.name.lower())
    for p in dict.fromkeys(names):
        if not p.is_file():
            continue
        try:
            ds = pydicom.dcmread(p, force=True, specific_tags=["Modality", "RTROIObservationsSequence"])
        except Exception:
            continue
        if str(ds.get("Modality", "")) == "RTSTRUCT":
            types = {str(o.get("RTROIInterpretedType", "") or "").strip().upper()
                     for o in ds.get("RTROIObservationsSequence", [])}
            return p, TARGET_TYPE in types
    return None, False


def series_frame_of_reference(folder: Path) -> str | None:
    """The FrameOfReferenceUID of a DICOM CT series folder's slices (None when they give none)."""
    import pydicom

    for p in sorted(folder.iterdir()):
        if not p.is_file() or p.suffix.lower() not in (".dcm", ""):
            continue
        try:
            ds = pydicom.dcmread(p, force=True, specific_tags=["Modality", "FrameOfReferenceUID"])
        except Exception:
            continue
        if str(ds.get("Modality", "")) not in ("", "RTSTRUCT") and ds.get("FrameOfReferenceUID"):
            return str(ds.FrameOfReferenceUID)
    return None


def read_rtstruct(path: Path | str) -> RTStruct:
    import pydicom

    path = Path(path)
    if not path.is_file():
        raise FormatError(path, None, "file not found")
    try:
        ds = pydicom.dcmread(path, force=True)
    except Exception as e:
        raise FormatError(path, None, f"not a readable DICOM file ({type(e).__name__}: {e})") from None
    if str(ds.get("Modality", "")) != "RTSTRUCT":
        raise FormatError(path, "Modality", f"expected RTSTRUCT, got {ds.get('Modality')!r}")
    names: dict[int, str] = {}
    for i, r in enumerate(ds.get("StructureSetROISequence", [])):
        names[_int(r, "ROINumber", path, f"StructureSetROISequence[{i}]")] = str(r.get("ROIName", "")).strip()
    if not names:
        raise FormatError(path, "StructureSetROISequence", "holds no ROI")
    types = {}
    for i, o in enumerate(ds.get("RTROIObservationsSequence", [])):
        n = _int(o, "ReferencedROINumber", path, f"RTROIObservationsSequence[{i}]")
        types[n] = str(o.get("RTROIInterpretedType", "") or "").strip().upper()
    rois = {n: RTROI(n, name or f"ROI {n}", types.get(n, "")) for n, name in names.items()}
    for i, rc in enumerate(ds.get("ROIContourSequence", [])):
        where = f"ROIContourSequence[{i}]"
        n = _int(rc, "ReferencedROINumber", path, where)
        if n not in rois:
            raise FormatError(path, f"{where}.ReferencedROINumber", f"ROI {n} is not in StructureSetROISequence")
        for j, c in enumerate(rc.get("ContourSequence", [])):
            rois[n].contours.append(_contour(c, path, f"{where}.ContourSequence[{j}]"))
    frame = ds.get("ReferencedFrameOfReferenceSequence")
    uid = str(frame[0].FrameOfReferenceUID) if frame and "FrameOfReferenceUID" in frame[0] else None
    return RTStruct(path, list(rois.values()), uid)


CONTOUR_DATA = 0x30060050


def _decimals(elem) -> np.ndarray:
    """A DS element's numbers. Parsed from the file's bytes in one go: a body outlined on every
    slice is 10^5 values, and pydicom's per-value conversion takes seconds."""
    if elem is None:
        return np.zeros(0)
    raw = elem.value
    if isinstance(raw, (bytes, bytearray)):
        text = bytes(raw).strip(b" \x00")
        return np.array(text.split(b"\\"), dtype=np.bytes_).astype(float) if text else np.zeros(0)
    if isinstance(raw, str):
        raw = raw.split("\\")
    return np.asarray([float(v) for v in (raw if isinstance(raw, Iterable) else [raw])], float)


def _int(item, key: str, path: Path, where: str) -> int:
    try:
        return int(item[key].value)
    except (KeyError, TypeError, ValueError):
        raise FormatError(path, f"{where}.{key}", "missing or not a whole number") from None


def _contour(c, path: Path, where: str) -> RTContour:
    geometry = str(c.get("ContourGeometricType", "")).strip().upper()
    try:
        p = _decimals(c.get_item(CONTOUR_DATA))
    except (TypeError, ValueError):
        raise FormatError(path, f"{where}.ContourData", "expected numbers (x, y, z triplets in mm)") from None
    if p.size == 0 or p.size % 3:
        raise FormatError(path, f"{where}.ContourData", f"expected x, y, z triplets in mm, got {p.size} values")
    if not np.all(np.isfinite(p)):
        raise FormatError(path, f"{where}.ContourData", "holds NaN or infinite coordinates")
    p = p.reshape(-1, 3) / 1000.0
    if geometry == "CLOSED_PLANAR" and len(p) < 3:
        raise FormatError(path, f"{where}.ContourData", f"a closed contour needs 3 points or more, got {len(p)}")
    return RTContour(geometry, p)


def contour_slices(roi: RTROI, index_to_ct: np.ndarray, path: Path) -> list[tuple[int, np.ndarray]]:
    """Each closed contour as (slice index k, its points' continuous (i, j) indices); `index_to_ct`
    maps continuous (i, j, k) to LPS metres (ct_io.Volume.index_to_ct)."""
    ct_to_index = np.linalg.inv(index_to_ct)
    out = []
    for c in roi.closed:
        ijk = c.points_lps_m @ ct_to_index[:3, :3].T + ct_to_index[:3, 3]
        k = float(np.median(ijk[:, 2]))
        if np.ptp(ijk[:, 2]) > 2 * SLICE_TOLERANCE or abs(k - round(k)) > SLICE_TOLERANCE:
            raise FormatError(path, f"ROI {roi.number} ({roi.name})",
                              f"a contour lies between or across the CT's slices (slice index {ijk[:, 2].min():.2f} to "
                              f"{ijk[:, 2].max():.2f}): is this structure set drawn on another CT?")
        out.append((int(round(k)), ijk[:, :2]))
    return out


def fill_roi(roi: RTROI, shape_kji: tuple[int, int, int], index_to_ct: np.ndarray, path: Path) -> np.ndarray:
    """The ROI's closed contours filled onto a voxel grid ([k, j, i] booleans). Contours beyond the
    grid's slices are left out: the CT's scan range cuts the ROI there."""
    mask = np.zeros(shape_kji, bool)
    for k, ij in contour_slices(roi, index_to_ct, path):
        if 0 <= k < shape_kji[0]:
            mask[k] ^= polygon_mask(ij, shape_kji[1:])   # odd-even: an inner contour is a hole
    return mask


def polygon_mask(ij: np.ndarray, shape_ji: tuple[int, int]) -> np.ndarray:
    """The pixels whose centres lie inside the polygon (continuous (i, j) vertices), by scanlines:
    on each pixel row, the edges' crossings sorted, pixels between the 1st and 2nd, 3rd and 4th, ...
    (each edge counted on [y0, y1), so a vertex on a row is crossed once). All rows at once: a
    body outline has hundreds of vertices, which per-pixel tests make seconds a slice."""
    h, w = shape_ji
    x0, y0 = ij[:, 0], ij[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    rows = np.arange(max(0, int(np.ceil(y0.min()))), min(h - 1, int(np.floor(y0.max()))) + 1)
    out = np.zeros((h, w), bool)
    if len(rows) == 0:
        return out
    r = rows[:, None].astype(float)
    lo, hi = np.minimum(y0, y1), np.maximum(y0, y1)
    crosses = (lo <= r) & (r < hi)
    with np.errstate(divide="ignore", invalid="ignore"):
        xs = np.where(crosses, x0 + (r - y0) * (x1 - x0) / (y1 - y0), np.inf)
    xs.sort(axis=1)
    n = crosses.sum(axis=1)
    steps = np.zeros((len(rows), w + 1), np.int32)
    for p in range(0, int(n.max()) - 1, 2):
        ok = p + 1 < n
        a = np.clip(np.ceil(xs[ok, p]), 0, w).astype(int)     # first pixel centre right of the entry
        b = np.clip(np.ceil(xs[ok, p + 1]), 0, w).astype(int)  # first one right of the exit
        np.add.at(steps, (np.nonzero(ok)[0], a), 1)
        np.add.at(steps, (np.nonzero(ok)[0], b), -1)
    out[rows] = np.cumsum(steps, axis=1)[:, :w] > 0
    return out


def point_targets(rt: RTStruct) -> list[tuple[str, np.ndarray]]:
    """(name, LPS metres) of each point taken as a skin target: the ROI's name (with -1, -2, ... when
    one ROI holds several points)."""
    out = []
    for r in rt.targets():
        pts = [p for c in r.points for p in c.points_lps_m]
        out += [(r.name if len(pts) == 1 else f"{r.name}-{n}", p.copy()) for n, p in enumerate(pts, start=1)]
    return out
