"""CT surface <-> camera surface: a global coarse step that cannot flip the torso, then robust ICP.

Source is the scan (base frame, a partial view of the top of the body); target is the CT skin
(full surface), so the scan is a subset of the target and point-to-plane ICP fits it without
overlap trimming. The estimate is T_ct_base; callers get T_base_ct.

Coarse (default "setup"): the set-up start re-centred over the scan, then yaw multistarts about
the vertical (+-30, +-60 deg) refined by coarse ICP; the best-scoring candidate wins. Option
"fpfh" adds FPFH + RANSAC whose rotation is bounded relative to the start (the torso is close to
symmetric under 180 deg turns: an unbounded RANSAC, the paper's choice, can land there). A
result that turned more than `max_rotation_from_start_deg` from the start, or whose CT anterior
does not face up, is a flip and is reported as failed, as is low fitness, high RMSE or low overlap.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import open3d as o3d

o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
from scipy.spatial import cKDTree

from ..robot.errors import NotConvergedError
from ..robot.transforms import inv_T, make_T, rotation_angle
from .ct_surface import ANTERIOR_CT, CTModel
from .filters import to_o3d

reg = o3d.pipelines.registration


@dataclass
class AlignConfig:
    coarse: str = "setup"                # "setup" (re-centred set-up + yaw multistart) or "fpfh" (+ bounded RANSAC)
    voxel_m: float = 0.008               # FPFH / coarse sampling
    fpfh_radius_m: float = 0.04
    ransac_max_rotation_deg: float = 60.0
    ransac_iterations: int = 3000
    multistart_yaw_deg: tuple[float, ...] = (0.0, -30.0, 30.0, -60.0, 60.0)
    icp_schedule_m: tuple[float, ...] = (0.04, 0.015, 0.006, 0.003)
    icp_iterations: int = 15
    huber_m: float = 0.0015              # robust kernel width of the fine ICP
    fine_voxel_m: float = 0.004
    inlier_m: float = 0.003              # fitness / rmse threshold
    overlap_m: float = 0.005
    up_base: tuple[float, float, float] = (0.0, 0.0, 1.0)
    max_rotation_from_start_deg: float = 75.0
    min_anterior_up_cos: float = 0.5     # CT anterior must point within 60 deg of up (supine)
    min_fitness: float = 0.85
    max_rmse_m: float = 0.0025
    min_overlap: float = 0.15
    point_to_point: bool = False         # the paper's plain ICP (baseline)
    flip_checks: bool = True
    seed: int = 0

    @classmethod
    def paper(cls) -> "AlignConfig":
        """The paper's alignment as a user would reproduce it: unbounded FPFH + RANSAC, then plain ICP."""
        return cls(coarse="fpfh", voxel_m=0.005, fpfh_radius_m=0.025, ransac_iterations=100000, fine_voxel_m=0.0025,
                   ransac_max_rotation_deg=180.0, multistart_yaw_deg=(0.0,), point_to_point=True,
                   icp_schedule_m=(0.02, 0.01, 0.005, 0.003), huber_m=0.0, flip_checks=False)


@dataclass
class AlignResult:
    T_base_ct: np.ndarray
    fitness: float
    rmse_m: float
    overlap: float
    converged: bool
    failure: str = ""                    # why it failed ("" when it did not)
    T_base_ct_coarse: np.ndarray | None = None
    timing_s: dict[str, float] = field(default_factory=dict)

    def raise_if_failed(self) -> "AlignResult":
        if not self.converged:
            raise NotConvergedError(f"CT-to-surface registration failed: {self.failure}")
        return self


def _fpfh(pc: o3d.geometry.PointCloud, radius: float) -> reg.Feature:
    return reg.compute_fpfh_feature(pc, o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=100))


def _with_normals(points: np.ndarray, radius: float, normals: np.ndarray | None = None, towards=None) -> o3d.geometry.PointCloud:
    pc = to_o3d(points, normals)
    if normals is None:
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=30))
        if towards is not None:
            pc.orient_normals_towards_camera_location(np.asarray(towards, float))
    return pc


