"""Depth + colour frames to coloured point clouds in the frame of the camera whose pixel grid the depth
is on (the colour camera when aligned), and burst fusion.

A burst is 10-15 frames taken at one arm station. The paper keeps the "best" one; fusing all of
them per pixel lowers the temporal noise by ~sqrt(n) (median: ~sqrt(n / 1.57)) and fills
dropouts, so `fuse_burst(method="weighted")` is the default and "best" stays as the baseline.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..calib.pixels import d435_sigma_z
from ..datasets.io import FormatError
from ..datasets.png16 import png_size
from ..datasets.session import CameraIntrinsics, Session, StreamIntrinsics, read_depth_png
from ..robot.errors import DegenerateError

FUSION_METHODS = ("weighted", "median", "best")
DEFAULT_FUSION = "weighted"
DEFAULT_PIXEL_STRIDE = 2   # every 2nd pixel: 0.6 mm at 0.4 m is finer than the registration's voxels anyway


@dataclass
class Cloud:
    """Points (N x 3, metres) in the frame its name says, with optional colours (N x 3, 0..1 RGB)."""

    points: np.ndarray
    colors: np.ndarray | None = None
    sigma_m: np.ndarray | None = None  # per-point depth std (after fusion), when known

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def select(self, mask_or_index: np.ndarray) -> "Cloud":
        return Cloud(self.points[mask_or_index],
                     None if self.colors is None else self.colors[mask_or_index],
                     None if self.sigma_m is None else self.sigma_m[mask_or_index])


@dataclass
class FusedDepth:
    depth_m: np.ndarray       # H x W, 0 where no data
    sigma_m: np.ndarray       # H x W per-pixel std of the fused value (0 where no data)
    n_valid: np.ndarray       # H x W number of frames that contributed
    frame_index: int | None = None  # for "best": which frame was kept
    image_size: tuple[int, int] | None = None   # (width, height) of the images it was fused from, at full size


class DepthRangeError(DegenerateError):
    """Depth exists but none of it lies in the working range: most often depth units that are
    not what the session says, which the caller can point at."""


def check_depth(depth_m: np.ndarray, what: str = "depth image") -> np.ndarray:
    """Refuse depth that cannot give a cloud (empty, all zero, all NaN) with a clear message."""
    d = np.asarray(depth_m, dtype=np.float32)
    if d.ndim != 2 or d.size == 0:
        raise DegenerateError(f"{what}: expected a non-empty 2-D depth image, got shape {d.shape}")
    valid = np.isfinite(d) & (d > 0)
    if not valid.any():
        raise DegenerateError(f"{what}: no valid depth (all pixels are zero or NaN); "
                              "check the camera exposure, range and depth units")
    return np.where(valid, d, 0.0).astype(np.float32)


def fuse_burst(depths_m: list[np.ndarray], method: str = "weighted", fx_px: float = 424.0,
               min_valid_fraction: float = 0.5) -> FusedDepth:
    """Fuse a burst of depth frames (same station) per pixel.

    - "median": temporal median of the valid samples.
    - "weighted": inverse-variance weighted mean of the samples within 3 sigma of the median
      (sigma from the stereo noise model at that depth), which rejects flying pixels and is
      ~1.25x more efficient than the median on Gaussian noise.
    - "best": the paper's choice: the single frame with the most valid pixels.
    A pixel needs valid data in at least `min_valid_fraction` of the frames (flickering pixels
    at edges and grazing angles are the unreliable ones).
    """
    if method not in FUSION_METHODS:
        raise ValueError(f"fusion method must be one of {FUSION_METHODS}, got {method!r}")
    if not depths_m:
        raise DegenerateError("burst has no depth frames")
    shapes = {np.shape(d) for d in depths_m}
    if len(shapes) != 1:
        raise DegenerateError(f"burst frames differ in size: {sorted(shapes)}")
    stack = np.stack([np.asarray(d, dtype=np.float32) for d in depths_m])
    valid = (stack > 0) & (stack < np.inf)      # NaN fails both
    if not valid.any():
        raise DegenerateError("burst: no valid depth in any frame (all pixels zero or NaN)")
    n = stack.shape[0]
    if method == "best":
        k = int(np.argmax(valid.reshape(n, -1).sum(axis=1)))
        d = np.where(valid[k], stack[k], 0.0).astype(np.float32)
        sig = np.where(valid[k], d435_sigma_z(d, fx_px), 0.0).astype(np.float32)
        return FusedDepth(d, sig, valid[k].astype(np.int32), k)

    count = np.count_nonzero(valid, axis=0)
    enough = count >= max(1, int(np.ceil(min_valid_fraction * n)))
    # Median of the valid samples without nanmedian (slow): invalid -> +inf, sort, pick the middle.
    srt = np.sort(np.where(valid, stack, np.inf), axis=0)
    lo_i = np.clip((count - 1) // 2, 0, n - 1)
    hi_i = np.clip(count // 2, 0, n - 1)
    med = 0.5 * (np.take_along_axis(srt, lo_i[None], 0)[0] + np.take_along_axis(srt, hi_i[None], 0)[0])
    med = np.where(enough, med, np.nan)
    sigma1 = d435_sigma_z(np.where(enough, med, 0.0), fx_px)
    if method == "median":
        fused = med
        std = 1.2533 * sigma1 / np.sqrt(np.maximum(count, 1))
        used = count
    else:
        # A pixel's samples share the model variance (it is taken at their median depth), so the
        # inverse-variance weights are equal and only the inlier gate matters; the 1 mm floor
        # keeps quantised (1 mm units) depth from gating everything. Sorted samples: the same mean.
        inl = np.abs(srt - med[None]) <= 3.0 * np.maximum(sigma1, 1e-3)[None]   # inf and NaN fail
        used = np.count_nonzero(inl, axis=0)
        with np.errstate(all="ignore"):
            fused = np.where(inl, srt, 0.0).sum(axis=0) / used
        std = sigma1 / np.sqrt(np.maximum(used, 1))
        fused = np.where(enough & (used > 0), fused, np.nan)
    ok = np.isfinite(fused)
    if not ok.any():
        raise DegenerateError(f"burst: no pixel is valid in at least {min_valid_fraction:.0%} of the {n} frames")
    return FusedDepth(np.where(ok, fused, 0.0).astype(np.float32), np.where(ok, std, 0.0).astype(np.float32),
                      np.where(ok, used, 0).astype(np.int32))


_RAYS: dict[tuple, np.ndarray] = {}


def pixel_rays(intr: StreamIntrinsics, stride: int = 1) -> np.ndarray:
    """(H, W, 2) normalised ray (x/z, y/z) of each pixel centre, lens distortion inverted (cached)."""
    key = (intr.width, intr.height, intr.fx, intr.fy, intr.cx, intr.cy, tuple(np.asarray(intr.coeffs, float)), stride)
    r = _RAYS.get(key)
    if r is None:
        v, u = np.mgrid[0:intr.height:stride, 0:intr.width:stride].astype(np.float64)
        coeffs = np.asarray(intr.coeffs, float)
        if np.any(coeffs != 0):
            import cv2
            pts = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
            und = cv2.undistortPoints(pts, intr.K, coeffs, None, None, None,
                                      (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10))
            r = und.reshape(u.shape + (2,))
        else:
            r = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy], axis=-1)
        if len(_RAYS) > 16:
            _RAYS.clear()
        _RAYS[key] = r
    return r


def depth_to_cloud(depth_m: np.ndarray, intr: StreamIntrinsics, color_bgr: np.ndarray | None = None,
                   depth_scale: float = 1.0, depth_offset_m: float = 0.0, z_range_m: tuple[float, float] = (0.15, 2.0),
                   sigma_m: np.ndarray | None = None, stride: int = 1, sampled: bool = False,
                   image_size: tuple[int, int] | None = None) -> Cloud:
    """Back-project a depth image (metres) through pinhole intrinsics into the camera frame.

    The calibrated depth model `z_true = scale * z + offset` is applied first; lens distortion is
    inverted (aligned depth lives on the distorted colour grid); `stride` sub-samples pixels.
    `sampled`: the images are already sub-sampled (`depth[::stride, ::stride]`); `image_size`
    (width, height) is then their size before sampling, when known: sampling alone cannot tell
    847x479 from 848x480.
    """
    d = check_depth(depth_m)
    if image_size is not None and tuple(image_size) != (intr.width, intr.height):
        raise DegenerateError(f"depth image is {image_size[0]}x{image_size[1]} but the intrinsics say "
                              f"{intr.width}x{intr.height}")
    full = (intr.height, intr.width)
    want = (-(-full[0] // stride), -(-full[1] // stride)) if sampled else full
    if d.shape != want:
        if sampled and stride > 1:   # the array is the sample, not the image: say both
            raise DegenerateError(f"depth image sampled every {stride} pixels is {d.shape[1]}x{d.shape[0]} "
                                  f"(an image of about {d.shape[1] * stride}x{d.shape[0] * stride}), but the "
                                  f"intrinsics say {intr.width}x{intr.height} (sampled: {want[1]}x{want[0]})")
        raise DegenerateError(f"depth image is {d.shape[1]}x{d.shape[0]} but the intrinsics say "
                              f"{intr.width}x{intr.height}")

    def pick(img):
        a = np.asarray(img)
        return a if sampled else a[::stride, ::stride]

    z = pick(d)
    valid = z > 0
    z = np.where(valid, depth_scale * z + depth_offset_m, 0.0)
    valid &= (z >= z_range_m[0]) & (z <= z_range_m[1])
    if not valid.any():
        z_all = depth_scale * d[d > 0] + depth_offset_m
        raise DepthRangeError(f"no depth inside the working range {z_range_m[0]}-{z_range_m[1]} m (the image's "
                              f"depth spans {z_all.min():.4g}-{z_all.max():.4g} m)")
    rays = pixel_rays(intr, stride)
    zz = z[valid]
    pts = np.column_stack([rays[..., 0][valid] * zz, rays[..., 1][valid] * zz, zz]).astype(np.float64)
    colors = None
    if color_bgr is not None:
        c = pick(color_bgr)
        if c.shape[:2] == z.shape:
            colors = c[valid][:, ::-1].astype(np.float64) / 255.0
    sig = None if sigma_m is None else pick(sigma_m)[valid].astype(np.float64) * depth_scale
    return Cloud(pts, colors, sig)


def depth_grid(intrinsics: CameraIntrinsics) -> StreamIntrinsics:
    """The pixel grid depth images live on: the colour grid when depth is aligned to colour."""
    return intrinsics.color if intrinsics.aligned else intrinsics.depth


def full_image_size(path, depth_units_m: float = 1.0) -> tuple[int, int]:
    """(width, height) of an image at full size: a PNG's IHDR says it without decoding; any other
    format the depth reader takes is decoded once."""
    size = png_size(path)
    if size is not None:
        return size
    d = read_depth_png(Path(path), depth_units_m)
    return d.shape[1], d.shape[0]


def fuse_depth_files(paths: list, depth_units_m: float, method: str, stride: int, fx_px: float,
                     size: tuple[int, int] | None = None) -> FusedDepth:
    """A burst's depth PNGs fused on every `stride`-th pixel (plain arguments: runs in a process pool too).

    `size` (width, height): the intrinsics' depth grid, which each file must match at full size
    (sampling every 2nd pixel, 847x479 and 848x480 give the same array).
    """
    depths = [read_depth_png(p, depth_units_m, stride) for p in paths]   # names a missing or damaged file
    sizes = [full_image_size(p, depth_units_m) for p in paths]
    if len(set(sizes)) > 1:   # name the files
        odd = [f"{p} ({w}x{h})" for p, (w, h) in zip(paths, sizes) if (w, h) != sizes[0]]
        raise DegenerateError(f"burst frames differ in size: {paths[0]} is {sizes[0][0]}x{sizes[0][1]}, but "
                              + ", ".join(odd))
    if size is not None and sizes[0] != tuple(size):
        raise FormatError(paths[0], None, f"depth image is {sizes[0][0]}x{sizes[0][1]}, the camera intrinsics "
                                          f"(camera/intrinsics.json) say {size[0]}x{size[1]}")
    fused = fuse_burst(depths, method, fx_px=fx_px)
    fused.image_size = sizes[0]
    return fused


def fused_view_key(view_id, method: str, stride: int) -> tuple:
    return ("fused view", view_id, method, stride)


def prefetch_fused_views(session: Session, intrinsics: CameraIntrinsics, executor,
                         method: str = DEFAULT_FUSION, stride: int = DEFAULT_PIXEL_STRIDE) -> None:
    """Decode and fuse every scan view in `executor`, for the registration to `take` later.

    A command starts this before it imports the pipeline, so the scan is fused on the second core
    meanwhile. A registration with other settings misses the key and fuses afresh.
    """
    grid = depth_grid(intrinsics)
    fx_px = grid.fx * stride
    for v in session.views:
        paths = [session.path(f.depth) for f in v.frames]
        session.prefetch(fused_view_key(v.id, method, stride),
                         executor.submit(fuse_depth_files, paths, session.info.depth_units_m, method, stride, fx_px,
                                         (grid.width, grid.height)))
