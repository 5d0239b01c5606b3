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
        return cls(P, N, voxel_downsample(P, ik_voxel_m), None, source)

    @classmethod
    def from_mesh(cls, vertices: np.ndarray, triangles: np.ndarray, ik_voxel_m: float = 0.01,
                  source: str = "") -> "Scene":
        V = np.asarray(vertices, dtype=float).reshape(-1, 3)
        F = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
        samples = sample_mesh(V, F, spacing_m=ik_voxel_m / 2)
        return cls(V, None, voxel_downsample(np.vstack([V, samples]), ik_voxel_m), F, source)

    # ---- queries -----------------------------------------------------------------------

    def nearest_ik_points(self, a: np.ndarray, b: np.ndarray, k: int) -> np.ndarray:
        """The k down-sampled points nearest to segment a-b (fewer if the scene is smaller)."""
        n = max(2, int(np.ceil(np.linalg.norm(b - a) / 0.02)) + 1)
        samples = a + np.linspace(0, 1, n)[:, None] * (b - a)
        kk = min(k, len(self.ik_points_base))
        _, idx = self._ik_tree.query(samples, k=kk)
        cand = np.unique(np.asarray(idx).reshape(-1))
        d = point_segment_distance(self.ik_points_base[cand], a, b)
        return self.ik_points_base[cand[np.argsort(d)[:kk]]]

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


def voxel_downsample(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """One point per occupied voxel: the centroid of the points in it."""
    keys = np.floor(points / voxel_m).astype(np.int64)
    _, inv, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    out = np.zeros((counts.size, 3))
    np.add.at(out, inv, points)
    return out / counts[:, None]


def sample_mesh(V: np.ndarray, F: np.ndarray, spacing_m: float) -> np.ndarray:
    """Points on every triangle at about `spacing_m` (large triangles, e.g. a couch box, get many)."""
    tri = V[F]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    n = np.ceil(area / (spacing_m ** 2)).astype(int)
    big = n > 1
    if not np.any(big):
        return tri.mean(axis=1)
    rng = np.random.default_rng(0)
    idx = np.repeat(np.nonzero(big)[0], n[big])
    u, v = rng.random(len(idx)), rng.random(len(idx))
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    t = tri[idx]
    pts = t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])
    return np.vstack([pts, tri[~big].mean(axis=1)])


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
