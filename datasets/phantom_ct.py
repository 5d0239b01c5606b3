"""The planning CT of the phantom: HU volume and label map at clinical spacing, written as NIfTI.

Voxels are 0.977 x 0.977 x 2.5 mm (a 500 mm field of view on 512 columns, 2.5 mm slices), axial,
identity direction, LPS. Each tissue's fraction in a voxel is a linear ramp of its signed
distance over the voxel's extent along the surface normal, which is the box-filter partial
volume of a locally planar surface. The couch top (carbon shell, foam core) is in the HU volume
like on a real planning CT, but no label covers it. Labels: 1 body (soft tissue and fat),
2 bladder, 3 uterus, 4 rectum, 5 bone, 6 tumour; a label is the tissue filling > 50 % of the voxel.
The volume is built slice by slice (memory stays at a few slices) from 1-D tables of the skin
radius r(phi) per slice, interpolated, so no 3-D grid of trigonometry is ever formed.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .io import atomic_write_with
from .phantom_body import BodyModel, Ellipsoid

LABEL_NAMES = {0: "background", 1: "body", 2: "bladder", 3: "uterus", 4: "rectum", 5: "bone", 6: "tumour"}
HU_AIR, HU_FAT, HU_MUSCLE = -1000.0, -90.0, 40.0
HU_COUCH_SHELL, HU_COUCH_CORE = 250.0, -950.0
FAT_LAYER_M = 0.012
COUCH_SHELL_M = 0.003


@dataclass
class CTGrid:
    """Voxel grid: `origin_ct_m` is the centre of voxel (0,0,0) in CT (LPS) metres; arrays are [z, y, x]."""

    origin_ct_m: np.ndarray
    spacing_m: np.ndarray  # (dx, dy, dz)
    shape_zyx: tuple[int, int, int]

    def axis(self, i: int) -> np.ndarray:
        n = self.shape_zyx[2 - i]
        return self.origin_ct_m[i] + self.spacing_m[i] * np.arange(n)


@dataclass
class CTVolume:
    grid: CTGrid
    hu: np.ndarray      # int16 [z, y, x]
    labels: np.ndarray  # uint8 [z, y, x]


def default_grid(body: BodyModel, spacing_m=(0.5 / 512, 0.5 / 512, 0.0025)) -> CTGrid:
    sp = np.asarray(spacing_m, float)
    lo_body = np.array([-0.22, -body.half_depth_m - 0.03, -body.half_length_m - 0.02])
    hi_body = np.array([0.22, body.back_y_m + body.couch_top_thickness_m + 0.01, body.half_length_m + 0.02])
    n = np.floor((hi_body - lo_body) / sp).astype(int) + 1
    return CTGrid(lo_body + body.c_ct, sp, (int(n[2]), int(n[1]), int(n[0])))


def _ramp(d: np.ndarray, w: np.ndarray | float) -> np.ndarray:
    """Fraction of a voxel of extent w (along the normal) inside a surface at signed distance d."""
    return np.clip(0.5 - d / w, 0.0, 1.0)


def _ellipsoid_fraction(e: Ellipsoid, xs, ys, z, sp) -> tuple[slice, slice, np.ndarray]:
    """Fraction of each voxel inside `e` on one slice, over the ellipsoid's bounding window only."""
    c, r = np.asarray(e.centre_m), np.asarray(e.radii_m)
    ix = slice(*np.searchsorted(xs, [c[0] - r[0] - 2 * sp[0], c[0] + r[0] + 2 * sp[0]]))
    iy = slice(*np.searchsorted(ys, [c[1] - r[1] - 2 * sp[1], c[1] + r[1] + 2 * sp[1]]))
    X, Y = np.meshgrid(xs[ix], ys[iy])
    qx, qy, qz = (X - c[0]) / r[0], (Y - c[1]) / r[1], (z - c[2]) / r[2]
    k0 = np.sqrt(qx * qx + qy * qy + qz * qz)
    gx, gy, gz = qx / r[0], qy / r[1], np.full_like(qx, qz / r[2])
    k1 = np.maximum(np.sqrt(gx * gx + gy * gy + gz * gz), 1e-12)
    d = k0 * (k0 - 1.0) / k1  # the approximate distance of Ellipsoid.sdf
    w = (np.abs(gx) * sp[0] + np.abs(gy) * sp[1] + np.abs(gz) * sp[2]) / k1
    return iy, ix, _ramp(d, w)