def _ct_clouds(ct: CTModel, cfg: AlignConfig) -> dict:
    """Down-sampled CT clouds, FPFH and KD-tree, cached on the model (a CT is registered many times)."""
    key = ("align", cfg.voxel_m, cfg.fpfh_radius_m)
    cache = ct.cache.get(key)
    if cache is None:
        full = to_o3d(ct.points_ct, ct.normals_ct)
        coarse = full.voxel_down_sample(cfg.voxel_m)
        cache = {"full": full, "coarse": coarse, "tree": cKDTree(ct.points_ct), "fpfh": None}
        ct.cache[key] = cache
    if cfg.coarse == "fpfh" and cache["fpfh"] is None:
        cache["fpfh"] = _fpfh(cache["coarse"], cfg.fpfh_radius_m)
    return cache


def prepare_ct(ct: CTModel, cfg: AlignConfig | None = None) -> None:
    """Compute (and cache on the model) the CT clouds and features alignment uses."""
    _ct_clouds(ct, cfg or AlignConfig())


def score(scan_base: np.ndarray, ct_tree: cKDTree, ct_normals: np.ndarray, ct_points: np.ndarray,
          T_ct_base: np.ndarray, inlier_m: float) -> tuple[float, float]:
    """(fitness, point-to-plane RMSE of inliers) of the scan mapped into the CT."""
    p = scan_base @ T_ct_base[:3, :3].T + T_ct_base[:3, 3]
    d, i = ct_tree.query(p, distance_upper_bound=inlier_m)
    ok = np.isfinite(d)
    if not ok.any():
        return 0.0, float("inf")
    r = np.einsum("ij,ij->i", p[ok] - ct_points[i[ok]], ct_normals[i[ok]])
    return float(ok.mean()), float(np.sqrt(np.mean(r ** 2)))


def icp(src: o3d.geometry.PointCloud, tgt: o3d.geometry.PointCloud, T_init: np.ndarray,
        schedule_m: tuple[float, ...], iterations: int, huber_m: float | None, point_to_point: bool = False) -> np.ndarray:
    """Coarse-to-fine point-to-plane ICP (target normals), Huber-weighted at the fine end."""
    T = T_init
    if point_to_point:
        for dist in schedule_m:
            T = reg.registration_icp(src, tgt, dist, T, reg.TransformationEstimationPointToPoint(),
                                     reg.ICPConvergenceCriteria(1e-7, 1e-7, iterations)).transformation
        return T
    for dist in schedule_m:
        kernel = reg.HuberLoss(k=max(huber_m, dist / 3)) if huber_m else None
        est = reg.TransformationEstimationPointToPlane(kernel) if kernel else reg.TransformationEstimationPointToPlane()
        T = reg.registration_icp(src, tgt, dist, T, est,
                                 reg.ICPConvergenceCriteria(1e-7, 1e-7, iterations)).transformation
    return T


def setup_start(scan_base: np.ndarray, ct: CTModel, head_base: np.ndarray, up_base: np.ndarray) -> np.ndarray:
    """T_base_ct of a supine patient: CT anterior along `up_base`, CT superior (+z LPS) along `head_base`.

    Translation puts the CT's anterior half over the scan: centroids matched horizontally, the
    highest skin heights matched vertically.
    """
    up = np.asarray(up_base, float) / np.linalg.norm(up_base)
    head = np.asarray(head_base, float) - (np.asarray(head_base, float) @ up) * up
    head /= np.linalg.norm(head)
    left = np.cross(head, up)  # LPS: x = y x z = (-up) x head = head x up
    R = np.column_stack([left, -up, head])  # columns: CT x, y, z in base
    ct_b = ct.points_ct @ R.T
    n_b = ct.normals_ct @ R.T
    top = ct_b[n_b @ up > 0.3]
    t_h = scan_base.mean(axis=0) - top.mean(axis=0)
    t_h -= (t_h @ up) * up
    dz = np.percentile(scan_base @ up, 98) - np.percentile(top @ up, 98)
    return make_T(R, t_h + dz * up)


