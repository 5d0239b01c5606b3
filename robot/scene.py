"""The patient and couch around the arm: points for the IK's constraints, exact distances for checks.

A scene comes from a PLY file in the base frame: a triangle mesh (the phantom's skin + couch)
or a point cloud (a fused camera scan). The IK constrains capsules against a down-sampled
point set (`ik_points`); the independent check measures the full-resolution geometry: exact
point-to-triangle distances (Open3D ray-casting scene) for a mesh, exact point-to-segment
distances over every point for a cloud. A capsule point is inside the body when it lies behind
the nearest surface element (its outward normal); inside counts as negative clearance.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from ..datasets.io import FormatError
from .collision import point_segment_distance

CHECK_STEP_M = 0.002      # capsule axis sampling of the mesh check (error << 0.1 mm at our radii)


@dataclass
class Scene:
    points_base: np.ndarray            # (N,3) full resolution (cloud points or mesh vertices)
    normals_base: np.ndarray | None    # (N,3) outward, or None
    ik_points_base: np.ndarray         # (M,3) down-sampled for the IK constraints
    triangles: np.ndarray | None = None  # (F,3) vertex indices for a mesh scene
    source: str = ""
    ik_normals_base: np.ndarray | None = None  # (M,3) outward normals of the IK points, when known
    ik_voxel_m: float = 0.01

    def __post_init__(self):
        self._ik_tree = cKDTree(self.ik_points_base)
        self._tree = cKDTree(self.points_base) if self.triangles is None else None
        self._raycast = None

    # ---- construction ------------------------------------------------------------------

    @classmethod
    def from_points(cls, points_base: np.ndarray, normals_base: np.ndarray | None = None,
                    ik_voxel_m: float = 0.01, source: str = "") -> "Scene":
        P = np.asarray(points_base, dtype=float).reshape(-1, 3)
        if len(P) == 0 or not np.all(np.isfinite(P)):
            raise FormatError(source or "scene", None, "the scene has no (finite) points")
        N = None if normals_base is None else np.asarray(normals_base, dtype=float).reshape(-1, 3)
        if N is None:
            return cls(P, None, voxel_downsample(P, ik_voxel_m), None, source, None, ik_voxel_m)
        ik_P, ik_N = voxel_downsample(P, ik_voxel_m, N)
        return cls(P, N, ik_P, None, source, ik_N, ik_voxel_m)

    @classmethod
    def from_mesh(cls, vertices: np.ndarray, triangles: np.ndarray, ik_voxel_m: float = 0.01,
                  source: str = "") -> "Scene":
        V = np.asarray(vertices, dtype=float).reshape(-1, 3)
        F = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
        samples, sample_normals = sample_mesh(V, F, spacing_m=ik_voxel_m / 2)
        ik_P, ik_N = voxel_downsample(np.vstack([V, samples]), ik_voxel_m,
                                      np.vstack([vertex_normals(V, F), sample_normals]))
        return cls(V, None, ik_P, F, source, ik_N, ik_voxel_m)

    def translated(self, d_m: np.ndarray) -> "Scene":
        """The same scene moved by d (a couch shift), without re-sampling."""
        d = np.asarray(d_m, dtype=float).reshape(3)
        return Scene(self.points_base + d, self.normals_base, self.ik_points_base + d, self.triangles,
                     self.source, self.ik_normals_base, self.ik_voxel_m)

    # ---- queries -----------------------------------------------------------------------

    def nearest_ik_points(self, a: np.ndarray, b: np.ndarray, k: int) -> np.ndarray:
        """The k down-sampled points nearest to segment a-b (fewer if the scene is smaller)."""
        return self.nearest_ik_points_many(np.array([[a, b]]), k, np.inf)[0]

    def nearest_ik_points_many(self, segments: np.ndarray, k: int, within_m: float) -> list[np.ndarray]:
        """For each segment (C,2,3): up to k down-sampled points nearest to it, among those within
        `within_m` of its axis samples (one batched tree query)."""
        L = np.linalg.norm(segments[:, 1] - segments[:, 0], axis=1)
        n = np.maximum(2, np.ceil(L / 0.02).astype(int) + 1)
        X = np.concatenate([s[0] + np.linspace(0, 1, m)[:, None] * (s[1] - s[0]) for s, m in zip(segments, n)])
        kk = min(k, len(self.ik_points_base))
        d, idx = self._ik_tree.query(X, k=kk, distance_upper_bound=within_m)
        idx = np.asarray(idx).reshape(len(X), -1)
        out = []
        for seg, part in zip(segments, np.split(idx, np.cumsum(n)[:-1])):
            cand = np.unique(part[part < len(self.ik_points_base)])
            if len(cand) == 0:
                out.append(np.zeros((0, 3)))
                continue
            dd = point_segment_distance(self.ik_points_base[cand], seg[0], seg[1])
            out.append(self.ik_points_base[cand[np.argsort(dd)[:kk]]])
        return out

    def quick_clearance(self, segments: np.ndarray, need_m: np.ndarray, step_m: float = 0.01) -> np.ndarray:
        """Screen configurations: (B,C,2,3) capsule axes -> (B,) True where every capsule axis keeps
        `need_m[c]` from the down-sampled points.

        No inside test here: the capsule chain is connected and starts outside at the base, so a
        chain entering the body passes within `step_m` of the surface, which this test catches.
        """
        B, C = segments.shape[:2]
        L = np.linalg.norm(segments[:, :, 1] - segments[:, :, 0], axis=-1)
        S = max(2, int(np.ceil(L.max() / step_m)) + 1)
        t = np.linspace(0.0, 1.0, S)[None, None, :, None]
        X = segments[:, :, None, 0] + t * (segments[:, :, None, 1] - segments[:, :, None, 0])   # (B,C,S,3)
        d, _ = self._ik_tree.query(X.reshape(-1, 3), distance_upper_bound=float(need_m.max()))
        return np.all(d.reshape(B, C, S) >= need_m[None, :, None], axis=(1, 2))

    def quick_distances(self, segments: np.ndarray, step_m: float = 0.01, upto_m: float = 0.3) -> np.ndarray:
        """(B,C,2,3) capsule axes -> (B,C) distance of each axis to the down-sampled points
        (sampled every `step_m`; values beyond `upto_m` come back as `upto_m`)."""
        B, C = segments.shape[:2]
        L = np.linalg.norm(segments[:, :, 1] - segments[:, :, 0], axis=-1)
        S = max(2, int(np.ceil(L.max() / step_m)) + 1)
        t = np.linspace(0.0, 1.0, S)[None, None, :, None]
        X = segments[:, :, None, 0] + t * (segments[:, :, None, 1] - segments[:, :, None, 0])
        d, _ = self._ik_tree.query(X.reshape(-1, 3), distance_upper_bound=upto_m)
        return np.minimum(d.reshape(B, C, S).min(axis=2), upto_m)

    def capsule_clearances(self, segments: np.ndarray, radii_m: np.ndarray) -> np.ndarray:
        """Signed clearance of every capsule (C,2,3) with radii (C,): the independent check."""
        if self.triangles is not None:
            return self._mesh_clearances(segments, radii_m)
        return np.array([self._cloud_clearance(s[0], s[1], r) for s, r in zip(segments, radii_m)])

    def _mesh_clearances(self, segments: np.ndarray, radii_m: np.ndarray, coarse_m: float = 0.01,
                         fine_m: float = 0.0005, watch_m: float = 0.05) -> np.ndarray:
        """Exact point-to-triangle distances where they matter, bounds elsewhere.

        Coarse pass: axis samples every `coarse_m` against the down-sampled points, which are
        within `cover` of every surface point, so the surface is no nearer than d - cover. The
        distance is 1-Lipschitz along the axis: around every coarse local minimum whose bound
        comes within `watch_m` of the capsule radius, the axis is searched again at `fine_m`
        with exact (Open3D) signed distances; so are samples that look inside. A capsule with no
        such window reports its bound (it is more than `watch_m` clear anyway).
        """
        cover = self.ik_voxel_m * np.sqrt(3.0)
        L = np.linalg.norm(segments[:, 1] - segments[:, 0], axis=1)
        n = np.maximum(2, np.ceil(L / coarse_m).astype(int) + 1)
        ts = [np.linspace(0, 1, k) for k in n]
        X = np.concatenate([s[0] + t[:, None] * (s[1] - s[0]) for s, t in zip(segments, ts)])
        d_ik, idx = self._ik_tree.query(X)
        behind = np.zeros(len(X), bool)
        if self.ik_normals_base is not None:
            behind = np.einsum("ij,ij->i", X - self.ik_points_base[idx], self.ik_normals_base[idx]) < 0
        parts = np.split(d_ik - cover, np.cumsum(n)[:-1])
        behind_parts = np.split(behind, np.cumsum(n)[:-1])
        out = np.empty(len(segments))
        rest = np.empty(len(segments))      # the bound over the samples no window covers
        fine_X, fine_owner = [], []
        for i, (seg, t, lb, bh, r) in enumerate(zip(segments, ts, parts, behind_parts, radii_m)):
            out[i] = max(lb.min(), 0.0) - r
            step = L[i] / (len(t) - 1)
            local = (lb <= np.r_[np.inf, lb[:-1]]) & (lb <= np.r_[lb[1:], np.inf])
            cand = (local & (lb - 0.5 * step - r < watch_m)) | bh
            covered = cand | np.r_[cand[1:], False] | np.r_[False, cand[:-1]]
            rest[i] = max(lb[~covered].min(), 0.0) if np.any(~covered) else np.inf
            for k in np.nonzero(cand)[0]:
                tf = np.linspace(max(t[k] - 1.0 / (len(t) - 1), 0), min(t[k] + 1.0 / (len(t) - 1), 1),
                                 max(3, int(np.ceil(2 * step / fine_m)) + 1))
                fine_X.append(seg[0] + tf[:, None] * (seg[1] - seg[0]))
                fine_owner.append(np.full(len(tf), i))
        if fine_X:
            d_f = self._signed_distances(np.concatenate(fine_X))
            owner = np.concatenate(fine_owner)
            for i in np.unique(owner):
                di = d_f[owner == i]
                # Exact values replace the bound; inside (negative) wins outright.
                out[i] = (di[di < 0].min() if np.any(di < 0) else min(di.min(), rest[i])) - radii_m[i]
        return out

    def _signed_distances(self, X: np.ndarray) -> np.ndarray:
        import open3d as o3d
        ans = self._scene().compute_closest_points(o3d.core.Tensor(X.astype(np.float32)))
        closest = ans["points"].numpy().astype(float)
        normals = ans["primitive_normals"].numpy().astype(float)
        d = np.linalg.norm(X - closest, axis=1)
        return np.where(np.einsum("ij,ij->i", X - closest, normals) < -1e-6, -d, d)

    def segment_clearance(self, a: np.ndarray, b: np.ndarray, radius_m: float) -> float:
        """Signed clearance (m) of a capsule from the scene surface: negative when touching or inside."""
        if self.triangles is not None:
            return self._mesh_clearance(a, b, radius_m)
        return self._cloud_clearance(a, b, radius_m)

    def _cloud_clearance(self, a: np.ndarray, b: np.ndarray, radius_m: float) -> float:
        n = max(2, int(np.ceil(np.linalg.norm(b - a) / 0.005)) + 1)
        samples = a + np.linspace(0, 1, n)[:, None] * (b - a)
        d_s, i_s = self._tree.query(samples)
        # Every point closer to the segment than the best sample distance + half the sample step
        # lies in one of these balls: the exact minimum is among them.
        reach = float(d_s.min()) + 0.5 * np.linalg.norm(b - a) / (n - 1) + 1e-9
        cand = np.unique(np.concatenate([np.asarray(x, dtype=int) for x in
                                          self._tree.query_ball_point(samples, reach)] + [i_s]))
        d = point_segment_distance(self.points_base[cand], a, b)
        clearance = float(d.min()) - radius_m
        if self.normals_base is not None:
            behind = np.einsum("ij,ij->i", samples - self.points_base[i_s], self.normals_base[i_s]) < -1e-6
            if np.any(behind):
                return -float(d_s[behind].max()) - radius_m
        return clearance

    def _scene(self):
        if self._raycast is None:
            import open3d as o3d
            s = o3d.t.geometry.RaycastingScene()
            s.add_triangles(o3d.core.Tensor(self.points_base.astype(np.float32)),
                            o3d.core.Tensor(self.triangles.astype(np.uint32)))
            self._raycast = s
        return self._raycast

    def _mesh_clearance(self, a: np.ndarray, b: np.ndarray, radius_m: float) -> float:
        import open3d as o3d
        n = max(2, int(np.ceil(np.linalg.norm(b - a) / CHECK_STEP_M)) + 1)
        samples = (a + np.linspace(0, 1, n)[:, None] * (b - a)).astype(np.float32)
        ans = self._scene().compute_closest_points(o3d.core.Tensor(samples))
        closest = ans["points"].numpy().astype(float)
        normals = ans["primitive_normals"].numpy().astype(float)
        d = np.linalg.norm(samples - closest, axis=1)
        behind = np.einsum("ij,ij->i", samples - closest, normals) < -1e-6
        if np.any(behind):
            return -float(d[behind].max()) - radius_m
        return float(d.min()) - radius_m


def voxel_downsample(points: np.ndarray, voxel_m: float, normals: np.ndarray | None = None):
    """One point per occupied voxel: the centroid of the points in it (and their mean normal)."""
    keys = np.floor(points / voxel_m).astype(np.int64)
    _, inv, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    out = np.zeros((counts.size, 3))
    np.add.at(out, inv, points)
    out /= counts[:, None]
    if normals is None:
        return out
    nrm = np.zeros((counts.size, 3))
    np.add.at(nrm, inv, normals)
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    return out, nrm


def _face_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    tri = V[F]
    return np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])   # length = 2 * area


def vertex_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Area-weighted outward vertex normals (faces must be oriented outward)."""
    fn = _face_normals(V, F)
    vn = np.zeros_like(V)
    for k in range(3):
        np.add.at(vn, F[:, k], fn)
    return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)


