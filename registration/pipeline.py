"""Session + calibration -> T_base_ct with covariance: the registration pipeline, stage by stage.

    views   -> burst fusion -> clouds (cam)          rgbd.py, filters.py
    clouds  -> kiss-icp stitching from FK (base)     stitching.py
    CT      -> skin surface, tumour, targets         ct_surface.py
    surface -> set-up start, bounded coarse, ICP     alignment.py
    surface factors + calibration prior -> GTSAM     joint.py
"""

from __future__ import annotations

import hashlib
import time
from concurrent.futures import BrokenExecutor, ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np
from scipy.spatial import cKDTree

from ..calib.result import Calibration
from ..calib.station_check import worst_failing
from ..datasets.io import FormatError
from ..datasets.session import CameraIntrinsics, Session
from ..robot.errors import DegenerateError, NotConvergedError, UgrtError
from ..robot.transforms import inv_T, pose_error
from .alignment import AlignConfig, AlignResult, align_multistart, overlap_fraction, prepare_ct, score, setup_start
from .ct_cache import cached_ct_model
from .ct_surface import CTModel, CTSurfaceConfig
from .filters import dbscan_largest, gaussian_depth, remove_couch, voxel_down
from .held import held_covariance
from .intrinsics_check import calibration_intrinsics
from .joint import (UNMEASURED_OFFSET_SIGMA_M, UNMEASURED_SCALE_SIGMA, DepthModel, DepthPrior, DepthRays,
                    JointConfig, JointSolution, ViewPoints, solve_joint)
from .normals import angle_deg, scan_normals_at
from .result import RegistrationRecord
from .rgbd import (DEFAULT_FUSION, DEFAULT_PIXEL_STRIDE, Cloud, DepthRangeError, FusedDepth, depth_grid, depth_to_cloud,
                   fuse_depth_files, fused_view_key)
from .stitching import StitchConfig, StitchResult, merge, stitch

Progress = Callable[[str], None]


@dataclass
class RegistrationConfig:
    fusion: str = DEFAULT_FUSION         # "weighted", "median" or "best" (the paper)
    gaussian_sigma_px: float = 0.0       # the paper's Gaussian filter (0: off; fusion already denoises)
    dbscan: bool = True                  # on the stitched body cloud (cheap: once)
    dbscan_per_view: bool = False        # the paper filters every view
    dbscan_eps_m: float = 0.008
    dbscan_backend: str = "scipy"        # "scipy" (ours) or "open3d" (the paper's tool): the same clusters
    view_voxel_m: float = 0.002
    pixel_stride: int = DEFAULT_PIXEL_STRIDE
    z_range_m: tuple[float, float] = (0.15, 0.9)    # the body is at 0.3-0.6 m; drops the floor
    workspace_lo_base: tuple[float, float, float] | None = None   # optional crop box in the base frame
    workspace_hi_base: tuple[float, float, float] | None = None
    up_base: tuple[float, float, float] = (0.0, 0.0, 1.0)
    remove_couch: bool = True
    couch_before_stitch: bool = True     # cut the couch from each view at its FK pose (the paper: after stitching)
    stitch: StitchConfig = field(default_factory=StitchConfig)
    ct: CTSurfaceConfig = field(default_factory=CTSurfaceConfig)
    align: AlignConfig = field(default_factory=AlignConfig)
    joint: JointConfig = field(default_factory=JointConfig)
    use_joint: bool = True
    T_base_ct_start: np.ndarray | None = None   # the set-up (e.g. from the couch position); else supine prior
    head_base: tuple[float, float, float] | None = None  # patient superior direction in base, if known
    max_joint_vs_icp_mm: float = 5.0
    raise_on_failure: bool = True
    ct_cache: bool = True                # the CTModel from the per-CT cache (ct_cache.py) when no ct_model is given
    ct_cache_dir: str | None = None      # None: $UGRT_CACHE_DIR or ~/.cache/ugrt/ct
    threads: int = 2                     # > 1: decode and fuse views, extract the CT, in worker threads (the GIL is released)
    colors: bool = False                 # decode each view's colour image and carry colours (for viewing only)

    @classmethod
    def paper(cls) -> "RegistrationConfig":
        """The paper's pipeline: best frame, Gaussian, DBSCAN, voxel, pairwise FPFH+ICP stitching, FPFH+ICP alignment."""
        return cls(fusion="best", gaussian_sigma_px=1.0, dbscan=True, dbscan_per_view=True, dbscan_backend="open3d",
                   view_voxel_m=0.003, couch_before_stitch=False, stitch=StitchConfig(method="fpfh"),
                   align=AlignConfig.paper(), use_joint=False)