def build_ct(body: BodyModel, rng: np.random.Generator, noise_hu: float = 10.0,
             grid: CTGrid | None = None, n_table: int = 4096) -> CTVolume:
    grid = grid or default_grid(body)
    sp = grid.spacing_m
    xs, ys, zs = (grid.axis(i) - body.c_ct[i] for i in range(3))  # body-frame axes
    X, Y = np.meshgrid(xs, ys)  # (ny, nx)
    rho = np.maximum(np.hypot(X, Y), 1e-9)
    phi = np.arctan2(X, -Y)
    ux, uy = X / rho, Y / rho  # radial unit vector; d/dphi of it is (-uy, ux)
    phi_t = np.linspace(-np.pi, np.pi, n_table + 1)
    # phi is the same on every slice: precompute the table cell and weight once (linear interpolation)
    pos = (phi - phi_t[0]) / (phi_t[1] - phi_t[0])
    i0 = np.clip(pos.astype(np.intp), 0, n_table - 1)
    wt = pos - i0

    def lerp(table):
        return table[i0] * (1.0 - wt) + table[i0 + 1] * wt
    hu = np.empty(grid.shape_zyx, np.int16)
    labels = np.zeros(grid.shape_zyx, np.uint8)

    # couch: depends on y only; shell on both faces of the top, foam inside
    y0, y1 = body.back_y_m, body.back_y_m + body.couch_top_thickness_m
    f_top = _ramp(y0 - Y, sp[1]) * _ramp(Y - y1, sp[1]) * _ramp(np.abs(X) - body.couch_half_width_m, sp[0])
    f_core = _ramp(y0 + COUCH_SHELL_M - Y, sp[1]) * _ramp(Y - (y1 - COUCH_SHELL_M), sp[1]) * \
        _ramp(np.abs(X) - body.couch_half_width_m + COUCH_SHELL_M, sp[0])
    hu_couch = f_core * HU_COUCH_CORE + (f_top - f_core) * HU_COUCH_SHELL

    ellipsoids = body.all_ellipsoids()
    h = 1e-5
    for k, z in enumerate(zs):
        # skin: signed distance from the radial function, corrected by |grad F|
        r_t = body.radius(phi_t, z)
        rphi_t = np.gradient(r_t, phi_t)
        rz_t = (body.radius(phi_t, z + h) - body.radius(phi_t, z - h)) / (2 * h)
        r, r_phi, r_z = lerp(r_t), lerp(rphi_t), lerp(rz_t)
        # grad F = u - (r_phi / rho) du/dphi - r_z e_z   (see BodyModel.side_gradient)
        gx, gy = ux + r_phi * uy / rho, uy - r_phi * ux / rho
        gn = np.sqrt(gx * gx + gy * gy + r_z * r_z)
        d_side = (rho - r) / gn
        w_side = (np.abs(gx) * sp[0] + np.abs(gy) * sp[1] + np.abs(r_z) * sp[2]) / gn
        d_end = abs(z) - body.half_length_m
        end = d_end > d_side
        d = np.where(end, d_end, d_side)
        w = np.where(end, sp[2], w_side)
        f_body = _ramp(d, w)
        f_muscle = _ramp(d + FAT_LAYER_M, w)
        tissue = f_muscle * HU_MUSCLE + (f_body - f_muscle) * HU_FAT
        lab = (d < 0).astype(np.uint8)
        for e in ellipsoids:
            if abs(z - e.centre_m[2]) > e.radii_m[2] + sp[2]:
                continue
            iy, ix, f = _ellipsoid_fraction(e, xs, ys, z, sp)
            f = f * f_body[iy, ix]
            tissue[iy, ix] = tissue[iy, ix] * (1.0 - f) + f * e.hu
            sub = lab[iy, ix]
            sub[(f > 0.5) & (sub > 0)] = e.label
        outside = np.clip(1.0 - f_body - f_top, 0.0, 1.0)
        slice_hu = tissue + hu_couch * (1.0 - f_body) + outside * HU_AIR
        if noise_hu > 0:
            slice_hu = slice_hu + rng.normal(0.0, noise_hu, slice_hu.shape)
        hu[k] = np.clip(np.round(slice_hu), -1024, 3071).astype(np.int16)
        labels[k] = lab
    return CTVolume(grid, hu, labels)


def _to_sitk(arr: np.ndarray, grid: CTGrid):
    import SimpleITK as sitk

    img = sitk.GetImageFromArray(arr)
    img.SetSpacing(tuple(float(s) * 1000.0 for s in grid.spacing_m))  # ITK headers are in mm
    img.SetOrigin(tuple(float(o) * 1000.0 for o in grid.origin_ct_m))
    img.SetDirection((1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0))
    return img


def write_nifti(path: Path, arr: np.ndarray, grid: CTGrid) -> Path:
    import SimpleITK as sitk

    img = _to_sitk(arr, grid)
    # zlib level 1: the noisy HU volume barely compresses further, and level 6 costs 3x the time
    return atomic_write_with(path, lambda tmp: sitk.WriteImage(img, str(tmp), True, 1))


def read_volume(path: Path) -> tuple[np.ndarray, CTGrid]:
    """Any ITK-readable volume (or a DICOM series folder) -> array [z,y,x] and its grid (LPS metres).

    Only axis-aligned volumes are supported (direction = identity up to axis flips resolved by
    the reader); an oblique one raises, because the phantom places the body by axes.
    """
    import SimpleITK as sitk

    from .io import FormatError, itk_unreadable

    path = Path(path)
    try:   # ITK's own text starts with its source path: itk_unreadable gives `ugrt ct extract`'s message
        if path.is_dir():
            reader = sitk.ImageSeriesReader()
            files = reader.GetGDCMSeriesFileNames(str(path))
            if not files:
                raise FormatError(path, None, "no DICOM series in this folder")
            reader.SetFileNames(files)
            img = reader.Execute()
        else:
            if not path.is_file():
                raise FormatError(path, None, "volume file not found")
            img = sitk.ReadImage(str(path))
    except RuntimeError as e:
        raise itk_unreadable(path, e) from None
    if img.GetDimension() != 3:
        raise FormatError(path, None, f"expected a 3-D volume, got {img.GetDimension()}-D")
    D = np.asarray(img.GetDirection()).reshape(3, 3)
    if not np.allclose(D, np.eye(3), atol=1e-4):
        img = sitk.DICOMOrient(img, "LPS")  # reorders axes so the direction becomes identity
        D = np.asarray(img.GetDirection()).reshape(3, 3)
        if not np.allclose(D, np.eye(3), atol=1e-4):
            raise FormatError(path, "direction", "oblique volumes are not supported by the phantom builder")
    arr = sitk.GetArrayFromImage(img)
    grid = CTGrid(np.asarray(img.GetOrigin()) / 1000.0, np.asarray(img.GetSpacing()) / 1000.0, arr.shape)
    return arr, grid