def coarse_candidates(scan_base: np.ndarray, ct: CTModel, T_base_ct_start: np.ndarray, cfg: AlignConfig) -> list[np.ndarray]:
    """T_ct_base candidates: the start, yaw multistarts about up through the scan centroid, bounded RANSAC."""
    up = np.asarray(cfg.up_base, float)
    c = scan_base.mean(axis=0)
    # Re-centre the start: the CT's upward-facing skin over the scan (a set-up can be 10 cm off).
    R0 = T_base_ct_start[:3, :3]
    top = ct.points_ct[(ct.normals_ct @ R0.T) @ up > 0.3] @ R0.T + T_base_ct_start[:3, 3]
    if len(top) > 10:
        shift = c - top.mean(axis=0)
        shift -= (shift @ up) * up
        shift += (np.percentile(scan_base @ up, 98) - np.percentile(top @ up, 98)) * up
        T_base_ct_start = make_T(R0, T_base_ct_start[:3, 3] + shift)
    T_ct_base0 = inv_T(T_base_ct_start)
    cands = []
    for yaw in cfg.multistart_yaw_deg if cfg.coarse == "setup" or cfg.ransac_max_rotation_deg < 180 else ():
        # Rotate the scan about the vertical through its centroid, then map with the start.
        Ry = _axis_angle(up, np.radians(yaw))
        cands.append(T_ct_base0 @ make_T(Ry, c - Ry @ c))
    if cfg.coarse == "fpfh":
        vs = cfg.voxel_m
        src = to_o3d(scan_base @ T_ct_base0[:3, :3].T + T_ct_base0[:3, 3]).voxel_down_sample(vs)
        src.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.5 * vs, max_nn=30))
        src.orient_normals_to_align_with_direction(T_ct_base0[:3, :3] @ up)
        cc = _ct_clouds(ct, cfg)
        o3d.utility.random.seed(cfg.seed)
        res = reg.registration_ransac_based_on_feature_matching(
            src, cc["coarse"], _fpfh(src, cfg.fpfh_radius_m), cc["fpfh"], True, 1.5 * vs,
            reg.TransformationEstimationPointToPoint(False), 3,
            [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(1.5 * vs),
             *([reg.CorrespondenceCheckerBasedOnSourceRotation(np.full((3, 1), np.radians(cfg.ransac_max_rotation_deg)))]
          if cfg.ransac_max_rotation_deg < 180 else [])],
            reg.RANSACConvergenceCriteria(cfg.ransac_iterations, 0.995))
        if res.fitness > 0:
            cands.append(res.transformation @ T_ct_base0)
    if not cands:
        cands.append(T_ct_base0)
    return cands


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def overlap_fraction(scan_base: np.ndarray, ct: CTModel, T_base_ct: np.ndarray, up_base: np.ndarray, dist_m: float) -> float:
    """Fraction of the CT skin facing up (what a camera above can see) that the scan covers."""
    p_b = ct.points_ct @ T_base_ct[:3, :3].T + T_base_ct[:3, 3]
    n_b = ct.normals_ct @ T_base_ct[:3, :3].T
    vis = n_b @ np.asarray(up_base, float) > 0.3
    if not vis.any():
        return 0.0
    d, _ = cKDTree(scan_base).query(p_b[vis], distance_upper_bound=dist_m)
    return float(np.isfinite(d).mean())


