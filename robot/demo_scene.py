"""An analytic torso on a couch in front of the arm: a scene for tests and demos of the planner.

An elliptic cylinder (half-width `a` along base x, half-depth `b` along z, axis along base y)
lying on a couch top box, with skin points and outward normals in closed form. Independent of
the phantom world, so the robot package can be tested alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .scene import Scene


@dataclass(frozen=True)
class TorsoOnCouch:
    centre_x_m: float = 0.40        # in front of the arm's home pose (+x), like the phantom world
    couch_top_z_m: float = -0.20
    half_width_m: float = 0.16
    half_depth_m: float = 0.11
    half_length_m: float = 0.15
    couch_half_width_m: float = 0.28
    couch_half_length_m: float = 0.60
    couch_thickness_m: float = 0.05

    @property
    def axis_z_m(self) -> float:
        return self.couch_top_z_m + self.half_depth_m

    def surface(self, phi: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Skin points and outward unit normals; phi = 0 on top, +90 deg on the side facing the arm."""
        phi, y = np.broadcast_arrays(np.asarray(phi, float), np.asarray(y, float))
        a, b = self.half_width_m, self.half_depth_m
        s = -np.sign(self.centre_x_m) if self.centre_x_m != 0 else 1.0   # towards the base
        p = np.stack([self.centre_x_m + s * a * np.sin(phi), y, self.axis_z_m + b * np.cos(phi)], -1)
        n = np.stack([s * b * np.sin(phi), np.zeros_like(phi), a * np.cos(phi)], -1)
        return p, n / np.linalg.norm(n, axis=-1, keepdims=True)

    def mesh(self, n_phi: int = 256, n_y: int = 61) -> tuple[np.ndarray, np.ndarray]:
        phi = np.linspace(-np.pi, np.pi, n_phi, endpoint=False)
        ys = np.linspace(-self.half_length_m, self.half_length_m, n_y)
        P, _ = self.surface(phi[:, None], ys[None, :])
        V = P.reshape(-1, 3)
        idx = np.arange(n_phi * n_y).reshape(n_phi, n_y)
        i0, i1 = idx, np.roll(idx, -1, axis=0)
        quads = np.stack([i0[:, :-1], i1[:, :-1], i1[:, 1:], i0[:, 1:]], -1).reshape(-1, 4)
        F = [quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]]
        verts = [V]
        nv = len(V)
        for j, ycap in ((0, -self.half_length_m), (n_y - 1, self.half_length_m)):
            verts.append(np.array([[self.centre_x_m, ycap, self.axis_z_m]]))
            ring = idx[:, j]
            F.append(np.stack([np.full(n_phi, nv), ring, np.roll(ring, -1)], -1))
            nv += 1
        cx, w, L, t, z = self.centre_x_m, self.couch_half_width_m, self.couch_half_length_m, \
            self.couch_thickness_m, self.couch_top_z_m
        box = np.array([[x, y, zz] for x in (cx - w, cx + w) for y in (-L, L) for zz in (z - t, z)])
        bq = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
        F.append(np.array([tri for q in bq for tri in ((q[0], q[1], q[2]), (q[0], q[2], q[3]))]) + nv)
        verts.append(box)
        V = np.concatenate(verts)
        F = np.concatenate(F)
        return V, _orient_outward(V, F, self)

    def scene(self, ik_voxel_m: float = 0.01) -> Scene:
        V, F = self.mesh()
        return Scene.from_mesh(V, F, ik_voxel_m, source="analytic torso on couch")


def _orient_outward(V: np.ndarray, F: np.ndarray, body: TorsoOnCouch) -> np.ndarray:
    """Flip faces to point away from the solid they belong to: the torso axis, or the couch box centre."""
    tri = V[F]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    c = tri.mean(axis=1)
    centre = np.stack([np.full(len(c), body.centre_x_m), np.clip(c[:, 1], -0.5 * body.half_length_m,
                       0.5 * body.half_length_m), np.full(len(c), body.axis_z_m)], -1)
    centre[-12:] = [body.centre_x_m, 0.0, body.couch_top_z_m - body.couch_thickness_m / 2]   # the couch box
    out = np.einsum("ij,ij->i", n, c - centre) >= 0
    F = F.copy()
    F[~out] = F[~out][:, [0, 2, 1]]
    return F