@dataclass
class TargetNormal:
    """A skin target in the base frame with the scan's surface normal there and the CT's, and their angle."""

    name: str
    base_m: np.ndarray
    normal_base_scan: np.ndarray
    normal_base_ct: np.ndarray | None
    angle_deg: float


@dataclass
class RegistrationResult:
    T_base_ct: np.ndarray
    cov_T_base_ct: np.ndarray
    T_flange_cam: np.ndarray
    cov_T_flange_cam: np.ndarray | None
    fitness: float
    rmse_m: float
    overlap: float
    converged: bool
    timing_s: dict[str, float]
    body_cloud_base: np.ndarray
    ct_model: CTModel
    warnings: list[str] = field(default_factory=list)
    failure: str = ""
    T_base_ct_icp: np.ndarray | None = None       # the surface-only (ICP) answer, before the joint graph
    stitch_corrections: list[np.ndarray] = field(default_factory=list)
    joint: JointSolution | None = None
    cpu_s: dict[str, float] = field(default_factory=dict)
    target_normals: list[TargetNormal] = field(default_factory=list)
    cov_includes_depth: bool = False   # the depth correction's error is in cov_T_base_ct already
    couch_cloud_base: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))   # what the couch cut took

    def scene_points_base(self) -> np.ndarray:
        """The surface to plan the arm's moves against: the body and the couch the camera saw."""
        return np.vstack([self.body_cloud_base, self.couch_cloud_base])

    def to_record(self) -> RegistrationRecord:
        extra = {"n_body_points": int(len(self.body_cloud_base)), "cpu_s": self.cpu_s,
                 "stitch_corrections": [C for C in self.stitch_corrections],
                 # whether cov_T_base_ct holds the depth calibration's error (localisation adds it when not)
                 "cov_includes_depth": bool(self.cov_includes_depth)}
        extra["target_normals"] = [{"name": t.name, "base_m": t.base_m, "normal_base_scan": t.normal_base_scan,
                                    "normal_base_ct": t.normal_base_ct, "angle_deg": t.angle_deg}
                                   for t in self.target_normals]
        if self.joint is not None:
            extra["joint"] = {"rounds": self.joint.rounds, "n_points": self.joint.n_points,
                              "sigma_m": self.joint.sigma_m, "per_view_rmse_m": self.joint.per_view_rmse_m,
                              "depth_scale_offset": self.joint.depth_scale_offset,
                              # each view's arm reading against its surface (calib/station_check.py), by view index
                              "view_arm_test": _view_arm_rows(self.joint.view_checks, len(self.joint.per_view_rmse_m))}
        return RegistrationRecord(self.T_base_ct, self.cov_T_base_ct, self.T_flange_cam, self.fitness, self.rmse_m,
                                  self.overlap, self.converged, self.timing_s, self.cov_T_flange_cam,
                                  list(self.warnings), self.failure, extra)


COUCH_VOXEL_M = 0.005   # the couch in the planning scene: its clearances are checked at the IK's 1 cm voxels


class _Timer:
    """Wall time per stage (what a user waits) and CPU time (what the work costs on a busy machine)."""

    def __init__(self, progress: Progress | None):
        self.t: dict[str, float] = {}
        self.cpu: dict[str, float] = {}
        self.progress = progress
        self._t0 = time.perf_counter()
        self._c0 = time.process_time()
        self._name = ""

    def stage(self, name: str) -> None:
        now, cnow = time.perf_counter(), time.process_time()
        if self._name:
            self.t[self._name] = self.t.get(self._name, 0.0) + now - self._t0
            self.cpu[self._name] = self.cpu.get(self._name, 0.0) + cnow - self._c0
        self._name, self._t0, self._c0 = name, now, cnow
        if self.progress and name:
            self.progress(name)

    def done(self) -> dict[str, float]:
        self.stage("")
        self.t["total"] = float(sum(v for k, v in self.t.items() if k != "total"))
        self.cpu["total"] = float(sum(v for k, v in self.cpu.items() if k != "total"))
        return self.t


def _T_cam_grid(intr_all: CameraIntrinsics) -> np.ndarray:
    """The `cam` frame (the colour camera's optical frame: the one the calibration's T_flange_cam
    is of) from the frame of the pixel grid the depth image lives on. Aligned depth is on the colour
    grid, so its points are in `cam` already, whatever T_color_depth says; depth on its own grid is
    in the depth camera's frame, which T_color_depth maps into the colour camera's."""
    return np.eye(4) if intr_all.aligned else np.asarray(intr_all.T_color_depth, float)


def _view_files(session: Session, v) -> str:
    """A view's depth files for a message: the first, and how many more the burst holds."""
    first = session.path(v.frames[0].depth)
    return f"{first}" + (f" and {len(v.frames) - 1} more of its burst" if len(v.frames) > 1 else "")