def align_ct_to_scan(scan_base: np.ndarray, ct: CTModel, T_base_ct_start: np.ndarray,
                     config: AlignConfig | None = None) -> AlignResult:
    """Register the CT skin to the stitched scan; failures come back with `converged=False` and a reason."""
    cfg = config or AlignConfig()
    t0 = time.perf_counter()
    up = np.asarray(cfg.up_base, float)
    scan = to_o3d(scan_base).voxel_down_sample(cfg.voxel_m)
    scan_pts = np.asarray(scan.points)
    cc = _ct_clouds(ct, cfg)
    tgt, tree = cc["full"], cc["tree"]
    cands = coarse_candidates(scan_base, ct, T_base_ct_start, cfg)
    t1 = time.perf_counter()
    # Every candidate gets the widest ICP stage; the two best go on (cheap pruning of multistarts).
    sched = cfg.icp_schedule_m[:-2]
    stage1 = []
    for T in cands:
        T = icp(scan, cc["coarse"], T, sched[:1], cfg.icp_iterations, None, cfg.point_to_point)
        fit, rmse = score(scan_pts, tree, ct.normals_ct, ct.points_ct, T, 4 * cfg.inlier_m)
        stage1.append(((round(fit, 2), -rmse), T))
    stage1.sort(key=lambda kv: kv[0], reverse=True)
    best, best_key = None, None
    for _, T in stage1[:2]:
        T = icp(scan, cc["coarse"], T, sched[1:], cfg.icp_iterations, None, cfg.point_to_point)
        fit, rmse = score(scan_pts, tree, ct.normals_ct, ct.points_ct, T, 2 * cfg.inlier_m)
        key = (round(fit, 2), -rmse)
        if best_key is None or key > best_key:
            best, best_key = T, key
    t2 = time.perf_counter()
    # Only the part of the scan inside the CT's S-I range can match (the CT ends, the camera does not).
    p_ct = scan_base @ best[:3, :3].T + best[:3, 3]
    z = ct.points_ct[:, 2]
    in_range = (p_ct[:, 2] >= z.min() + 0.005) & (p_ct[:, 2] <= z.max() - 0.005)
    if in_range.sum() > 100:
        scan_base = scan_base[in_range]
    fine = to_o3d(scan_base).voxel_down_sample(cfg.fine_voxel_m)
    T_ct_base = icp(fine, tgt, best, cfg.icp_schedule_m[-2:], cfg.icp_iterations, cfg.huber_m, cfg.point_to_point)
    t3 = time.perf_counter()
    fine_pts = np.asarray(fine.points)
    fitness, rmse = score(fine_pts, tree, ct.normals_ct, ct.points_ct, T_ct_base, cfg.inlier_m)
    T_base_ct = inv_T(T_ct_base)
    overlap = overlap_fraction(fine_pts, ct, T_base_ct, up, cfg.overlap_m)
    out = AlignResult(T_base_ct, fitness, rmse, overlap, True, T_base_ct_coarse=inv_T(best),
                      timing_s={"coarse": t1 - t0, "multistart_icp": t2 - t1, "fine_icp": t3 - t2})
    rot_from_start = float(np.degrees(rotation_angle(T_base_ct_start[:3, :3].T @ T_base_ct[:3, :3])))
    anterior_up = float((T_base_ct[:3, :3] @ ANTERIOR_CT) @ up)
    reasons = []
    if cfg.flip_checks and (rot_from_start > cfg.max_rotation_from_start_deg or anterior_up < cfg.min_anterior_up_cos):
        reasons.append(f"flipped solution (turned {rot_from_start:.0f} deg from the set-up start, "
                       f"CT anterior . up = {anterior_up:.2f})")
    if fitness < cfg.min_fitness:
        reasons.append(f"fitness {fitness:.2f} < {cfg.min_fitness} (scan points within {cfg.inlier_m * 1e3:.1f} mm of the CT skin)")
    if rmse > cfg.max_rmse_m:
        reasons.append(f"inlier RMSE {rmse * 1e3:.2f} mm > {cfg.max_rmse_m * 1e3:.2f} mm")
    if overlap < cfg.min_overlap:
        reasons.append(f"overlap {overlap:.2f} < {cfg.min_overlap} of the visible CT skin")
    if reasons:
        out.converged = False
        out.failure = "; ".join(reasons)
    return out