def sample_mesh(V: np.ndarray, F: np.ndarray, spacing_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Points on every triangle at about `spacing_m` (large triangles, e.g. a couch box, get many),
    with the face's unit normal."""
    tri = V[F]
    fn = _face_normals(V, F)
    area = 0.5 * np.linalg.norm(fn, axis=1)
    fn = fn / np.maximum(2 * area[:, None], 1e-15)
    n = np.ceil(area / (spacing_m ** 2)).astype(int)
    big = n > 1
    centroids = tri[~big].mean(axis=1)
    if not np.any(big):
        return centroids, fn[~big]
    rng = np.random.default_rng(0)
    idx = np.repeat(np.nonzero(big)[0], n[big])
    u, v = rng.random(len(idx)), rng.random(len(idx))
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    t = tri[idx]
    pts = t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])
    return np.vstack([pts, centroids]), np.vstack([fn[idx], fn[~big]])


def load_scene(path: Path | str, ik_voxel_m: float = 0.01) -> Scene:
    """A PLY in the base frame: a triangle mesh, or a point cloud (normals used when present)."""
    import open3d as o3d
    path = Path(path)
    if not path.is_file():
        raise FormatError(path, None, "scene file not found")
    mesh = o3d.io.read_triangle_mesh(str(path))
    if len(mesh.triangles) > 0:
        return Scene.from_mesh(np.asarray(mesh.vertices), np.asarray(mesh.triangles), ik_voxel_m, str(path))
    cloud = o3d.io.read_point_cloud(str(path))
    if len(cloud.points) == 0:
        raise FormatError(path, None, "expected a PLY triangle mesh or point cloud in the robot base frame; "
                                      "found no points")
    normals = np.asarray(cloud.normals) if cloud.has_normals() else None
    return Scene.from_points(np.asarray(cloud.points), normals, ik_voxel_m, str(path))
