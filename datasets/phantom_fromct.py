"""`--from-ct`: the phantom world built around a given CT volume (or a body label map).

The CT is assumed axial, patient supine head first (LPS: x left, y posterior, z superior), as
planning CTs are. The body is the largest connected component of `labels > 0` (with --labels)
or of `HU > -400` with the couch cut away (rows posterior of the body's flat back are dropped
by a morphological opening that removes the thin couch shell); the camera's surface is the
marching-cubes mesh of that body at the CT's full resolution (sub-voxel, from the HU values when
there are no labels), so the rendered skin is as fine as the data allows.

Regions are found on that mesh the way the analytic body defines them: the skin point whose
outward normal is nearest to the region directions of `phantom_body.REGION_PLACEMENT` (phi = 0
for 1, anterior, upper half; 2 anterior left; 3 anterior; 4 antero-lateral left), each in its own
band of z and near the band's middle; markers ring each centre at
18 mm. With labels, the tumour is the centroid of the label named as one (label_names: the
file's segment names, a labels.json beside it), else of the smallest label but the body (value 1);
without, a point 6 cm under the region-1 centre. The couch of the room is a box under the body's back.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .io import FormatError, atomic_write_json
from .labels import BODY_NAMES, TUMOUR_NAMES, find_label, read_label_names, slicer_segments
from .phantom_body import REGION_PLACEMENT, Ellipsoid, Marker, Region, box_mesh
from .phantom_ct import CTGrid, read_volume, write_nifti


@dataclass
class MeshBody:
    """A measured body with the interface of `BodyModel` that the phantom world uses."""

    V_body: np.ndarray
    F: np.ndarray
    c_ct: np.ndarray
    regions: tuple[Region, ...]
    region_points: dict[int, tuple[np.ndarray, np.ndarray]]
    tumour: Ellipsoid
    markers: list[Marker] = field(default_factory=list)
    back_y_m: float = 0.1
    half_length_m: float = 0.15
    couch_top_thickness_m: float = 0.05
    couch_half_width_m: float = 0.26
    couch_half_length_m: float = 0.60

    def skin_mesh(self, **_) -> tuple[np.ndarray, np.ndarray]:
        return self.V_body, self.F

    def couch_box(self) -> tuple[np.ndarray, np.ndarray]:
        return box_mesh([-self.couch_half_width_m, self.back_y_m, -self.couch_half_length_m],
                        [self.couch_half_width_m, self.back_y_m + self.couch_top_thickness_m, self.couch_half_length_m])

    def region_point(self, region: Region) -> tuple[np.ndarray, np.ndarray]:
        return self.region_points[region.id]

    def inside(self, p: np.ndarray, margin_m: float = 0.0) -> np.ndarray:
        """Conservative clearance test: the body's bounding box (grown by the margin) or the couch."""
        lo, hi = self.V_body.min(0) - margin_m, self.V_body.max(0) + margin_m
        in_box = np.all((p >= lo) & (p <= hi), axis=1)
        couch = (p[:, 1] > self.back_y_m - margin_m) & (np.abs(p[:, 0]) < self.couch_half_width_m + margin_m) & \
            (np.abs(p[:, 2]) < self.couch_half_length_m + margin_m)
        return in_box | couch


def _largest_component(mask: np.ndarray) -> np.ndarray:
    from scipy import ndimage

    lab, n = ndimage.label(mask)
    if n == 0:
        return mask
    sizes = np.bincount(lab.ravel())
    sizes[0] = 0
    return lab == int(np.argmax(sizes))


def _vertex_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    tri = V[F]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    N = np.zeros_like(V)
    for k in range(3):
        np.add.at(N, F[:, k], fn)
    return N / np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-12)