def _in_view(session: Session, v, e: UgrtError) -> UgrtError:
    """The same error, saying which view (and files) it came from."""
    if isinstance(e, FormatError):   # it names its file already
        return FormatError(e.path, e.field, f"scan view {v.id}: {e.message}")
    hint = ""
    if isinstance(e, DepthRangeError):
        hint = (f"; are the depth images in units of {session.info.depth_units_m:g} m, as depth_units_m in "
                f"{session.root / 'session.json'} says?")
    return type(e)(f"scan view {v.id} ({_view_files(session, v)}): {e}{hint}")


def check_duplicate_views(session: Session) -> list[str]:
    """Views that are one another's copies would count as independent evidence and shrink the
    covariance: identical depth files (the same file listed twice, or the same bytes) are refused;
    the same reported arm pose with other images is warned about (the arm may not have moved)."""
    by_size: dict[int, list[tuple[int, Path]]] = {}
    for v in session.views:
        for f in v.frames:
            p = session.path(f.depth)
            if p.is_file():   # else the reader names it
                by_size.setdefault(p.stat().st_size, []).append((v.id, p))
    # Only files of equal size can be equal: hashing every depth image would cost the command
    # line a tenth of a second, and compressed PNGs of different views practically never collide.
    for group in by_size.values():
        if len({vid for vid, _ in group}) < 2:
            continue
        seen: dict[str, tuple[int, Path]] = {}
        for vid, p in group:
            other = seen.setdefault(hashlib.blake2b(p.read_bytes(), digest_size=16).hexdigest(), (vid, p))
            if other[0] != vid:
                raise DegenerateError(f"scan views {other[0]} and {vid} hold identical depth images ({other[1]} and "
                                      f"{p}): a copied view would count twice and shrink the covariance; "
                                      f"remove one from {session.root / 'scan' / 'views.jsonl'}")
    warnings = []
    for i, a in enumerate(session.views):
        for b in session.views[i + 1:]:
            same_joints = (a.joints_rad is None) == (b.joints_rad is None) and (
                a.joints_rad is None or np.array_equal(a.joints_rad, b.joints_rad))
            if same_joints and np.array_equal(a.T_base_flange, b.T_base_flange):
                warnings.append(f"scan views {a.id} and {b.id} report the identical arm pose but hold different "
                                "images: if the arm did not move between them they are one view's burst counted "
                                "twice, and the covariance is too small")
    return warnings


def view_clouds(session: Session, calibration: Calibration, cfg: RegistrationConfig,
                timer: _Timer | None = None, pool: ThreadPoolExecutor | None = None) -> list[Cloud]:
    """One back-projected cloud per scan view in the `cam` frame (not yet voxelised).

    `pool` decodes and fuses the next views while this thread back-projects the current one;
    views fused ahead (`prefetch_fused_views`) are taken as they are.
    """
    if not session.views:
        raise DegenerateError(f"{session.root}: the session has no scan views (scan/views.jsonl)")
    # Aligned depth lives on the colour grid; the `cam` frame is the colour optical frame.
    intr_all = calibration_intrinsics(calibration, session)
    intr = depth_grid(intr_all)
    T_cam_grid = _T_cam_grid(intr_all)
    k = max(1, int(cfg.pixel_stride))  # fuse only the pixels that will be used

    def fused(v) -> tuple[FusedDepth, np.ndarray | None]:
        # registration uses no colour: decoding it would be a tenth of the loading for nothing
        color = session.load_color(v.frames[0].color)[::k, ::k] if cfg.colors else None
        ahead = session.take(fused_view_key(v.id, cfg.fusion, k))
        try:
            try:
                f = ahead.result() if ahead is not None else None
            except BrokenExecutor:   # the helper process died: fuse here
                f = None
            if f is None:
                f = fuse_depth_files([session.path(fr.depth) for fr in v.frames], session.info.depth_units_m,
                                     cfg.fusion, k, intr.fx * k, (intr.width, intr.height))
        except (DegenerateError, FormatError) as e:
            raise _in_view(session, v, e) from None
        return f, color

    pending = [pool.submit(fused, v) for v in session.views] if pool is not None else None
    out = []
    for n, v in enumerate(session.views):
        if timer:
            timer.stage("fuse")
        f, color = pending[n].result() if pending is not None else fused(v)
        if pending is not None:
            pending[n] = None
        if timer:
            timer.stage("filter")
        d = f.depth_m
        if cfg.gaussian_sigma_px > 0:
            d = gaussian_depth(d, cfg.gaussian_sigma_px)
        try:
            c = depth_to_cloud(d, intr, color, calibration.depth_scale, calibration.depth_offset_m, cfg.z_range_m,
                               stride=k, sampled=True, image_size=f.image_size)
        except DegenerateError as e:
            raise _in_view(session, v, e) from None
        if not np.allclose(T_cam_grid, np.eye(4)):
            c = Cloud(c.points @ T_cam_grid[:3, :3].T + T_cam_grid[:3, 3], c.colors)
        out.append(c)
    return out


