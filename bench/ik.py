"""Benchmark: collision-aware perpendicular probe IK (ugrt) vs the vendor SDK's IK vs ikpy.

    .venv/bin/python bench/ik.py            # full: 125 targets in each of the phantom's 4 regions + "any"
    .venv/bin/python bench/ik.py --quick    # 15 per region (or UGRT_BENCH_QUICK=1)
    .venv/bin/python bench/ik.py --phantom DIR   # reuse a `make_phantom` output (else one is made)

What the planner is given: what a user has. The phantom session is calibrated and localised by
ugrt's own pipeline (calibrate_session + localize_session, as `ugrt localize` does); the scene
is the registered scan with the couch top the camera saw (`registration.scene_points_base()`),
the cloud `ugrt localize` plans against and writes as plan_scene.ply. Targets are planning-CT
skin points mapped to the base frame by the registration, with the CT normal (mean of the CT
surface normals within 5 mm: LocalizeConfig's default normal source), within 25 mm of each
region's localised markers, plus a group "any": CT skin points drawn anywhere on the scanned
section. The truth/ folder is read only to score.

Which targets: every candidate that passes a geometric test that knows nothing of any solver:
  reach  the wrist centre of a perpendicular probe (p + n (probe length + d6)) lies inside the
         shell the shoulder can reach (radii from the DH table over joint 3's full range);
  cone   the probe points no further than APPROACH_CONE_DEG from straight down (supine patient).
A random `per_region` of them enter the comparison; infeasible targets stay in. Separately, the
"known feasible" subset: targets where our own search (damped least squares on the full pose
over 24 spins x 6 seeds, own FK, no ugrt or vendor IK) finds a pose that the independent judge
passes against the TRUE scene. That search is not complete: answers of any solver that pass the
judge on targets it missed are counted and printed.

Solvers, all from the same start (the home configuration) on the same targets:
  ugrt    ProbeIK (casadi + Ipopt, closed-form starts) against the registered scan: probe axis
          within 0.5 deg, free spin, 20 mm clearance, 3 deg joint margins
  vendor  Robotic_Arm Algo.rm_algo_inverse_kinematics: full 6-D pose (spin: home's, projected),
          no collision model
  ikpy    position + probe axis (orientation_mode "Z", free spin), no collision model

The independent judge (this file, no ugrt kinematics or collision code): forward kinematics from
the RM65-6F modified-DH table written out here (checked at start against the vendor SDK's
offline FK when the SDK is installed), the capsules read from robot/collision_rm65.yaml with
yaml, exact segment-to-triangle distances (numpy) to the TRUE skin + couch mesh
(truth/body_base.ply), inside test by ray parity; tip within 0.1 mm of the target and axis within
0.5 deg of its normal, joints inside their stops (the vendor's, as the ArmModel lists them; ugrt's
own 3 deg margins are not required), clearance of the file's `capsules` >= its margin (the probe
head, `transit_capsules`, touches the skin by design and is excepted, as in the spec). A capsule
axis crossing the surface scores -radius; one wholly inside, -(distance + radius). It also
measures the tip against the true skin (distance along the true normal, and the axis against
that normal): the registration's error, the same for every solver. ugrt's own clearance code
(capsule_segments + Scene.capsule_clearances) run on the true mesh is kept beside it, labelled
as ugrt's, and the two are compared. Not in the true mesh (nor scored): the calibration board's
stand on the couch.
Timing is wall-clock on a shared 2-core machine: noisy; compare ratios, not absolutes.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

ROOT = Path(__file__).resolve().parent

import ugrt.robot  # noqa: E402
from ugrt.datasets.io import atomic_write_json  # noqa: E402
from ugrt.robot.collision import capsule_segments, load_collision_model  # noqa: E402
from ugrt.robot.ik import IKConfig, ProbeIK, probe_frame  # noqa: E402
from ugrt.robot.kinematics import RM65_6F, default_probe_tool, fk  # noqa: E402
from ugrt.robot.scene import Scene, load_scene  # noqa: E402
from ugrt.robot.simulator import DEFAULT_HOME_RAD  # noqa: E402
from ugrt.robot.transforms import T_to_pose6, rot_x, rot_z  # noqa: E402

MODEL = RM65_6F
TOOL = default_probe_tool().T_flange_tool
POS_TOL_M = 0.1e-3
AXIS_TOL_DEG = 0.5
APPROACH_CONE_DEG = 90.0      # probe axis within this of straight down (base -z)
REGION_RADIUS_M = 0.025       # candidates within this of a region's localised markers
ORACLE_SPINS, ORACLE_SEEDS, ORACLE_MAX_JUDGED = 24, 6, 12


# ---- the independent judge: own kinematics, the capsule spec, exact distances ----------------

# RM65-6F, modified (Craig) DH as the vendor publishes it: (a_{i-1} m, alpha_{i-1} deg, d_i m, theta offset deg).
# Written out here rather than taken from ugrt.robot.kinematics; `check_own_fk` compares it with the SDK.
DH_RM65_6F = ((0.0, 0.0, 0.2405, 0.0), (0.0, 90.0, 0.0, 90.0), (0.256, 0.0, 0.0, 90.0),
              (0.0, 90.0, 0.210, 0.0), (0.0, -90.0, 0.0, 0.0), (0.0, 90.0, 0.1725, 0.0))
PROBE_LEN_M = 0.16            # the probe tip on the flange z axis (the task's tool)
SPEC_FILE = Path(ugrt.robot.__file__).resolve().parent / "collision_rm65.yaml"


def own_link_frames(q) -> np.ndarray:
    """(B,7,4,4) base -> link i frames (link 0 the base, 6 the flange): Rx(alpha) Tx(a) Rz(theta) Tz(d)."""
    q = np.atleast_2d(np.asarray(q, float))
    B = len(q)
    F = np.empty((B, 7, 4, 4))
    F[:, 0] = np.eye(4)
    for i, (a, al, d, off) in enumerate(DH_RM65_6F):
        al = np.radians(al)
        th = q[:, i] + np.radians(off)
        ct, st, ca, sa = np.cos(th), np.sin(th), np.cos(al), np.sin(al)
        L = np.zeros((B, 4, 4))
        L[:, 0, 0], L[:, 0, 1], L[:, 0, 3] = ct, -st, a
        L[:, 1, 0], L[:, 1, 1], L[:, 1, 2], L[:, 1, 3] = st * ca, ct * ca, -sa, -sa * d
        L[:, 2, 0], L[:, 2, 1], L[:, 2, 2], L[:, 2, 3] = st * sa, ct * sa, ca, ca * d
        L[:, 3, 3] = 1.0
        F[:, i + 1] = F[:, i] @ L
    return F


def own_tip(F: np.ndarray) -> np.ndarray:
    """(B,4,4) probe tip frames from own link frames."""
    T = F[:, -1].copy()
    T[:, :3, 3] += PROBE_LEN_M * T[:, :3, 2]
    return T


def check_own_fk() -> str:
    """Own FK against the vendor SDK's offline FK (the same check tests/test_kinematics.py makes of ugrt's)."""
    if not np.allclose(TOOL, np.r_[np.c_[np.eye(3), [0.0, 0.0, PROBE_LEN_M]], [[0, 0, 0, 1]]], atol=1e-12):
        raise SystemExit("the solvers' tool is not the judge's 160 mm probe")
    try:
        from Robotic_Arm import rm_robot_interface as rm
    except ImportError:
        return "vendor SDK not installed: own FK not checked against it"
    algo = rm.Algo(rm.rm_robot_arm_model_e.RM_MODEL_RM_65_E, rm.rm_force_type_e.RM_MODEL_RM_SF_E)
    q = np.random.default_rng(7).uniform(MODEL.lower_rad, MODEL.upper_rad, (200, 6))
    F = own_link_frames(q)[:, -1]
    pe, re = 0.0, 0.0
    for qi, T in zip(q, F):
        p = algo.rm_algo_forward_kinematics(list(np.degrees(qi)), 1)
        R = Rotation.from_euler("xyz", p[3:]).as_matrix()       # Realman: R = Rz Ry Rx
        pe, re = max(pe, float(np.linalg.norm(T[:3, 3] - p[:3]))), max(re, float(np.abs(T[:3, :3] - R).max()))
    if pe > 10e-6 or re > 1e-4:
        raise SystemExit(f"own FK disagrees with the vendor SDK: {pe * 1e6:.1f} um, {re:.1e}")
    return f"own FK = vendor SDK offline FK to {pe * 1e6:.2f} um, {re:.1e} (200 random configurations)"


def own_jacobian(F: np.ndarray) -> np.ndarray:
    """(B,6,6) geometric Jacobian of the probe tip, rows [v; w], from own link frames."""
    tip = own_tip(F)[:, :3, 3]
    z, o = F[:, 1:, :3, 2], F[:, 1:, :3, 3]
    J = np.empty((len(F), 6, 6))
    J[:, :3] = np.swapaxes(np.cross(z, tip[:, None] - o), 1, 2)
    J[:, 3:] = np.swapaxes(z, 1, 2)
    return J


def _dot(a, b):
    return np.einsum("...i,...i->...", a, b)


def point_triangle_closest(P, A, B, C):
    """Closest points on triangles ABC to points P (all (M,3)): Ericson's Voronoi-region test."""
    ab, ac, ap, bp, cp = B - A, C - A, P - A, P - B, P - C
    d1, d2, d3, d4, d5, d6 = _dot(ab, ap), _dot(ac, ap), _dot(ab, bp), _dot(ac, bp), _dot(ab, cp), _dot(ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        den = va + vb + vc
        out = A + (vb / den)[:, None] * ab + (vc / den)[:, None] * ac                 # inside the face
        # later regions win: edge BC, edge AC, vertex C, edge AB, vertex B, vertex A
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        out = np.where(((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0))[:, None], B + w[:, None] * (C - B), out)
        w = d2 / (d2 - d6)
        out = np.where(((vb <= 0) & (d2 >= 0) & (d6 <= 0))[:, None], A + w[:, None] * ac, out)
        out = np.where(((d6 >= 0) & (d5 <= d6))[:, None], C, out)
        v = d1 / (d1 - d3)
        out = np.where(((vc <= 0) & (d1 >= 0) & (d3 <= 0))[:, None], A + v[:, None] * ab, out)
        out = np.where(((d3 >= 0) & (d4 <= d3))[:, None], B, out)
        out = np.where(((d1 <= 0) & (d2 <= 0))[:, None], A, out)
    return out


def segment_segment_distance(P1, Q1, P2, Q2):
    """Distance between segments P1Q1 and P2Q2 (all (M,3)): clamped closest parameters."""
    d1, d2, r = Q1 - P1, Q2 - P2, P1 - P2
    a, e, f, c, b = _dot(d1, d1), _dot(d2, d2), _dot(d2, r), _dot(d1, r), _dot(d1, d2)
    den = a * e - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(den > 1e-12 * a * e, np.clip((b * f - c * e) / den, 0.0, 1.0), 0.0)
        t = (b * s + f) / e
        s = np.where(t < 0, np.clip(-c / a, 0.0, 1.0), np.where(t > 1, np.clip((b - c) / a, 0.0, 1.0), s))
        t = np.clip(t, 0.0, 1.0)
    return np.linalg.norm(P1 + s[:, None] * d1 - (P2 + t[:, None] * d2), axis=1)


def segment_hits_triangle(P, Q, A, B, C):
    """Does segment PQ cross triangle ABC (Moller-Trumbore with the segment's parameter in [0,1])?"""
    d, e1, e2 = Q - P, B - A, C - A
    h = np.cross(d, e2)
    det = _dot(e1, h)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / det
        s = P - A
        u = inv * _dot(s, h)
        qv = np.cross(s, e1)
        v, t = inv * _dot(d, qv), inv * _dot(e2, qv)
    return (np.abs(det) > 1e-18) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t >= 0) & (t <= 1)


