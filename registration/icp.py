"""Point-to-plane ICP against a fixed target whose KD-tree is built once and reused.

Open3D's `registration_icp` rebuilds the target's KD-tree on every call (~50 ms for a 2 mm CT
skin of 90k points) and always runs its iteration cap; CT-to-scan alignment calls ICP dozens of
times on the same CT. Here the tree lives with the target, each iteration is one nearest-neighbour
query plus a 6x6 solve, and iterations stop once the update is below a micrometre.

Same model as Open3D's point-to-plane estimation: residual `n_q . (T p - q)` for the nearest
target point q within the correspondence distance, linearised with a small rotation, the update
applied on the left (`T <- Exp(dx) T`), Huber weights `min(1, k / |r|)`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree


@dataclass
class PlaneTarget:
    """Target points with unit normals and their KD-tree (build once, align many times).

    `tree` is anything with cKDTree's `query(p, distance_upper_bound=...)`, e.g. a GridNearest.
    """

    points: np.ndarray
    normals: np.ndarray
    tree: "cKDTree | GridNearest"

    @classmethod
    def build(cls, points: np.ndarray, normals: np.ndarray) -> "PlaneTarget":
        p = np.ascontiguousarray(points, dtype=float)
        return cls(p, np.ascontiguousarray(normals, dtype=float), cKDTree(p))


@dataclass
class ICPResult:
    T: np.ndarray            # target <- source
    fitness: float           # fraction of source points with a correspondence (last iteration)
    rmse_m: float            # point-to-plane RMSE of those correspondences
    iterations: int


def _exp_se3_small(x: np.ndarray) -> np.ndarray:
    """4x4 of the update [omega, v] (rotation by Rodrigues, translation as is, like Open3D)."""
    w, v = x[:3], x[3:]
    th = float(np.linalg.norm(w))
    T = np.eye(4)
    if th > 1e-12:
        k = w / th
        K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
        T[:3, :3] = np.eye(3) + np.sin(th) * K + (1.0 - np.cos(th)) * (K @ K)
    T[:3, 3] = v
    return T


def point_to_plane(src: np.ndarray, target: PlaneTarget, T_init: np.ndarray, max_dist_m: float,
                   max_iterations: int = 15, huber_m: float | None = None, tol: float = 1e-6) -> ICPResult:
    """Align `src` (N x 3) to the target from `T_init`; stops when the update is below `tol` (rad and m)."""
    T = np.asarray(T_init, dtype=float).copy()
    src = np.ascontiguousarray(src, dtype=float)
    fit, rmse, it = 0.0, float("inf"), 0
    for it in range(1, max_iterations + 1):
        p = src @ T[:3, :3].T + T[:3, 3]
        d, i = target.tree.query(p, distance_upper_bound=max_dist_m)
        ok = np.isfinite(d)
        n_ok = int(ok.sum())
        fit = n_ok / max(len(src), 1)
        if n_ok < 6:
            rmse = float("inf")
            break
        p, i = p[ok], i[ok]
        n = target.normals[i]
        r = np.einsum("ij,ij->i", p - target.points[i], n)
        rmse = float(np.sqrt(np.mean(r * r)))
        J = np.empty((n_ok, 6))
        # p x n written out: np.cross costs more in argument handling than in arithmetic here
        J[:, 0] = p[:, 1] * n[:, 2] - p[:, 2] * n[:, 1]
        J[:, 1] = p[:, 2] * n[:, 0] - p[:, 0] * n[:, 2]
        J[:, 2] = p[:, 0] * n[:, 1] - p[:, 1] * n[:, 0]
        J[:, 3:] = n
        # einsum, not a BLAS product: a 6-column Gram matrix is too small to gain from BLAS
        # threads, and on a busy machine their spinning made the ICP 2x slower in wall time.
        Jw = J * np.minimum(1.0, huber_m / np.maximum(np.abs(r), 1e-12))[:, None] if huber_m else J
        A = np.einsum("ni,nj->ij", Jw, J)
        b = np.einsum("ni,n->i", Jw, r)
        try:
            x = -np.linalg.solve(A, b)
        except np.linalg.LinAlgError:
            break
        T = _exp_se3_small(x) @ T
        if np.linalg.norm(x[:3]) < tol and np.linalg.norm(x[3:]) < tol:
            break
    return ICPResult(T, fit, rmse, it)


class GridNearest:
    """Approximate nearest target point by a lookup table on a voxel grid (for the coarse ICP stages).

    Each cell holds the target point nearest its centre (a Euclidean distance transform of the
    occupied cells, built once): a query is one array lookup instead of a KD-tree descent, which
    for scan points centimetres off the skin costs ~1 us each. The chosen point is at most about a
    cell diagonal farther than the true nearest one: fine for correspondences within 1-4 cm.
    """

    def __init__(self, points: np.ndarray, cell_m: float = 0.005, margin_m: float = 0.05):
        from scipy import ndimage

        self.points = np.ascontiguousarray(points, dtype=float)
        self.cell = float(cell_m)
        self.lo = self.points.min(axis=0) - margin_m
        shape = np.ceil((self.points.max(axis=0) + margin_m - self.lo) / self.cell).astype(int) + 1
        ijk = np.floor((self.points - self.lo) / self.cell).astype(np.int64)
        owner = np.full(tuple(shape), -1, np.int64)
        owner[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = np.arange(len(self.points))
        idx = ndimage.distance_transform_edt(owner < 0, return_distances=False, return_indices=True)
        self.table = owner[idx[0], idx[1], idx[2]]
        self.shape = np.array(shape)
        self._shape_u = self.shape.astype(np.uint64)
        self._flat = self.table.ravel()

    def query(self, p: np.ndarray, distance_upper_bound: float = np.inf) -> tuple[np.ndarray, np.ndarray]:
        """(distance, index) like cKDTree.query: inf and len(points) where nothing is within the bound."""
        ijk = np.floor((p - self.lo) / self.cell).astype(np.int64)
        # one unsigned compare per axis: a negative index wraps to a huge one and fails it too
        inside = (ijk.view(np.uint64) < self._shape_u).all(axis=1)
        i = np.full(len(p), len(self.points), np.int64)
        c = ijk[inside]
        i[inside] = self._flat[(c[:, 0] * self.shape[1] + c[:, 1]) * self.shape[2] + c[:, 2]]
        d = np.full(len(p), np.inf)
        e = p[inside] - self.points[i[inside]]
        d[inside] = np.sqrt(np.einsum("ij,ij->i", e, e))
        far = d > distance_upper_bound
        d[far], i[far] = np.inf, len(self.points)
        return d, i