def body_from_ct(ct_path: Path, labels_path: Path | None, rng: np.random.Generator, markers_per_region: int = 3) -> MeshBody:
    from scipy import ndimage
    from skimage.measure import marching_cubes

    ct_path = Path(ct_path)
    if labels_path is not None:
        from .rtstruct import is_rtstruct
        if is_rtstruct(labels_path):   # no grid of its own: the phantom builds its body from a voxel label map
            raise FormatError(labels_path, None, "an RT structure set: `--from-ct` takes a label map (NIfTI, NRRD, "
                                                 ".seg.nrrd); localisation reads the structure set itself")
        lab, grid = read_volume(labels_path)
        mask = _largest_component(lab > 0)
        field_zyx, level = ndimage.gaussian_filter(mask.astype(np.float32), 0.5), 0.5
        _, t_val = label_roles(lab, label_names(Path(labels_path)))
    else:
        hu, grid = read_volume(ct_path)
        lab = None
        raw = hu > -400
        # the couch shell is a few voxels thin: an opening removes it before picking the body
        mask = _largest_component(ndimage.binary_opening(raw, np.ones((1, 5, 5), bool)))
        mask = ndimage.binary_dilation(mask, np.ones((3, 3, 3), bool)) & raw
        field_zyx = np.where(ndimage.binary_dilation(mask, iterations=2), hu.astype(np.float32), -1000.0)
        level, t_val = -400.0, None
    if mask.sum() < 1000:
        raise FormatError(labels_path or ct_path, None, "no body found (expected labels > 0 or HU > -400)")
    if not field_zyx.min() < level < field_zyx.max():
        # marching cubes needs both sides of the level: a uniform volume (all water, say) has no surface
        raise FormatError(labels_path or ct_path, None, f"no body surface: every voxel is on one side of "
                          f"{'label 0.5' if labels_path else f'{level:.0f} HU'} (expected a body with air around it)")
    verts, faces, _, _ = marching_cubes(field_zyx, level, spacing=tuple(grid.spacing_m[::-1]))
    p_ct = verts[:, ::-1] + grid.origin_ct_m
    # body frame: CT axes, origin at the body's centre (bounding box middle in x, z; centroid in y)
    c_ct = np.array([(p_ct[:, 0].min() + p_ct[:, 0].max()) / 2, p_ct[:, 1].mean(), (p_ct[:, 2].min() + p_ct[:, 2].max()) / 2])
    V = p_ct - c_ct
    F = faces[:, ::-1].astype(np.int64)  # (z,y,x) -> (x,y,z) swaps handedness: keep normals outward
    N = _vertex_normals(V, F)
    if np.mean(np.einsum("ij,ij->i", N, V - V.mean(0))) < 0:
        F, N = F[:, ::-1], -N
    half_len = float((V[:, 2].max() - V[:, 2].min()) / 2)
    deg = np.pi / 180
    # the analytic phantom's region directions (phantom_body.REGION_PLACEMENT: within the arm's reach)
    specs = [(1, "flat", REGION_PLACEMENT[1][0] * deg, (0.1, 0.5)), (2, "concave", REGION_PLACEMENT[2][0] * deg, (-0.5, -0.1)),
             (3, "convex", REGION_PLACEMENT[3][0] * deg, (-0.5, -0.1)),
             (4, "strongly curved", REGION_PLACEMENT[4][0] * deg, (0.1, 0.5))]
    regions, points, markers = [], {}, []
    for rid, kind, phi, (z0, z1) in specs:
        band = (V[:, 2] > z0 * half_len * 2 - 1e-9) & (V[:, 2] < z1 * half_len * 2 + 1e-9)
        u = np.array([np.sin(phi), -np.cos(phi), 0.0])
        z_mid = (z0 + z1) * half_len  # band centre (the band is given in fractions of the length)
        score = np.where(band, N @ u + 0.2 * (V @ u) / max(np.abs(V @ u).max(), 1e-9)
                         - 0.5 * np.abs(V[:, 2] - z_mid) / half_len, -np.inf)
        i = int(np.argmax(score))
        regions.append(Region(rid, kind, phi, float(V[i, 2])))
        points[rid] = (V[i].copy(), N[i].copy())
        for k in range(markers_per_region):
            if k == 0:
                j = i
            else:
                ang = 2 * np.pi * (k - 1) / max(markers_per_region, 3) + 0.4
                t1 = np.cross(N[i], [0, 0, 1.0])
                t1 /= max(np.linalg.norm(t1), 1e-9)
                t2 = np.cross(N[i], t1)
                want = V[i] + 0.018 * (np.cos(ang) * t1 + np.sin(ang) * t2)
                j = int(np.argmin(np.linalg.norm(V - want, axis=1)))
            markers.append(Marker(f"R{rid}-{k + 1}", rid, V[j].copy(), N[j].copy()))
    if t_val is not None:
        idx = np.argwhere(lab == t_val)[:, ::-1].mean(0)
        t_c = grid.origin_ct_m + idx * grid.spacing_m - c_ct
    else:
        t_c = points[1][0] - 0.06 * points[1][1]
    tumour = Ellipsoid("tumour", 6, tuple(t_c), (0.01, 0.01, 0.01), 0.0)
    return MeshBody(V, F, c_ct, tuple(regions), points, tumour, markers,
                    back_y_m=float(V[:, 1].max()) + 0.001, half_length_m=half_len)


