"""Cloud and depth filters: the paper's Gaussian + DBSCAN + voxel chain, workspace crop, couch removal."""

from __future__ import annotations

import numpy as np
import open3d as o3d

from ..robot.errors import DegenerateError
from .rgbd import Cloud


def to_o3d(points: np.ndarray, normals: np.ndarray | None = None, colors: np.ndarray | None = None) -> o3d.geometry.PointCloud:
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64)))
    if normals is not None:
        pc.normals = o3d.utility.Vector3dVector(np.ascontiguousarray(normals, dtype=np.float64))
    if colors is not None:
        pc.colors = o3d.utility.Vector3dVector(np.ascontiguousarray(colors, dtype=np.float64))
    return pc


def gaussian_depth(depth_m: np.ndarray, sigma_px: float = 1.0, max_jump_m: float = 0.01) -> np.ndarray:
    """Normalised (hole-aware) Gaussian smoothing of a depth image that keeps depth edges.

    Missing pixels (0) do not pull neighbours towards zero, and pixels whose smoothed value moved
    by more than `max_jump_m` (a depth edge) keep their raw value.
    """
    import cv2

    d = np.asarray(depth_m, dtype=np.float32)
    valid = (d > 0).astype(np.float32)
    k = int(2 * np.ceil(3 * sigma_px) + 1)
    num = cv2.GaussianBlur(d * valid, (k, k), sigma_px)
    den = cv2.GaussianBlur(valid, (k, k), sigma_px)
    with np.errstate(all="ignore"):
        sm = np.where(den > 1e-3, num / den, 0.0)
    out = np.where((valid > 0) & (np.abs(sm - d) <= max_jump_m), sm, d)
    return np.where(valid > 0, out, 0.0).astype(np.float32)


def voxel_down(cloud: Cloud, voxel_m: float) -> Cloud:
    """Voxel-grid down-sampling (centroid per voxel), keeping colours."""
    if len(cloud) == 0:
        return cloud
    pc = to_o3d(cloud.points, colors=cloud.colors).voxel_down_sample(voxel_m)
    return Cloud(np.asarray(pc.points), np.asarray(pc.colors) if cloud.colors is not None else None)


def dbscan_largest(cloud: Cloud, eps_m: float = 0.01, min_points: int = 10, keep_fraction: float = 0.05) -> Cloud:
    """DBSCAN; keep every cluster at least `keep_fraction` of the largest (drops floating noise)."""
    if len(cloud) == 0:
        raise DegenerateError("DBSCAN: empty cloud")
    labels = np.asarray(to_o3d(cloud.points).cluster_dbscan(eps=eps_m, min_points=min_points, print_progress=False))
    if labels.max() < 0:
        raise DegenerateError(f"DBSCAN found no cluster (eps {eps_m} m, min_points {min_points})")
    sizes = np.bincount(labels[labels >= 0])
    keep = np.flatnonzero(sizes >= keep_fraction * sizes.max())
    return cloud.select(np.isin(labels, keep))


def remove_outliers(cloud: Cloud, nb_neighbors: int = 16, std_ratio: float = 2.5) -> Cloud:
    if len(cloud) < nb_neighbors + 1:
        return cloud
    _, idx = to_o3d(cloud.points).remove_statistical_outlier(nb_neighbors, std_ratio)
    return cloud.select(np.asarray(idx, dtype=int))


def crop_box(cloud: Cloud, lo: np.ndarray, hi: np.ndarray) -> Cloud:
    """Keep points inside the axis-aligned workspace box [lo, hi] (in the cloud's frame)."""
    p = cloud.points
    m = np.all((p >= np.asarray(lo)) & (p <= np.asarray(hi)), axis=1)
    return cloud.select(m)


def remove_couch(cloud: Cloud, up: np.ndarray = np.array([0.0, 0.0, 1.0]), distance_m: float = 0.006,
                 max_tilt_deg: float = 20.0, margin_m: float = 0.004, max_planes: int = 3,
                 seed: int = 0) -> tuple[Cloud, np.ndarray | None]:
    """Find the couch top (a large plane facing `up` with the body above it) and drop it and all below.

    A flat patch of skin also faces up, so a plane counts as the couch only when few points lie
    below it. Returns the cloud without the couch and the plane [a, b, c, d] (n.p + d = 0, n up) or None.
    """
    up = np.asarray(up, dtype=float) / np.linalg.norm(up)
    pts = cloud.points
    rest = np.ones(len(pts), bool)
    o3d.utility.random.seed(seed)
    for _ in range(max_planes):
        idx = np.flatnonzero(rest)
        if idx.size < 100:
            break
        plane, inl = to_o3d(pts[idx]).segment_plane(distance_m, 3, 200)
        n, d = np.asarray(plane[:3]), float(plane[3])
        s = np.linalg.norm(n)
        n, d = n / s, d / s
        if n @ up < 0:
            n, d = -n, -d
        if np.degrees(np.arccos(np.clip(n @ up, -1, 1))) > max_tilt_deg or len(inl) < 0.05 * len(pts):
            rest[idx[np.asarray(inl, dtype=int)]] = False
            continue
        h = pts @ n + d
        above = h > margin_m
        below = h < -(distance_m + margin_m)   # couch sides, legs, floor: a few; a body under a plane: many
        if below.sum() <= 0.12 * above.sum():
            return cloud.select(above), np.array([*n, d])
        rest[idx[np.asarray(inl, dtype=int)]] = False
    return cloud, None