def segment_triangle_distance(P, Q, A, B, C):
    """Exact distance of segments PQ to triangles ABC: 0 when they cross, else the least of the
    end points to the triangle and the triangle's edges to the segment."""
    d = np.minimum(np.linalg.norm(P - point_triangle_closest(P, A, B, C), axis=1),
                   np.linalg.norm(Q - point_triangle_closest(Q, A, B, C), axis=1))
    for U, W in ((A, B), (B, C), (C, A)):
        d = np.minimum(d, segment_segment_distance(P, Q, U, W))
    return np.where(segment_hits_triangle(P, Q, A, B, C), 0.0, d)


class TrueSurface:
    """A closed triangle mesh (the phantom's true skin + couch box) with exact distances.

    Candidates: a k-d tree of triangle centroids per size class, each searched with its largest
    centroid-to-vertex distance as padding, so no triangle within the asked radius is missed;
    the few huge faces (the couch box) are always taken. Inside: vertical-ray parity."""

    def __init__(self, V, F):
        self.V, self.F = np.asarray(V, float), np.asarray(F, np.int64)
        T = self.V[self.F]
        self.A, self.B, self.C = T[:, 0], T[:, 1], T[:, 2]
        cen = T.mean(axis=1)
        rho = np.linalg.norm(T - cen[:, None], axis=2).max(axis=1)
        self.classes = []
        for lo_r, hi_r in ((0.0, 0.005), (0.005, 0.05), (0.05, 0.3)):
            i = np.nonzero((rho > lo_r) & (rho <= hi_r))[0]
            if len(i):
                self.classes.append((i, float(rho[i].max()), cKDTree(cen[i])))
        self.always = np.nonzero(rho > 0.3)[0]
        self.skin = np.ones(len(self.F), bool)
        self.skin[self.always] = False
        fn = np.cross(self.B - self.A, self.C - self.A)
        self.area2 = np.linalg.norm(fn, axis=1)
        self.fn = fn / np.maximum(self.area2[:, None], 1e-30)
        lo, hi = T.min(axis=1), T.max(axis=1)
        # 1 cm xy cells listing the triangles over them, for the vertical-ray inside test
        self.cell = 0.01
        clo = np.floor(lo[:, :2] / self.cell).astype(np.int64)
        chi = np.floor(hi[:, :2] / self.cell).astype(np.int64)
        span = chi - clo
        keys, tris = [], []
        fit = np.nonzero((span.max(axis=1) <= 2) & (rho <= 0.3))[0]
        for k in range(3):
            for l in range(3):
                m = fit[(span[fit, 0] >= k) & (span[fit, 1] >= l)]
                keys.append(clo[m] + [k, l])
                tris.append(m)
        for t in np.nonzero((span.max(axis=1) > 2) & (rho <= 0.3))[0]:
            g = np.stack(np.meshgrid(np.arange(clo[t, 0], chi[t, 0] + 1), np.arange(clo[t, 1], chi[t, 1] + 1)), -1)
            keys.append(g.reshape(-1, 2))
            tris.append(np.full(len(keys[-1]), t))
        keys, tris = np.concatenate(keys), np.concatenate(tris)
        order = np.lexsort((keys[:, 1], keys[:, 0]))
        keys, tris = keys[order], tris[order]
        starts = np.nonzero(np.r_[True, np.any(keys[1:] != keys[:-1], axis=1)])[0]
        ends = np.r_[starts[1:], len(keys)]
        self.buckets = {(int(keys[s, 0]), int(keys[s, 1])): tris[s:e] for s, e in zip(starts, ends)}

    def near(self, X, radius_m: float) -> np.ndarray:
        """Triangles that may lie within radius of a point of X (K,3): a superset."""
        out = [self.always]
        for i, rho, tree in self.classes:
            hits = tree.query_ball_point(X, radius_m + rho)
            j = [np.asarray(h, np.int64) for h in hits if len(h)]
            if j:
                out.append(i[np.unique(np.concatenate(j))])
        return np.concatenate(out)

    def upper_bound(self, X) -> float:
        """A distance the surface is certainly within from some point of X: the nearest centroid
        (a centroid lies on its triangle)."""
        return min(float(tree.query(X)[0].min()) for _, _, tree in self.classes)

    def inside(self, x) -> bool:
        x = np.asarray(x, float) + [1.1e-7, 1.7e-7, 0.0]     # off the vertices' grid
        i = np.concatenate([self.buckets.get(tuple(int(v) for v in np.floor(x[:2] / self.cell)), np.zeros(0, np.int64)),
                            self.always])
        P, Q = np.broadcast_to(x, (len(i), 3)), np.broadcast_to(x + [0.0, 0.0, 10.0], (len(i), 3))
        return int(segment_hits_triangle(P, Q, self.A[i], self.B[i], self.C[i]).sum()) % 2 == 1

    def segment_distance(self, a, b, watch_m: float) -> tuple[float, bool, int]:
        """Exact distance of segment ab to the surface when below watch_m (else watch_m, a lower
        bound), whether the segment lies inside the closed mesh (when it does not cross it), and
        the nearest triangle (-1 beyond watch_m)."""
        L = float(np.linalg.norm(b - a))
        n = max(2, int(np.ceil(L / 0.01)) + 1)
        h = L / (n - 1)
        X = a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)
        r = min(watch_m, self.upper_bound(X))
        i = self.near(X, r + 0.5 * h)
        d, tri = watch_m, -1
        if len(i):
            P, Q = np.broadcast_to(a, (len(i), 3)), np.broadcast_to(b, (len(i), 3))
            di = segment_triangle_distance(P, Q, self.A[i], self.B[i], self.C[i])
            k = int(np.argmin(di))
            if di[k] < d:
                d, tri = float(di[k]), int(i[k])
        return d, (d > 0 and self.inside(a)), tri

    def closest(self, x, within_m: float = 0.05):
        """Closest point of the skin (not the couch box) to x, or None beyond within_m."""
        i = self.near(x[None], within_m)
        i = i[self.skin[i]]
        if len(i) == 0:
            return None, -1, np.inf
        cp = point_triangle_closest(np.broadcast_to(x, (len(i), 3)), self.A[i], self.B[i], self.C[i])
        dd = np.linalg.norm(cp - x, axis=1)
        k = int(np.argmin(dd))
        return (cp[k], int(i[k]), float(dd[k])) if dd[k] <= within_m else (None, -1, np.inf)

    def normal_at(self, x, tri: int, radius_m: float = 0.003) -> np.ndarray:
        """Area-weighted outward face normal of triangle `tri` (the closest) and the skin triangles
        with a centroid within radius of x."""
        i = self.near(x[None], radius_m)
        i = i[self.skin[i]]
        cen = (self.A[i] + self.B[i] + self.C[i]) / 3.0
        i = np.r_[i[np.linalg.norm(cen - x, axis=1) <= radius_m], tri]
        n = (self.fn[i] * self.area2[i, None]).sum(axis=0)
        return n / np.linalg.norm(n)