def thin_view(c: Cloud, cfg: RegistrationConfig) -> Cloud:
    """A view's voxel down-sampling, and the paper's per-view DBSCAN when asked."""
    if cfg.view_voxel_m > 0:
        c = voxel_down(c, cfg.view_voxel_m)
    if cfg.dbscan_per_view and len(c) > 50:
        c = dbscan_largest(c, cfg.dbscan_eps_m, 8, backend=cfg.dbscan_backend)
    return c


def couch_plane(clouds_cam: list[Cloud], T_base_cams: list[np.ndarray], up: np.ndarray,
                sample_every: int = 8) -> np.ndarray | None:
    """The couch top in the base frame, from every view at its forward-kinematics pose.

    The couch is a large share of what the camera sees (a third of each view's points on the
    phantom), so it is found once on a thin sample and cut from each view before the views are
    voxelised and stitched. FK is good to about a millimetre, inside the cut's margin.
    """
    pts = np.vstack([c.points[::sample_every] @ T[:3, :3].T + T[:3, 3] for c, T in zip(clouds_cam, T_base_cams)])
    return remove_couch(Cloud(pts), up)[1]


def _ct_model(session: Session, cfg: RegistrationConfig, warnings: list[str]) -> CTModel:
    found = cached_ct_model(session.ct.volume, session.ct.labels, session.ct.labels_names, session.ct.targets, cfg.ct,
                            cache_dir=cfg.ct_cache_dir, use_cache=cfg.ct_cache)
    if found.warning:
        warnings.append(found.warning)
    prepare_ct(found.model, cfg.align)
    return found.model


def _kept(c: Cloud, T_base_cam: np.ndarray, plane: np.ndarray | None, lo, hi, margin: float) -> np.ndarray:
    """Which points lie more than `margin` above the couch plane and inside the workspace box."""
    p = c.points @ T_base_cam[:3, :3].T + T_base_cam[:3, 3]
    keep = np.ones(len(p), bool)
    if plane is not None:
        keep &= p @ plane[:3] + plane[3] > margin
    if lo is not None:
        keep &= np.all(p >= np.asarray(lo), axis=1)
    if hi is not None:
        keep &= np.all(p <= np.asarray(hi), axis=1)
    return keep


def couch_views(clouds: list[Cloud], T_base_cams: list[np.ndarray], plane: np.ndarray | None, lo, hi,
                margin: float, stride: int = 4) -> list[np.ndarray]:
    """What the couch cut takes from each view (the couch top and what lies below it, inside the
    workspace box), in the view's own frame: no part of the registration, but an obstacle the arm
    must clear, so the planning scene keeps it (`couch_points`). Every `stride`-th point: the views
    sample the couch far more densely than its voxels."""
    if plane is None:
        return [np.zeros((0, 3)) for _ in clouds]
    out = []
    for c, T in zip(clouds, T_base_cams):
        p_cam = c.points[::stride]
        p = p_cam @ T[:3, :3].T + T[:3, 3]
        below = p @ plane[:3] + plane[3] <= margin
        out.append(p_cam[below & _kept(Cloud(p), np.eye(4), None, lo, hi, 0.0)])
    return out


def couch_points(views: list[np.ndarray], T_base_cams: list[np.ndarray], voxel_m: float = COUCH_VOXEL_M) -> np.ndarray:
    """The couch views' points in the base frame, one per voxel."""
    pts = [p @ T[:3, :3].T + T[:3, 3] for p, T in zip(views, T_base_cams)]
    pts = np.vstack(pts) if pts else np.zeros((0, 3))
    return voxel_down(Cloud(pts), voxel_m).points if len(pts) else pts


def _cut(c: Cloud, T_base_cam: np.ndarray, plane: np.ndarray | None, lo, hi, margin: float) -> Cloud:
    return c.select(_kept(c, T_base_cam, plane, lo, hi, margin))