def label_names(labels_path: Path) -> dict[int, str]:
    """The names the input gives its label values: a Slicer .seg.nrrd's segment names, overridden
    by a `labels.json` beside the label map (the session's own format)."""
    import SimpleITK as sitk

    names: dict[int, str] = {}
    if labels_path.is_file():
        reader = sitk.ImageFileReader()
        reader.SetFileName(str(labels_path))
        try:
            reader.ReadImageInformation()
        except RuntimeError:
            reader = None   # read_volume reports the unreadable file
        # a layered (multi-component) file has no one value per segment
        if reader is not None and reader.GetNumberOfComponents() == 1:
            for seg in slicer_segments(reader):
                if "Name" in seg:
                    names[int(seg.get("LabelValue", 1))] = seg["Name"]
    lj = labels_path.parent / "labels.json"
    if lj.is_file():
        names.update(read_label_names(lj))
    return names


def label_roles(lab: np.ndarray, names: dict[int, str]) -> tuple[int | None, int | None]:
    """(body, tumour) label values: by name when the input names them (as the CT extraction finds
    them), else body = 1 and tumour = the smallest other label (by voxel count), None if none."""
    present = {int(v) for v in np.unique(lab)} - {0}
    named = {v: n for v, n in names.items() if v in present}
    body = find_label(named, *BODY_NAMES)
    if body is None and 1 in present and 1 not in named:
        body = 1
    tumour = find_label(named, *TUMOUR_NAMES)
    if tumour is None:
        others = [v for v in present if v != body and v not in named]
        tumour = min(others, key=lambda v: int(np.count_nonzero(lab == v))) if others else None
    return body, tumour


def copy_ct(ct_path: Path, labels_path: Path | None, ct_dir: Path) -> None:
    """The given CT (and labels) into the session as NIfTI, whatever format they came in.

    labels.json keeps the input's names; a value nothing names is called by the role body_from_ct
    gave it (body, tumour), so the session's tumour is the truth's, else label_N.
    """
    hu, grid = read_volume(ct_path)
    write_nifti(ct_dir / "ct.nii.gz", hu, grid)
    if labels_path is not None:
        lab, lgrid = read_volume(labels_path)
        write_nifti(ct_dir / "labels.nii.gz", lab, lgrid)
        names = label_names(Path(labels_path))
        body, tumour = label_roles(lab, names)
        role = {0: "background", body: "body", tumour: "tumour"}
        atomic_write_json(ct_dir / "labels.json", {str(int(v)): names.get(int(v)) or role.get(int(v), f"label_{int(v)}")
                                                   for v in np.unique(lab)})


__all__ = ["MeshBody", "body_from_ct", "copy_ct", "CTGrid"]