class IndependentJudge:
    """Scores a joint answer against the TRUE scene with none of ugrt's kinematics or collision code."""

    WATCH_M = 0.05            # clearances below this are exact; above it, reported as this (a lower bound)

    def __init__(self, truth_ply: Path):
        import open3d as o3d
        mesh = o3d.io.read_triangle_mesh(str(truth_ply))
        V, F = np.asarray(mesh.vertices, float), np.asarray(mesh.triangles, np.int64)
        self.surface = TrueSurface(V, F)
        spec = yaml.safe_load(SPEC_FILE.read_text(encoding="utf-8"))
        self.margin_m = float(spec["margin_m"])
        caps = spec["capsules"]
        self.names = [c["name"] for c in caps]
        self.frame = [7 if c["frame"] == "probe" else int(c["frame"]) for c in caps]
        self.a = np.array([c["a"] for c in caps], float)
        self.b = np.array([c["b"] for c in caps], float)
        self.radii = np.array([c["radius"] for c in caps], float)
        vol = np.einsum("ij,ij->i", self.surface.A, np.cross(self.surface.B, self.surface.C)).sum() / 6.0
        if vol <= 0:
            raise SystemExit(f"{truth_ply}: faces not oriented outward (signed volume {vol:.3g})")

    def capsule_axes(self, q) -> np.ndarray:
        F = own_link_frames(q)
        Fx = np.concatenate([F[0], own_tip(F)], axis=0)          # index 7: the probe tip frame
        R, t = Fx[self.frame, :3, :3], Fx[self.frame, :3, 3]
        return np.stack([np.einsum("cij,cj->ci", R, self.a) + t, np.einsum("cij,cj->ci", R, self.b) + t], axis=1)

    def clearances(self, q, nearest: bool = False):
        """(C,) signed clearance of each capsule to the true mesh (negative: touching or inside);
        with `nearest`, also what each is nearest to: "skin", "couch" or "" (beyond the watch)."""
        out, what = np.empty(len(self.radii)), []
        for c, (a, b) in enumerate(self.capsule_axes(q)):
            d, inside, tri = self.surface.segment_distance(a, b, self.WATCH_M + self.radii[c])
            out[c] = (-d if inside else d) - self.radii[c]
            what.append("" if tri < 0 else ("skin" if self.surface.skin[tri] else "couch"))
        return (out, what) if nearest else out

    def pose(self, q, p, n) -> dict:
        T = own_tip(own_link_frames(q))[0]
        pe = float(np.linalg.norm(T[:3, 3] - p))
        ae = float(np.degrees(np.arccos(np.clip(T[:3, 2] @ (-n / np.linalg.norm(n)), -1, 1))))
        limits = bool(np.all((q >= MODEL.lower_rad) & (q <= MODEL.upper_rad)))
        return {"pos_m": pe, "axis_deg": ae, "limits": limits,
                "pose_ok": pe <= POS_TOL_M and ae <= AXIS_TOL_DEG and limits, "T": T}

    def __call__(self, q, p, n) -> dict:
        if q is None or not np.all(np.isfinite(q)):
            return {"returned": False}
        q = np.asarray(q, float)
        r = self.pose(q, p, n)
        T = r.pop("T")
        clr, what = self.clearances(q, nearest=True)
        c = int(np.argmin(clr))
        r.update(returned=True, clearance_m=float(clr[c]), nearest=self.names[c], nearest_surface=what[c],
                 ok=r["pose_ok"] and float(clr.min()) >= self.margin_m,
                 limit_margin_deg=float(np.degrees(np.min(np.minimum(q - MODEL.lower_rad, MODEL.upper_rad - q)))))
        # the tip against the true skin: the registration's error (the same target for every solver)
        cp, tri, d = self.surface.closest(T[:3, 3])
        if cp is not None:
            nt = self.surface.normal_at(cp, tri)
            r["skin_m"] = float(np.sign((T[:3, 3] - cp) @ nt) * d)          # + outside the skin
            r["true_axis_deg"] = float(np.degrees(np.arccos(np.clip(T[:3, 2] @ -nt, -1, 1))))
        return r