def register_session(session: Session, calibration: Calibration, config: RegistrationConfig | None = None,
                     progress: Progress | None = None, ct_model: CTModel | None = None,
                     graph=None) -> RegistrationResult:
    """Register the session's planning CT to its RGBD scan; `graph` may be a joint CalibrationGraph."""
    cfg = config or RegistrationConfig()
    timer = _Timer(progress)
    check_calibration_mount(calibration, session)
    if session.ct is None:
        raise DegenerateError(f"{session.root}: the session has no ct/ folder")
    intrinsics = calibration_intrinsics(calibration, session)   # refused before any work, not after the CT surface
    up = np.asarray(cfg.up_base, float)
    warnings: list[str] = check_duplicate_views(session)
    partial = [v.id for v in session.views if v.partial]
    if partial:
        warnings.append(f"scan views {partial} were cut short when the capture was interrupted (\"partial\" in "
                        f"{session.root / 'scan' / 'views.jsonl'}): registered with the frames they hold; "
                        "`ugrt scan capture` with the same plan captures them again")
    if calibration.cov_T_flange_cam is None and graph is None and cfg.use_joint:
        sr, st = cfg.joint.default_cov_T_flange_cam
        warnings.append(f"{calibration.source} has no cov_T_flange_cam: the joint solve assumes a hand-eye "
                        f"uncertainty of {np.degrees(sr):.2g} deg / {st * 1e3:.2g} mm (1 sigma), so every covariance "
                        "of this result rests on that guess, not on a measured calibration")

    pool = ThreadPoolExecutor(max_workers=cfg.threads, thread_name_prefix="ugrt-reg") if cfg.threads > 1 else None
    try:
        # The CT surface does not depend on the scan: it is extracted while the views load.
        ct_job = pool.submit(_ct_model, session, cfg, warnings) if pool is not None and ct_model is None else None
        raw = view_clouds(session, calibration, cfg, timer, pool)
        timer.stage("ct_surface")
        if ct_model is not None:
            ct = ct_model
            prepare_ct(ct, cfg.align)  # CT features: once per CT (cached on the model), not per registration
        else:
            ct = ct_job.result() if ct_job is not None else _ct_model(session, cfg, warnings)
    finally:
        if pool is not None:
            pool.shutdown(wait=False, cancel_futures=True)
    # what the CT extraction had to assume (label names) or found doubtful (targets off the skin)
    warnings += [w for w in ct.warnings if w not in warnings]
    T_base_cams_fk = [v.T_base_flange @ calibration.T_flange_cam for v in session.views]
    body = _body_cloud(raw, T_base_cams_fk, cfg, timer, warnings)

    timer.stage("coarse")
    al = _pick_alignment(align_multistart(body.cloud.points, ct, _starts(body.cloud.points, ct, cfg), cfg.align))
    body = _crop_to_ct(body, ct, al.T_base_ct)
    est = _solve_with_covariance(session, calibration, cfg, ct, al, body, T_base_cams_fk, intrinsics, graph, timer,
                                 warnings)
    if not calibration.depth_measured:
        warnings.append(unmeasured_depth_warning(calibration, est))

    timer.stage("score")
    # Final quality on the cloud the final answer implies (FK views with the refined hand-eye).
    final_cloud, couch_base = body.cloud, body.couch_base
    if est.joint is not None:
        views = body.views
        T_base_cams = [F @ est.T_flange_cam for F in est.joint.T_base_flange_views]
        if not calibration.depth_measured:   # made with the identity the calibration left: re-made with the solved depth
            views = _with_solved_depth(body.views, est.joint, calibration, intrinsics)
            if body.couch_views is not None:
                couch = _with_solved_depth([Cloud(p) for p in body.couch_views], est.joint, calibration, intrinsics)
                couch_base = couch_points([c.points for c in couch], T_base_cams)
        final_cloud = merge(views, T_base_cams, cfg.stitch.output_voxel_m)
    fitness, rmse = score(final_cloud.points, prepare_ct(ct, cfg.align), ct.normals_ct, ct.points_ct,
                          inv_T(est.T_base_ct), cfg.align.inlier_m)
    overlap = overlap_fraction(final_cloud.points, ct, est.T_base_ct, up, cfg.align.overlap_m)
    if al.converged and est.joint is not None and not est.joint.converged:
        warnings.append("joint graph optimiser hit its iteration limit")
    timer.stage("normals")
    normals = target_normals(final_cloud.points, ct, est.T_base_ct, up)
    timing = timer.done()
    timing.update({f"align_{k}": v for k, v in al.timing_s.items()})
    res = RegistrationResult(
        T_base_ct=est.T_base_ct, cov_T_base_ct=est.cov_T_base_ct, T_flange_cam=est.T_flange_cam,
        cov_T_flange_cam=est.cov_T_flange_cam, fitness=fitness, rmse_m=rmse, overlap=overlap, converged=al.converged,
        timing_s=timing, body_cloud_base=final_cloud.points, ct_model=ct, warnings=warnings, failure=al.failure,
        T_base_ct_icp=al.T_base_ct, stitch_corrections=body.stitch.corrections, joint=est.joint,
        cpu_s=dict(timer.cpu), target_normals=normals, cov_includes_depth=est.cov_includes_depth,
        couch_cloud_base=couch_base)
    if not al.converged and cfg.raise_on_failure:
        raise NotConvergedError(f"registration of {session.root} failed: {al.failure}")
    return res


