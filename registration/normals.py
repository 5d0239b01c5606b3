"""Surface normals at any query point: hybrid radius/KNN plane fit (the paper), or curvature-adaptive.

The paper fits a least-squares plane (PCA) to at most `max_nn = 20` neighbours within 0.05 m.
On a raw, dense RGBD cloud 20 neighbours span only a few millimetres, so the normal follows the
depth noise; "adaptive" then helps: it tries growing radii and keeps the largest one whose plane
residual is still explained by the noise (before curvature dominates). On the pipeline's fused,
voxelised (2.5 mm) cloud the 20 neighbours already span ~1 cm and the fused noise is ~0.1 mm,
and the paper's hybrid search measured better (phantom seed 0, 12 targets: median 0.32 deg,
max 1.5 deg vs adaptive 0.57 / 2.0 deg), so "hybrid" is the default.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

NORMAL_METHODS = ("hybrid", "adaptive")


@dataclass
class NormalEstimate:
    normals: np.ndarray      # N x 3 unit normals
    curvature: np.ndarray    # N surface variation lambda0 / (l0 + l1 + l2)
    radius_m: np.ndarray     # N neighbourhood radius used
    n_neighbors: np.ndarray  # N neighbours used


_LAST_TREE: list = []   # [points, fingerprint, tree] of the last cloud: callers often ask one target at a time


def _tree_for(pts: np.ndarray) -> cKDTree:
    """A KD-tree of `pts`, reused while the same memory with the same sampled rows comes back.

    The held reference keeps that memory from being reused for another cloud while cached.
    """
    fp = (pts.__array_interface__["data"][0], pts.shape, pts.strides,
          pts[0].tobytes(), pts[-1].tobytes(), pts[len(pts) // 2].tobytes(), pts[len(pts) // 3].tobytes())
    if _LAST_TREE and _LAST_TREE[1] == fp:
        return _LAST_TREE[2]
    tree = cKDTree(pts)
    _LAST_TREE[:] = [pts, fp, tree]
    return tree


def _pca_normal(nbrs: np.ndarray) -> tuple[np.ndarray, float, float]:
    c = nbrs.mean(axis=0)
    C = (nbrs - c).T @ (nbrs - c) / max(len(nbrs), 1)
    w, V = np.linalg.eigh(C)
    w = np.maximum(w, 0.0)
    return V[:, 0], float(w[0] / max(w.sum(), 1e-30)), float(np.sqrt(w[0]))


def estimate_normals(points: np.ndarray, query: np.ndarray | None = None, *, method: str = "hybrid",
                     radius_m: float = 0.05, max_nn: int = 20, noise_m: float = 0.0008,
                     radii_m: tuple[float, ...] = (0.006, 0.010, 0.015, 0.020, 0.030, 0.040),
                     outward_from: np.ndarray | None = None, viewpoint: np.ndarray | None = None,
                     tree: cKDTree | None = None, return_details: bool = False):
    """Normals of the surface sampled by `points` (N x 3) at `query` (M x 3; default: the points).

    Orientation: towards `viewpoint` when given (a camera sees the outside of the skin), else away
    from `outward_from` (a point inside the body; default the centroid of `points`).
    Returns M x 3 unit normals, or a NormalEstimate when `return_details`.
    """
    if method not in NORMAL_METHODS:
        raise ValueError(f"normal method must be one of {NORMAL_METHODS}, got {method!r}")
    pts = np.asarray(points, dtype=float)
    q = pts if query is None else np.atleast_2d(np.asarray(query, dtype=float))
    if len(pts) < 3:
        raise ValueError("need at least 3 points to estimate normals")
    tree = tree or _tree_for(pts)
    M = len(q)
    normals = np.zeros((M, 3))
    curv = np.zeros(M)
    used_r = np.zeros(M)
    used_n = np.zeros(M, dtype=int)
    if method == "hybrid":
        # Open3D's KDTreeSearchParamHybrid: the max_nn nearest within the radius.
        dist, idx = tree.query(q, k=min(max_nn, len(pts)), distance_upper_bound=radius_m)
        for i in range(M):
            sel = idx[i][np.isfinite(dist[i])]
            if len(sel) < 3:
                sel = tree.query(q[i], k=3)[1]
            normals[i], curv[i], _ = _pca_normal(pts[sel])
            used_r[i] = float(np.max(dist[i][np.isfinite(dist[i])], initial=0.0))
            used_n[i] = len(sel)
    else:
        radii = sorted(radii_m)
        for i in range(M):
            best = None
            for r in radii:
                sel = tree.query_ball_point(q[i], r)
                if len(sel) < 8:
                    continue
                n_i, c_i, rms = _pca_normal(pts[sel])
                # Plane residual beyond ~2x the depth noise means curvature (or an edge) has come in.
                if best is not None and rms > 2.0 * noise_m + 0.02 * r:
                    break
                best = (n_i, c_i, r, len(sel))
            if best is None:
                sel = tree.query(q[i], k=min(max_nn, len(pts)))[1]
                n_i, c_i, _ = _pca_normal(pts[sel])
                best = (n_i, c_i, float(np.linalg.norm(pts[sel] - q[i], axis=1).max()), len(sel))
            normals[i], curv[i], used_r[i], used_n[i] = best
    if viewpoint is not None:
        flip = np.einsum("ij,ij->i", normals, np.asarray(viewpoint, float) - q) < 0
    else:
        inside = pts.mean(axis=0) if outward_from is None else np.asarray(outward_from, float)
        flip = np.einsum("ij,ij->i", normals, q - inside) < 0
    normals[flip] *= -1
    if return_details:
        return NormalEstimate(normals, curv, used_r, used_n)
    return normals


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle between unit vectors row by row (degrees)."""
    a = np.atleast_2d(a) / np.linalg.norm(np.atleast_2d(a), axis=1, keepdims=True)
    b = np.atleast_2d(b) / np.linalg.norm(np.atleast_2d(b), axis=1, keepdims=True)
    return np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", a, b), -1.0, 1.0)))