def judge_ugrt_code(scene_true: Scene, cm, q) -> float:
    """ugrt's OWN clearance code (capsule_segments + Scene.capsule_clearances) on the true mesh:
    the old judge, kept to compare with the independent one. Not independent evidence."""
    radii = np.array([c.radius_m for c in cm.capsules])
    return float(scene_true.capsule_clearances(capsule_segments(MODEL, cm, q, TOOL), radii).min())


# ---- the world, as a user has it --------------------------------------------------------

def phantom_dir(arg: str | None, seed: int) -> Path:
    if arg:
        return Path(arg)
    from ugrt.datasets.phantom import PhantomConfig, make_phantom
    out = Path(tempfile.mkdtemp(prefix="ugrt-bench-ik-"))
    print(f"making a phantom (seed {seed}) in {out} ...", flush=True)
    make_phantom(out, PhantomConfig.small(seed=seed))
    return out


def localise(session_dir: Path):
    """ugrt's calibration and localisation of the session, as `ugrt localize` runs them."""
    from ugrt.calib.pipeline import calibrate_session
    from ugrt.datasets.session import read_session
    from ugrt.localize.pipeline import LocalizeConfig, localize_session
    s = read_session(session_dir)
    cal = calibrate_session(s).calibration
    cfg = LocalizeConfig()
    cfg.registration.ct_cache = False          # no shared cache written by a benchmark
    return localize_session(s, cal, cfg)