@dataclass
class _Body:
    """The stitched body surface, and each view's share of it."""

    cloud: Cloud                 # base frame; the couch, clutter and what lies outside the workspace cut
    views: list[Cloud]           # each view's points that merged into `cloud`, in its camera frame
    stitch: StitchResult
    couch_base: np.ndarray       # what the couch cut took: no part of the registration, an obstacle for the plan
    couch_views: list[np.ndarray] | None = None   # the same per view in its camera frame (cut before stitching)


def _body_cloud(raw: list[Cloud], T_base_cams_fk: list[np.ndarray], cfg: RegistrationConfig, timer: _Timer,
                warnings: list[str]) -> _Body:
    """The views without the couch, voxelised, stitched from forward kinematics, and the body's cluster."""
    timer.stage("filter")
    up = np.asarray(cfg.up_base, float)
    lo, hi = cfg.workspace_lo_base, cfg.workspace_hi_base
    plane, sources, couch, couch_cam = None, None, np.zeros((0, 3)), None
    if cfg.remove_couch and cfg.couch_before_stitch:
        plane = couch_plane(raw, T_base_cams_fk, up)
        couch_cam = couch_views(raw, T_base_cams_fk, plane, lo, hi, 0.002)
        couch = couch_points(couch_cam, T_base_cams_fk)
        # the couch stays in what kiss-icp registers: a large plane that holds each view's height and tilt
        sources = [c.points[::4] for c in raw]
        # half the final margin: the stitched poses differ from FK by a millimetre or so
        raw = [_cut(c, T, plane, lo, hi, 0.002) for c, T in zip(raw, T_base_cams_fk)]
    clouds = [thin_view(c, cfg) for c in raw]
    del raw   # the full-density views are not needed past here
    timer.stage("stitch")
    st = stitch(clouds, T_base_cams_fk, cfg.stitch, sources)
    warnings += st.warnings
    timer.stage("filter")
    body = st.cloud_base
    if cfg.remove_couch and not cfg.couch_before_stitch:
        # the plane is found on a coarse copy (it is big and flat) and cut from the full cloud
        _, plane = remove_couch(voxel_down(body, 0.006), up)
        couch = couch_points(couch_views([body], [np.eye(4)], plane, lo, hi, 0.004), [np.eye(4)])
    if cfg.remove_couch and plane is None:
        warnings.append("no couch plane found: kept every point")
    keep = _kept(body, np.eye(4), plane, lo, hi, 0.004)
    if cfg.dbscan and keep.sum() > 50:
        coarse = dbscan_largest(voxel_down(body.select(keep), 0.005), cfg.dbscan_eps_m, 5, backend=cfg.dbscan_backend)
        near = np.isfinite(cKDTree(coarse.points).query(body.points[keep], distance_upper_bound=0.006,
                                                        workers=max(1, cfg.threads))[0])
        keep[np.flatnonzero(keep)[~near]] = False
    body = body.select(keep)
    # a view keeps the points that merged into the kept body
    clouds = [c.select(keep[i] & _kept(c, T, plane, lo, hi, 0.004))
              for c, T, i in zip(clouds, st.T_base_cams, st.view_index)]
    if len(body) < 200:
        raise DegenerateError(f"only {len(body)} body points after filtering: is the body in view?")
    return _Body(body, clouds, st, couch, couch_cam)


def _pick_alignment(results: list[AlignResult]) -> AlignResult:
    """The best-fitting alignment of the set-up starts, failed as ambiguous when another pose fits about as well."""
    ranked = sorted(results, key=lambda r: (r.converged, round(r.fitness, 3), -r.rmse_m), reverse=True)
    best = ranked[0]
    for other in ranked[1:]:
        # A different pose that fits about as well: the surface cannot tell them apart.
        if other.converged and pose_error(other.T_base_ct, best.T_base_ct)[0] > np.radians(20) \
                and other.fitness > best.fitness - 0.01 and other.rmse_m < 1.15 * best.rmse_m:
            best.converged = False
            best.failure = ("ambiguous: two set-up orientations fit the surface equally well; "
                            "give the patient's head direction (head_base) or a set-up start")
    return best


def _crop_to_ct(body: _Body, ct: CTModel, T_base_ct: np.ndarray) -> _Body:
    """The camera sees more body than the CT's scan length: keep what lies within the CT's S-I range."""
    z_lo, z_hi = ct.points_ct[:, 2].min() + 0.005, ct.points_ct[:, 2].max() - 0.005
    T_ct_base = inv_T(T_base_ct)

    def in_ct(c: Cloud, T_base_cam: np.ndarray) -> Cloud:
        T_ct_cam = T_ct_base @ T_base_cam
        z = (c.points @ T_ct_cam[:3, :3].T + T_ct_cam[:3, 3])[:, 2]
        return c.select((z >= z_lo) & (z <= z_hi))

    return replace(body, cloud=in_ct(body.cloud, np.eye(4)),
                   views=[in_ct(c, T) for c, T in zip(body.views, body.stitch.T_base_cams)])