def region_targets(loc, rng: np.random.Generator, n_any: int) -> dict:
    """Candidate targets per region: planning-CT skin points in the base frame (the registration's
    T_base_ct) with the CT normal averaged over 5 mm, within REGION_RADIUS_M of the region's
    localised markers and facing as they do; and group "any": `n_any` CT skin points drawn
    anywhere on the CT's skin. Shuffled."""
    reg = loc.registration
    T = reg.T_base_ct
    Pc, Nc = reg.ct_model.points_ct, reg.ct_model.normals_ct
    P = Pc @ T[:3, :3].T + T[:3, 3]
    tree = cKDTree(Pc)

    def normals(idx):
        N = np.empty((len(idx), 3))
        for k, nb in enumerate(tree.query_ball_point(Pc[idx], 0.005)):
            v = Nc[nb].mean(axis=0)
            N[k] = T[:3, :3] @ (v / np.linalg.norm(v))
        return N
    markers: dict = {}
    for t in loc.targets:
        head = t.name.split("-")[0]
        if head.startswith("R") and head[1:].isdigit() and t.normal_base is not None:
            markers.setdefault(int(head[1:]), []).append((t.base_m, t.normal_base))
    out = {}
    for r in sorted(markers):
        M = np.array([m for m, _ in markers[r]])
        Mn = np.array([nn for _, nn in markers[r]])
        d = np.min(np.linalg.norm(P[:, None, :] - M[None], axis=-1), axis=1)
        idx = np.nonzero(d < REGION_RADIUS_M)[0]
        N = normals(idx)
        ok = np.max(N @ Mn.T, axis=1) > 0.5
        perm = rng.permutation(int(ok.sum()))
        out[r] = (P[idx][ok][perm], N[ok][perm])
    idx = rng.choice(len(P), min(len(P), n_any), replace=False)
    out["any"] = (P[idx], normals(idx))
    return out


def reach_shell() -> tuple[np.ndarray, float, float, float]:
    """Shoulder point, the wrist-centre distances it reaches (joint 3 over its full range, own FK)
    and the tip-to-wrist-centre offset of a probe on the flange axis."""
    q = np.zeros((721, 6))
    q[:, 2] = np.linspace(MODEL.lower_rad[2], MODEL.upper_rad[2], 721)
    F = own_link_frames(q)
    r = np.linalg.norm(F[:, 5, :3, 3] - F[:, 2, :3, 3], axis=1)   # wrist centre (frame 5) from the shoulder (frame 2)
    return F[0, 2, :3, 3], float(r.min()), float(r.max()), PROBE_LEN_M + DH_RM65_6F[5][2]


def admissible(P, N) -> tuple[np.ndarray, np.ndarray]:
    """Geometric admission, no solver: (in the reach shell, inside the approach cone)."""
    shoulder, rmin, rmax, off = reach_shell()
    w = P + off * N / np.linalg.norm(N, axis=1, keepdims=True)
    d = np.linalg.norm(w - shoulder, axis=1)
    cone = (N / np.linalg.norm(N, axis=1, keepdims=True))[:, 2] >= np.cos(np.radians(APPROACH_CONE_DEG)) - 1e-12
    return (d >= rmin) & (d <= rmax), cone


# ---- a search for solutions that knows no ugrt (nor vendor) IK ---------------------------

def own_ik(T_goal: np.ndarray, Q0: np.ndarray, iters: int = 120, lam: float = 0.02):
    """Damped least squares on the full probe pose, batched (own FK and Jacobian)."""
    q = np.array(Q0, float)
    for _ in range(iters):
        F = own_link_frames(q)
        T = own_tip(F)
        e = np.concatenate([T_goal[:, :3, 3] - T[:, :3, 3],
                            0.5 * np.sum(np.cross(T[:, :3, :3], T_goal[:, :3, :3], axis=1), axis=2)], axis=1)
        J = own_jacobian(F)
        JJt = J @ np.swapaxes(J, 1, 2) + lam ** 2 * np.eye(6)
        dq = np.einsum("bji,bj->bi", J, np.linalg.solve(JJt, e[..., None])[..., 0])
        q += dq * np.minimum(1.0, 0.4 / np.maximum(np.linalg.norm(dq, axis=1, keepdims=True), 1e-12))
    return q


def oracle(judge: IndependentJudge, P, N) -> list[dict]:
    """Per target: does a perpendicular pose exist that the judge passes on the true scene?"""
    rng = np.random.default_rng(12345)
    seeds = np.vstack([DEFAULT_HOME_RAD, rng.uniform(MODEL.lower_rad, MODEL.upper_rad, (ORACLE_SEEDS - 1, 6))])
    spins = np.linspace(0.0, 2 * np.pi, ORACLE_SPINS, endpoint=False)
    out = []
    for p, n in zip(P, N):
        z = -n / np.linalg.norm(n)
        x0 = np.cross([0.0, 1.0, 0.0], z) if abs(z[1]) < 0.9 else np.cross([1.0, 0.0, 0.0], z)
        x0 /= np.linalg.norm(x0)
        y0 = np.cross(z, x0)
        G = np.tile(np.eye(4), (len(spins), 1, 1))
        G[:, :3, 0] = np.cos(spins)[:, None] * x0 + np.sin(spins)[:, None] * y0
        G[:, :3, 1] = np.cross(z, G[:, :3, 0])
        G[:, :3, 2], G[:, :3, 3] = z, p
        Tg = np.repeat(G, len(seeds), axis=0)
        Q = own_ik(Tg, np.tile(seeds, (len(spins), 1)))
        Q[:, :5] = (Q[:, :5] + np.pi) % (2 * np.pi) - np.pi                 # joints 1-5: one turn
        Q[:, 5] = np.where(Q[:, 5] > MODEL.upper_rad[5], Q[:, 5] - 2 * np.pi, Q[:, 5])
        Q[:, 5] = np.where(Q[:, 5] < MODEL.lower_rad[5], Q[:, 5] + 2 * np.pi, Q[:, 5])
        T = own_tip(own_link_frames(Q))
        good = ((np.linalg.norm(T[:, :3, 3] - p, axis=1) <= POS_TOL_M)
                & (T[:, :3, 2] @ z >= np.cos(np.radians(AXIS_TOL_DEG)))
                & np.all((Q >= MODEL.lower_rad) & (Q <= MODEL.upper_rad), axis=1))
        cands = Q[good]
        keep: list[np.ndarray] = []
        for q in cands:                                                     # distinct ones (5 deg)
            if all(np.max(np.abs(q - k)) > np.radians(5) for k in keep):
                keep.append(q)
        margin = [float(np.degrees(np.min(np.minimum(q - MODEL.lower_rad, MODEL.upper_rad - q)))) for q in keep]
        order = sorted(range(len(keep)), key=lambda i: -margin[i])
        res = {"poses": len(keep), "feasible": False, "feasible_in_margins": False}
        for i in order[:ORACLE_MAX_JUDGED]:     # widest joint margin first: the first pass settles both flags
            if np.min(judge.clearances(keep[i])) >= judge.margin_m:
                res.update(feasible=True, feasible_in_margins=margin[i] >= 3.0, q=keep[i])
                break
        out.append(res)
    return out