@dataclass
class _Estimate:
    """T_base_ct and the hand-eye, each with its covariance (NaN where the alignment failed)."""

    T_base_ct: np.ndarray
    cov_T_base_ct: np.ndarray
    T_flange_cam: np.ndarray
    cov_T_flange_cam: np.ndarray | None
    cov_includes_depth: bool = False   # the depth correction's error is in cov_T_base_ct
    joint: JointSolution | None = None


def _solve_with_covariance(session: Session, calibration: Calibration, cfg: RegistrationConfig, ct: CTModel,
                           al: AlignResult, body: _Body, T_base_cams_fk: list[np.ndarray],
                           intrinsics: CameraIntrinsics, graph, timer: _Timer, warnings: list[str]) -> _Estimate:
    """The joint graph's T_base_ct and hand-eye from the surface and the calibration; or (the paper's
    pipeline) the ICP answer with the calibration and the arm readings held, their errors passed on."""
    est = _Estimate(al.T_base_ct, np.full((6, 6), np.nan), calibration.T_flange_cam, calibration.cov_T_flange_cam)
    if not al.converged:
        return est
    dm = DepthModel(calibration.depth_scale, calibration.depth_offset_m, _T_cam_grid(intrinsics))
    views = [ViewPoints(c.points, v.T_base_flange, _view_flange_cov(session, v), dm)
             for c, v in zip(body.views, session.views)]
    flange_scale = float(calibration.noise.flange_sigma_scale or 1.0)
    if not cfg.use_joint:
        held = held_covariance(views, ct.points_ct, ct.normals_ct, al.T_base_ct, calibration.T_flange_cam,
                               calibration.cov_T_flange_cam, cfg.joint, flange_sigma_scale=flange_scale,
                               ct_tree=prepare_ct(ct, cfg.align), depth_prior=DepthPrior.from_calibration(calibration),
                               carried_by=_carried_by(body.stitch, T_base_cams_fk))
        return replace(est, cov_T_base_ct=held.cov_T_base_ct, cov_includes_depth=held.depth_included)
    timer.stage("joint")
    joint = solve_joint(views, ct.points_ct, ct.normals_ct, al.T_base_ct, calibration.T_flange_cam,
                        calibration.cov_T_flange_cam, cfg.joint, graph=graph, flange_sigma_scale=flange_scale,
                        ct_tree=prepare_ct(ct, cfg.align), depth_prior=DepthPrior.from_calibration(calibration))
    worst, others = worst_failing([replace(c, id=session.views[c.id].id) for c in joint.view_checks], "view")
    if worst is not None:
        warnings.append(f"view {worst.id}: its arm reading disagrees with the surface it saw by "
                        f"{worst.correction_deg:.3f} deg, {worst.correction_mm:.3f} mm (test {worst.statistic:.0f} > "
                        f"{worst.limit:.0f}){others}. Check that the arm had settled before the burst")
    dr, dt = pose_error(joint.T_base_ct, al.T_base_ct)
    if dt * 1e3 > cfg.max_joint_vs_icp_mm:
        warnings.append(f"joint solution moved {dt * 1e3:.1f} mm / {np.degrees(dr):.2f} deg from the ICP answer")
    return _Estimate(joint.T_base_ct, joint.cov_T_base_ct, joint.T_flange_cam, joint.cov_T_flange_cam,
                     joint.depth_in_graph, joint)


def _with_solved_depth(views: list[Cloud], joint: JointSolution, calibration: Calibration,
                       intrinsics: CameraIntrinsics) -> list[Cloud]:
    """The views' points re-made with the depth correction the joint graph solved: made with the
    identity a calibration without depth left, they would be scored, planned against and give
    normals up to a bias off (~4 mm at 0.4 m for 1 %)."""
    if joint.depth_scale_offset is None:
        return views
    dm = DepthModel(calibration.depth_scale, calibration.depth_offset_m, _T_cam_grid(intrinsics))
    so = np.asarray(joint.depth_scale_offset, float)
    return [Cloud(DepthRays.of(c.points, dm).points(c.points, so), c.colors, c.sigma_m) if len(c) else c for c in views]


def unmeasured_depth_warning(calibration: Calibration, est: _Estimate) -> str:
    """What a calibration without a depth correction left to the registration, and how to fix it."""
    said = (f"{calibration.source} measured no depth correction (\"depth\": null): the scan's depth was taken as "
            f"scale 1 +- {UNMEASURED_SCALE_SIGMA:.0%}, offset 0 +- {UNMEASURED_OFFSET_SIGMA_M * 1e3:g} mm "
            "(an out-of-box D435i, 1 sigma)")
    j = est.joint
    if j is not None and j.depth_in_graph:
        (s, o), C = j.depth_scale_offset, j.cov_depth
        said += (f"; the skin against the CT gave scale {s:.4f} +- {np.sqrt(C[0, 0]):.4f}, offset {o * 1e3:.2f} +- "
                 f"{np.sqrt(C[1, 1]) * 1e3:.2f} mm")
    if est.cov_includes_depth:
        said += ", and T_base_ct's covariance carries what is left of it"
    return said + (". Calibrate with depth images of the board (station depth PNGs, without --no-depth) to measure "
                   "the depth and narrow the covariance")


def check_calibration_mount(calibration: Calibration, session: Session) -> None:
    """The calibration must be of this set-up (its mount) and eye-in-hand, the only one registration solves."""
    sj = session.root / "session.json"
    if calibration.mount != session.info.mount:
        raise FormatError(calibration.source, "mount", f"{calibration.mount!r}, but {sj} says "
                          f"{session.info.mount!r}: the calibration is of another set-up")
    if calibration.T_flange_cam is None:
        raise DegenerateError(f"{calibration.source}: registration needs an eye-in-hand calibration (T_flange_cam); "
                              f"this one is {calibration.mount} (T_base_cam), as {sj} is")


def _carried_by(st: StitchResult, T_base_cams_fk: list[np.ndarray]) -> list[tuple[int, np.ndarray]]:
    """Which view's reading places each view, and the view's camera in that view's camera frame:
    the stitching's anchor places every view it aligned; a view it left at its FK pose (a
    correction refused) stands on its own reading."""
    a = st.anchor
    out = []
    for v, (T, T_fk) in enumerate(zip(st.T_base_cams, T_base_cams_fk)):
        aligned = a is not None and (v == a or not np.array_equal(T, T_fk))
        out.append((a, inv_T(st.T_base_cams[a]) @ T) if aligned else (v, np.eye(4)))
    return out


def _view_arm_rows(checks, n_views: int) -> list[dict]:
    """A row per view: its test, or null where its surface pins no direction of its pose beyond
    what the arm's reading already does (nothing to test it with)."""
    by_view = {c.id: c for c in checks}
    return [{"index": i, "statistic": by_view[i].statistic, "limit": by_view[i].limit, "dof": by_view[i].dof}
            if i in by_view else {"index": i, "statistic": None, "limit": None, "dof": 0}
            for i in range(n_views)] if checks else []


def _view_flange_cov(session: Session, view) -> np.ndarray | None:
    """The reported flange pose's prior from joint noise, as the calibration models its stations."""
    from ..calib.arm_noise import flange_prior_cov
    from ..robot.kinematics import MODELS

    model = MODELS.get(session.info.robot)
    if model is None or view.joints_rad is None:
        return None
    return flange_prior_cov(model, view.joints_rad, view.T_base_flange)


def target_normals(body_base: np.ndarray, ct: CTModel, T_base_ct: np.ndarray, up: np.ndarray) -> list[TargetNormal]:
    """Surface normal of the scan at each CT skin target (hybrid radius/KNN plane fit), and the angle to the CT's."""
    if not ct.targets or len(body_base) < 10:
        return []
    R = T_base_ct[:3, :3]
    p = np.array([R @ t.ct_m + T_base_ct[:3, 3] for t in ct.targets])
    n_ct = [None if t.normal_ct is None else R @ t.normal_ct for t in ct.targets]
    n_scan = scan_normals_at(body_base, p, np.array([up if n is None else n for n in n_ct]))
    return [TargetNormal(t.name, pb, ns, nc, float("nan") if nc is None else float(angle_deg(ns, nc)[0]))
            for t, pb, ns, nc in zip(ct.targets, p, n_scan, n_ct)]


def _starts(body_base: np.ndarray, ct: CTModel, cfg: RegistrationConfig) -> list[np.ndarray]:
    """Set-up starts: the given one; else the supine prior with the known head direction, or with
    each of four quarter turns about up when the head direction is not known."""
    if cfg.T_base_ct_start is not None:
        return [np.asarray(cfg.T_base_ct_start, float)]
    up = np.asarray(cfg.up_base, float)
    if cfg.head_base is not None:
        return [setup_start(body_base, ct, np.asarray(cfg.head_base, float), up)]
    # Unknown head direction (a torso can be about as wide as it is long): four quarter turns.
    c = body_base - body_base.mean(axis=0)
    c_h = c - np.outer(c @ up, up)
    w, V = np.linalg.eigh(c_h.T @ c_h)
    a = V[:, -1]
    b = np.cross(up, a)
    return [setup_start(body_base, ct, h, up) for h in (a, b, -a, -b)]