# ---- the baselines ----------------------------------------------------------------------

def vendor_solver():
    try:
        from Robotic_Arm import rm_robot_interface as rm
    except ImportError:
        return None
    algo = rm.Algo(rm.rm_robot_arm_model_e.RM_MODEL_RM_65_E, rm.rm_force_type_e.RM_MODEL_RM_SF_E)
    T_home = fk(MODEL, DEFAULT_HOME_RAD, TOOL)
    T_pf = np.linalg.inv(TOOL)

    def solve(p, n):
        z = -n / np.linalg.norm(n)
        x = T_home[:3, 0] - (T_home[:3, 0] @ z) * z
        x = x / np.linalg.norm(x) if np.linalg.norm(x) > 1e-6 else probe_frame(z, np.zeros(1))[0][:, 0]
        T = np.eye(4)
        T[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
        T[:3, 3] = p
        params = rm.rm_inverse_kinematics_params_t(list(np.degrees(DEFAULT_HOME_RAD)),
                                                   list(T_to_pose6(T @ T_pf)), 1)
        ret, q = algo.rm_algo_inverse_kinematics(params)
        return (np.radians(np.asarray(q, dtype=float)) if ret == 0 else None)
    return solve


def ikpy_solver():
    try:
        from ikpy.chain import Chain
        from ikpy.link import OriginLink, URDFLink
    except ImportError:
        return None
    import warnings
    links = [OriginLink()]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for i, r in enumerate(MODEL.dh):
            # Rx(alpha) Tx(a) Rz(theta + offset) Tz(d) = [Tx(a) Rx(alpha) Rz(offset) Tz(d)] Rz(theta)
            R = rot_x(r.alpha_prev_rad) @ rot_z(r.offset_rad)
            links.append(URDFLink(f"j{i + 1}", origin_translation=np.array([r.a_prev_m, 0, 0]) + R @ [0, 0, r.d_m],
                                  origin_orientation=Rotation.from_matrix(R).as_euler("xyz"), rotation=[0, 0, 1],
                                  bounds=(MODEL.lower_rad[i], MODEL.upper_rad[i])))
    links.append(URDFLink("probe", origin_translation=TOOL[:3, 3], origin_orientation=[0, 0, 0], joint_type="fixed"))
    chain = Chain(links, active_links_mask=[False] + [True] * 6 + [False])
    q_chk = MODEL.random_configurations(3, np.random.default_rng(0))
    for q in q_chk:   # the chain is the arm, exactly (against the judge's own FK)
        assert np.abs(chain.forward_kinematics([0, *q, 0]) - own_tip(own_link_frames(q))[0]).max() < 1e-9
    init = [0.0, *DEFAULT_HOME_RAD, 0.0]

    def solve(p, n):
        sol = chain.inverse_kinematics(p, -n, orientation_mode="Z", initial_position=init)
        return np.asarray(sol[1:7], dtype=float)
    return solve


# ---- scoring ----------------------------------------------------------------------------

def summarize(rows: list[dict], times: list[float]) -> dict:
    n = len(rows)
    ret = [r for r in rows if r["returned"]]
    ok = [r for r in rows if r.get("ok")]
    pose = [r for r in rows if r.get("pose_ok")]
    skin = [r for r in pose if "skin_m" in r]

    def stat(key, f, rs, g=lambda v: v):
        v = [g(r[key]) for r in rs]
        return float(f(v)) if v else float("nan")
    t = np.asarray(times)
    return {"n": n, "success": len(ok) / n if n else float("nan"), "pose_ok": len(pose) / n if n else float("nan"),
            "returned": len(ret) / n if n else float("nan"),
            "pos_err_max_mm": stat("pos_m", np.max, pose) * 1e3, "pos_err_median_mm": stat("pos_m", np.median, pose) * 1e3,
            "axis_err_max_deg": stat("axis_deg", np.max, pose), "axis_err_median_deg": stat("axis_deg", np.median, pose),
            "clearance_min_mm": stat("clearance_m", np.min, pose) * 1e3,
            "collisions": sum(1 for r in pose if r["clearance_m"] < 0.02),
            "collisions_with_couch": sum(1 for r in pose if r["clearance_m"] < 0.02 and r["nearest_surface"] == "couch"),
            "clearance_ugrt_code_min_mm": stat("clearance_ugrt_code_m", np.min, pose) * 1e3,
            "true_skin_err_median_mm": stat("skin_m", np.median, skin, abs) * 1e3,
            "true_skin_err_max_mm": stat("skin_m", np.max, skin, abs) * 1e3,
            "true_axis_err_median_deg": stat("true_axis_deg", np.median, skin),
            "true_axis_err_max_deg": stat("true_axis_deg", np.max, skin),
            "time_median_ms": float(np.median(t) * 1e3) if len(t) else float("nan"),
            "time_p95_ms": float(np.percentile(t, 95) * 1e3) if len(t) else float("nan")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", default=bool(os.environ.get("UGRT_BENCH_QUICK")))
    ap.add_argument("--phantom", help="an existing make_phantom output folder")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--per-region", type=int, default=None)
    args = ap.parse_args()
    per_region = args.per_region or (15 if args.quick else 125)
    rng = np.random.default_rng(args.seed)
    t_start = time.perf_counter()
    fk_note = check_own_fk()
    print(fk_note, flush=True)
    pdir = phantom_dir(args.phantom, args.seed)
    tdir = pdir / "truth"
    print("localising the session (calibration + registration: the scan a user has) ...", flush=True)
    t0 = time.perf_counter()
    loc = localise(pdir / "session")
    t_loc = time.perf_counter() - t0
    cloud = np.asarray(loc.registration.scene_points_base(), float)
    # the planner's scene: the registered scan and the couch, as robot/planner.py builds it from plan_scene's points
    scene = Scene.from_points(cloud, source="registered scan and couch (scene_points_base)")
    cm = load_collision_model()
    cands = region_targets(loc, rng, 10 * per_region)
    print("loading the true scene (scoring only) ...", flush=True)
    judge = IndependentJudge(tdir / "body_base.ply")
    scene_true = load_scene(tdir / "body_base.ply")      # for ugrt's own clearance code, labelled as such
    vendor, ikpy = vendor_solver(), ikpy_solver()
    solvers = {"ugrt": None, "vendor": vendor, "ikpy": ikpy}
    rows = {k: [] for k in solvers}
    times = {k: [] for k in solvers}
    cpu = {k: [] for k in solvers}
    regions = {}
    ik = ProbeIK(MODEL, TOOL, cm, scene, IKConfig())
    t_oracle = 0.0
    for r, (P, Nn) in cands.items():
        reach, cone = admissible(P, Nn)
        keep = np.nonzero(reach & cone)[0][:per_region]
        chosen = list(zip(P[keep], Nn[keep]))
        t0 = time.perf_counter()
        orc = oracle(judge, P[keep], Nn[keep])
        t_oracle += time.perf_counter() - t0
        regions[r] = {"targets": len(chosen), "candidates": len(P), "outside_reach_shell": int((~reach).sum()),
                      "outside_approach_cone": int((~cone).sum()),
                      "known_feasible": sum(o["feasible"] for o in orc),
                      "known_feasible_in_ugrt_margins": sum(o["feasible_in_margins"] for o in orc)}
        print(f"region {r}: {len(chosen)} targets of {len(P)} candidates ({int((~(reach & cone)).sum())} outside "
              f"reach or cone); {regions[r]['known_feasible']} known feasible", flush=True)
        if not chosen:
            continue
        ik.solve(*chosen[0], DEFAULT_HOME_RAD)      # warm the caches (BVH, casadi) before timing
        for (p, n), o in zip(chosen, orc):
            c0 = time.process_time()
            res = ik.solve(p, n, DEFAULT_HOME_RAD)
            cpu["ugrt"].append(time.process_time() - c0)
            times["ugrt"].append(res.time_s)
            q = res.q if res.success else None
            jr = judge(q, p, n)
            if q is not None:
                jr["clearance_ugrt_code_m"] = judge_ugrt_code(scene_true, cm, q)
            jr.update(region=r, claimed=res.success, known_feasible=o["feasible"],
                      known_feasible_in_margins=o["feasible_in_margins"], method=res.method,
                      message=res.message, target_m=p.tolist(), normal=n.tolist())
            rows["ugrt"].append(jr)
            for name in ("vendor", "ikpy"):
                f = solvers[name]
                if f is None:
                    continue
                t0, c0 = time.perf_counter(), time.process_time()
                try:
                    q = f(p, n)
                except Exception:
                    q = None
                times[name].append(time.perf_counter() - t0)
                cpu[name].append(time.process_time() - c0)
                jr = judge(q, p, n)
                if jr["returned"]:
                    jr["clearance_ugrt_code_m"] = judge_ugrt_code(scene_true, cm, q)
                jr.update(region=r, known_feasible=o["feasible"])
                rows[name].append(jr)
    summary = {k: summarize(rows[k], times[k]) for k in solvers if rows[k]}
    u_rows = rows["ugrt"]            # every solver's rows are in this target order
    for k in summary:
        summary[k]["cpu_median_ms"] = float(np.median(cpu[k]) * 1e3)
        summary[k]["cpu_p95_ms"] = float(np.percentile(cpu[k], 95) * 1e3)
        feas = [x for x in rows[k] if x["known_feasible"]]
        summary[k]["success_on_known_feasible"] = (sum(1 for x in feas if x.get("ok")) / len(feas)) if feas else float("nan")
        feas = [x for x, y in zip(rows[k], u_rows) if y["known_feasible_in_margins"]]
        summary[k]["success_on_known_feasible_in_ugrt_margins"] = ((sum(1 for x in feas if x.get("ok")) / len(feas))
                                                                   if feas else float("nan"))
    per_region = {k: {r: summarize([x for x in rows[k] if x["region"] == r],
                                   [t for x, t in zip(rows[k], times[k]) if x["region"] == r])["success"]
                      for r in regions} for k in summary}
    u = rows["ugrt"]
    false_claims = sum(1 for x in u if x["claimed"] and not x.get("ok"))
    # the judge's two clearance codes on the same answers (true mesh): independent vs ugrt's own
    both = [x for k in summary for x in rows[k] if x.get("returned") and "clearance_ugrt_code_m" in x]
    # compared where neither is a penetration (depth conventions differ: ugrt's is the deepest axis
    # point's, ours -radius for an axis crossing the surface) and at least one is exact (< 30 mm)
    close = [x for x in both if 0.0 <= min(x["clearance_m"], x["clearance_ugrt_code_m"]) < 0.03]
    verdicts = sum(1 for x in both if (x["clearance_m"] >= judge.margin_m) != (x["clearance_ugrt_code_m"] >= judge.margin_m))
    # targets (rows are in target order for every solver) that some solver's judged answer proves feasible
    missed = {i for k in summary for i, x in enumerate(rows[k]) if x.get("ok") and not x["known_feasible"]}
    n_t = len(u)
    result = {"bench": "ik", "quick": args.quick, "phantom": str(pdir), "seed": args.seed,
              "targets": {"pos_tol_mm": POS_TOL_M * 1e3, "axis_tol_deg": AXIS_TOL_DEG, "clearance_mm": judge.margin_m * 1e3,
                          "selection": f"CT skin points within {REGION_RADIUS_M * 1e3:.0f} mm of the localised markers, "
                                       f"wrist centre in the reach shell, axis within {APPROACH_CONE_DEG:g} deg of down; "
                                       "no solver consulted"},
              "planner_scene": {"source": "registration.scene_points_base() (the scan and couch `ugrt localize` plans against)",
                                "points": int(len(cloud)), "couch_points": int(len(loc.registration.couch_cloud_base)),
                                "registration_fitness": float(loc.registration.fitness),
                                "registration_rmse_mm": float(loc.registration.rmse_m * 1e3), "localize_s": t_loc},
              "judge": {"fk": fk_note, "capsules": str(SPEC_FILE), "scene": "truth/body_base.ply (skin + couch), exact "
                        "segment-triangle distances, ray-parity inside test",
                        "compared_with_ugrt_code": {"answers": len(both), "verdict_disagreements": verdicts,
                                                    "max_abs_diff_mm_0_to_30mm": (max(abs(x["clearance_m"] - x["clearance_ugrt_code_m"])
                                                                                       for x in close) * 1e3) if close else None}},
              "regions": regions, "summary": summary, "success_by_region": per_region,
              "known_feasible": {"targets": sum(1 for x in u if x["known_feasible"]), "of": n_t,
                                 "in_ugrt_margins": sum(1 for x in u if x["known_feasible_in_margins"]),
                                 "solved_by_a_solver_but_missed_by_the_search": len(missed),
                                 "search_s": t_oracle},
              "ugrt_false_claims": false_claims,
              "ugrt_false_claim_details": [{k: x.get(k) for k in ("region", "target_m", "normal", "method", "pos_m", "axis_deg",
                                                                  "clearance_m", "nearest", "nearest_surface",
                                                                  "clearance_ugrt_code_m")}
                                           for x in u if x["claimed"] and not x.get("ok")],
              "ugrt_refusals": [{k: x.get(k) for k in ("region", "target_m", "known_feasible", "known_feasible_in_margins",
                                                       "message")} for x in u if not x["claimed"]],
              "ugrt_refused_known_feasible": sum(1 for x in u if not x["claimed"] and x["known_feasible"]),
              "ugrt_refused_known_feasible_in_margins": sum(1 for x in u if not x["claimed"] and x["known_feasible_in_margins"]),
              "wall_s": time.perf_counter() - t_start, "load_average": list(os.getloadavg()),
              "note": "timing on a shared 2-core machine: noisy; success judged by one independent check "
                      "(own FK, capsule spec, exact distances to the TRUE mesh); ugrt plans against the registered scan"}
    out = atomic_write_json(ROOT / "results" / "ik.json", result)
    print()
    print(f"{'solver':8s} {'n':>4s} {'success':>8s} {'pose ok':>8s} {'pos max mm':>10s} {'axis max':>9s} "
          f"{'clr min mm':>10s} {'collide':>7s} {'t med ms':>8s} {'t p95 ms':>8s} {'cpu med':>7s} {'cpu p95':>7s}")
    for k, s in summary.items():
        print(f"{k:8s} {s['n']:4d} {s['success'] * 100:7.1f}% {s['pose_ok'] * 100:7.1f}% {s['pos_err_max_mm']:10.4f} "
              f"{s['axis_err_max_deg']:9.3f} {s['clearance_min_mm']:10.1f} {s['collisions']:7d} "
              f"{s['time_median_ms']:8.1f} {s['time_p95_ms']:8.1f} {s['cpu_median_ms']:7.1f} {s['cpu_p95_ms']:7.1f}")
    print("success by region:", {k: {r: f"{v * 100:.1f}%" for r, v in d.items()} for k, d in per_region.items()})
    kf = result["known_feasible"]
    print(f"known feasible (own search, judged on the true scene): {kf['targets']} of {n_t} targets "
          f"({kf['in_ugrt_margins']} with a pose inside ugrt's 3 deg joint margins); success there:",
          {k: f"{s['success_on_known_feasible'] * 100:.1f}%" for k, s in summary.items()})
    print(f"  on the {kf['in_ugrt_margins']} with a pose inside ugrt's margins:",
          {k: f"{s['success_on_known_feasible_in_ugrt_margins'] * 100:.1f}%" for k, s in summary.items()})
    if missed:
        print(f"  targets the search missed but a solver's answer passes the judge on: {len(missed)} (the search is incomplete)")
    print(f"ugrt answers claimed ok (planned on the scan) but failing the independent check on the true scene: {false_claims}; "
          f"ugrt refusals of known-feasible targets: {result['ugrt_refused_known_feasible']} "
          f"({result['ugrt_refused_known_feasible_in_margins']} feasible inside its margins)")
    print("tip against the TRUE skin (registration error, same targets for all): median |d| mm / axis deg:",
          {k: f"{s['true_skin_err_median_mm']:.2f} / {s['true_axis_err_median_deg']:.2f}" for k, s in summary.items()})
    jc = result["judge"]["compared_with_ugrt_code"]
    print(f"independent judge vs ugrt's own clearance code on the true mesh: {jc['verdict_disagreements']} verdict "
          f"disagreements in {jc['answers']} answers; largest difference where both are 0-30 mm: "
          + (f"{jc['max_abs_diff_mm_0_to_30mm']:.4f} mm" if jc["max_abs_diff_mm_0_to_30mm"] is not None else "n/a"))
    print(f"wrote {out} ({result['wall_s']:.0f} s; load average {os.getloadavg()[0]:.1f} on "
          f"{os.cpu_count()} cores: wall-clock times are inflated, CPU times less so)")


if __name__ == "__main__":
    main()
