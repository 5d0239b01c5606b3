"""CT <-> camera surface factors in the calibration's GTSAM graph: T_base_ct solved with T_flange_cam.

One vectorised `gtsam.CustomFactor` per scan view. For a camera point p (view v, flange pose
F_v), its CT surface correspondence q with outward normal n, X = T_base_ct, Y = T_flange_cam:

    p_ct = X^-1 F_v Y p          r = n . (p_ct - q)     (point-to-plane, metres)

Right perturbations X Exp([w, v]), Y Exp([w', v']) (GTSAM's Pose3 tangent [rot, trans]):
    dr/dX = [n x p_ct, -n]       dr/dY = [p x m, m],   m = R(X^-1 F_v Y)^T n  (n in camera axes)

The reported flange pose of each view is itself uncertain (encoder noise, the arm's
repeatability): with `refine_flange` each view gets its own flange pose G_v under a prior from
the calibration's flange noise, and F_v above becomes G_v, with
    dr/dG = [(Y p) x m_G, m_G],   m_G = R(X^-1 G_v)^T n.
Without it, the views' small pose errors have nowhere to go but the shared hand-eye, which then
drifts by a tenth of a millimetre along the optical axis and drags T_base_ct with it.

Correspondences are nearest CT surface points at the current estimate, re-made for a few
rounds (ICP inside the graph); each round replaces the views' factors in place. The covariance
of T_flange_cam from calibration.json enters as a prior; in a joint calibration session the
board reprojection factors already in the graph constrain it too.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np
from scipy.spatial import cKDTree

from ..calib import keys as K
from ..calib.arm_noise import FLANGE_SIGMA_M, FLANGE_SIGMA_RAD
from ..calib.graph import CalibrationGraph
from ..robot.errors import DegenerateError
from ..robot.transforms import inv_T


@dataclass
class JointConfig:
    rounds: int = 4                      # re-association rounds
    points_per_view: int = 600
    sample_voxel_m: float = 0.006        # spread the points over the view (neighbours are correlated)
    max_distance_m: float = 0.006        # correspondence gate (after the fine ICP the scan is within mm)
    sigma_m: float = 0.0007              # a-priori point-to-plane noise; re-estimated from residuals
    huber_k: float = 2.5                 # in sigmas, per row (Scalar reweighting)
    estimate_noise: bool = True
    # The residuals' spread misses the errors every view shares (depth scale, hand-eye): the floor
    # stands for them. At 0.02 mm the hard profile's 95 % ellipsoids held only 84 % of targets.
    sigma_floor_m: float = 2e-4
    max_iterations: int = 50
    # Residuals of neighbouring points are correlated (CT surface, smoothed depth): one independent
    # patch per `patch_m` square (the factors' sigma is widened by sqrt(points / patches)).
    patch_m: float = 0.02
    refine_flange: bool = True           # per-view flange poses under the repeatability prior
    flange_sigma_rad: float = FLANGE_SIGMA_RAD    # without joints: the RM65's repeatability, as calib's
    flange_sigma_m: float = FLANGE_SIGMA_M
    default_cov_T_flange_cam: tuple[float, float] = (np.deg2rad(0.1), 0.0005)  # rot (rad), trans (m) sigmas


@dataclass
class ViewPoints:
    points_cam: np.ndarray      # N x 3 (already filtered)
    T_base_flange: np.ndarray
    flange_cov6: np.ndarray | None = None   # prior of the reported flange pose (body tangent [rot, trans])


@dataclass
class JointSolution:
    T_base_ct: np.ndarray
    cov_T_base_ct: np.ndarray
    T_flange_cam: np.ndarray
    cov_T_flange_cam: np.ndarray
    rmse_m: float
    n_points: int
    sigma_m: float
    rounds: int
    converged: bool
    error_initial: float
    error_final: float
    per_view_rmse_m: list[float] = field(default_factory=list)
    T_base_flange_views: list[np.ndarray] = field(default_factory=list)   # refined (or as reported)


def surface_residual(X: np.ndarray, Y: np.ndarray, F: np.ndarray, p_cam: np.ndarray, q_ct: np.ndarray,
                     n_ct: np.ndarray, jac: bool = False):
    """Point-to-plane residuals (N,), and with `jac` the (N x 6) Jacobians wrt X and Y."""
    A = inv_T(X) @ F @ Y                   # T_ct_cam
    p_ct = p_cam @ A[:3, :3].T + A[:3, 3]
    r = np.einsum("ij,ij->i", n_ct, p_ct - q_ct)
    if not jac:
        return r
    JX = np.hstack([np.cross(n_ct, p_ct), -n_ct])
    m = n_ct @ A[:3, :3]                   # rows: A_R^T n
    JY = np.hstack([np.cross(p_cam, m), m])
    return r, JX, JY


def flange_jacobian(X: np.ndarray, Y: np.ndarray, F: np.ndarray, p_cam: np.ndarray, n_ct: np.ndarray) -> np.ndarray:
    """(N x 6) Jacobian of the point-to-plane residuals wrt a right perturbation of the flange pose F."""
    B = inv_T(X) @ F                       # T_ct_flange
    p_fl = p_cam @ Y[:3, :3].T + Y[:3, 3]
    m = n_ct @ B[:3, :3]
    return np.hstack([np.cross(p_fl, m), m])


def surface_factor(F: np.ndarray, p_cam: np.ndarray, q_ct: np.ndarray, n_ct: np.ndarray, sigma: float,
                   huber_k: float | None, key_ct: int = K.T_BASE_CT, key_hand_eye: int = K.T_FLANGE_CAM,
                   key_flange: int | None = None) -> gtsam.CustomFactor:
    """One view's point-to-plane factor; with `key_flange` the view's flange pose is an unknown too."""
    F = np.asarray(F, float).copy()
    p_cam, q_ct, n_ct = (np.ascontiguousarray(a, float) for a in (p_cam, q_ct, n_ct))

    def error(this: gtsam.CustomFactor, v: gtsam.Values, H: list[np.ndarray]) -> np.ndarray:
        ks = this.keys()
        X = v.atPose3(ks[0]).matrix()
        Y = v.atPose3(ks[1]).matrix()
        Fv = v.atPose3(ks[2]).matrix() if len(ks) > 2 else F
        if H is None:
            return surface_residual(X, Y, Fv, p_cam, q_ct, n_ct)
        r, JX, JY = surface_residual(X, Y, Fv, p_cam, q_ct, n_ct, jac=True)
        H[0] = JX
        H[1] = JY
        if len(ks) > 2:
            H[2] = flange_jacobian(X, Y, Fv, p_cam, n_ct)
        return r

    base = gtsam.noiseModel.Isotropic.Sigma(len(p_cam), sigma)
    noise = base
    if huber_k is not None:
        hub = gtsam.noiseModel.mEstimator.Huber.Create(huber_k, gtsam.noiseModel.mEstimator.Base.ReweightScheme.Scalar)
        noise = gtsam.noiseModel.Robust.Create(hub, base)
    keys = [key_ct, key_hand_eye] + ([key_flange] if key_flange is not None else [])
    return gtsam.CustomFactor(noise, keys, error)


def _sample_view(points_cam: np.ndarray, voxel_m: float, n_max: int, rng: np.random.Generator) -> np.ndarray:
    if len(points_cam) == 0:
        return points_cam
    key = np.floor(points_cam / voxel_m).astype(np.int64)
    key -= key.min(axis=0)
    span = key.max(axis=0) + 1
    if float(span[0]) * float(span[1]) * float(span[2]) < 2.0 ** 62:
        # one int64 per voxel: a 1-D unique is a plain sort, the row-wise one a slow lexicographic sort
        _, first = np.unique((key[:, 0] * span[1] + key[:, 1]) * span[2] + key[:, 2], return_index=True)
    else:
        _, first = np.unique(key, axis=0, return_index=True)
    p = points_cam[np.sort(first)]
    if len(p) > n_max:
        p = p[rng.choice(len(p), n_max, replace=False)]
    return p


def treatment_graph(T_flange_cam: np.ndarray, cov_T_flange_cam: np.ndarray | None, cfg: JointConfig) -> CalibrationGraph:
    """The graph of a treatment session: the calibrated hand-eye as a prior, nothing else yet."""
    cg = CalibrationGraph()
    cov = cov_T_flange_cam
    if cov is None:
        sr, st = cfg.default_cov_T_flange_cam
        cov = np.diag([sr ** 2] * 3 + [st ** 2] * 3)
    cg.insert_pose(K.T_FLANGE_CAM, T_flange_cam)
    cg.add_pose_prior(K.T_FLANGE_CAM, T_flange_cam, cov)
    return cg


def solve_joint(views: list[ViewPoints], ct_points: np.ndarray, ct_normals: np.ndarray, T_base_ct0: np.ndarray,
                T_flange_cam0: np.ndarray, cov_T_flange_cam: np.ndarray | None, config: JointConfig | None = None,
                graph: CalibrationGraph | None = None, seed: int = 0, flange_sigma_scale: float = 1.0,
                ct_tree: cKDTree | None = None) -> JointSolution:
    """Add one surface factor per view to `graph` (default: a treatment graph) and solve.

    `ct_tree`: a KD-tree of `ct_points` when the caller has one (the CT model keeps one).

    `flange_sigma_scale` scales the flange prior as the calibration measured it (its variance
    component for the same arm), when the views' flange poses are refined.
    """
    cfg = config or JointConfig()
    rng = np.random.default_rng(seed)
    cg = graph if graph is not None else treatment_graph(T_flange_cam0, cov_T_flange_cam, cfg)
    if not cg.values.exists(K.T_FLANGE_CAM):
        cg.insert_pose(K.T_FLANGE_CAM, T_flange_cam0)
    if cg.values.exists(K.T_BASE_CT):
        cg.values.update(K.T_BASE_CT, gtsam.Pose3(T_base_ct0))
    else:
        cg.insert_pose(K.T_BASE_CT, T_base_ct0)
    tree = ct_tree if ct_tree is not None else cKDTree(ct_points)
    samples = [_sample_view(np.asarray(v.points_cam, float), cfg.sample_voxel_m, cfg.points_per_view, rng) for v in views]
    X, Y = np.asarray(T_base_ct0, float), np.asarray(T_flange_cam0, float)
    G = [np.asarray(v.T_base_flange, float) for v in views]   # the views' flange poses (refined or not)
    if cfg.refine_flange:
        iso = np.diag([cfg.flange_sigma_rad ** 2] * 3 + [cfg.flange_sigma_m ** 2] * 3)
        for vi, v in enumerate(views):
            k = K.T_BASE_FLANGE_VIEW(vi)
            if cg.values.exists(k):
                cg.values.update(k, gtsam.Pose3(G[vi]))
            else:
                cov_f = (v.flange_cov6 if v.flange_cov6 is not None else iso) * flange_sigma_scale ** 2
                cg.insert_pose(k, G[vi])
                cg.add_pose_prior(k, G[vi], cov_f)
    sigma = cfg.sigma_m
    # Residuals of neighbouring points are correlated (CT surface, smoothed depth): the factors
    # count one independent patch per `patch_m` square, by widening their sigma. Inside the graph,
    # not on the marginal afterwards, so the surface does not outweigh the hand-eye and flange priors.
    extent = np.ptp(np.vstack(samples), axis=0)
    n_patches = max(1.0, float(np.prod(np.sort(extent)[1:]) / cfg.patch_m ** 2) * max(1, len(views)) / 2)
    widen = np.sqrt(max(1.0, sum(len(p) for p in samples) / n_patches))
    slots: dict[int, int] = {}
    sol = None
    e0 = None
    n_total = 0
    for rnd in range(cfg.rounds):
        n_total, per_view = 0, []
        res_all = []
        for vi, (v, p) in enumerate(zip(views, samples)):
            A = inv_T(X) @ G[vi] @ Y
            d, idx = tree.query(p @ A[:3, :3].T + A[:3, 3], distance_upper_bound=cfg.max_distance_m)
            ok = np.isfinite(d)
            if ok.sum() < 10:
                fac = None
            else:
                q, n = ct_points[idx[ok]], ct_normals[idx[ok]]
                res_all.append(surface_residual(X, Y, G[vi], p[ok], q, n))
                fac = surface_factor(v.T_base_flange, p[ok], q, n, sigma * widen, cfg.huber_k,
                                     key_flange=K.T_BASE_FLANGE_VIEW(vi) if cfg.refine_flange else None)
                n_total += int(ok.sum())
            if fac is None:
                if vi in slots:  # a view that lost its correspondences: neutralise its old factor
                    cg.graph.remove(slots.pop(vi))
                continue
            if vi in slots:
                cg.graph.replace(slots[vi], fac)
            else:
                slots[vi] = cg.add_factor(fac)
        if n_total < 30:
            raise DegenerateError(f"only {n_total} scan points lie within {cfg.max_distance_m * 1e3:.0f} mm of the CT "
                                  "skin: the coarse registration did not bring the surfaces together")
        if cfg.estimate_noise and res_all:
            r = np.concatenate(res_all)
            sigma = max(1.4826 * float(np.median(np.abs(r - np.median(r)))), cfg.sigma_floor_m)
        sol = cg.optimize(cfg.max_iterations)
        if e0 is None:
            e0 = sol.error_initial
        Xn, Y = sol.pose(K.T_BASE_CT), sol.pose(K.T_FLANGE_CAM)
        step = np.linalg.norm(Xn[:3, 3] - X[:3, 3])
        X = Xn
        cg.values.update(K.T_BASE_CT, gtsam.Pose3(X))
        cg.values.update(K.T_FLANGE_CAM, gtsam.Pose3(Y))
        if cfg.refine_flange:
            G = [sol.pose(K.T_BASE_FLANGE_VIEW(vi)) for vi in range(len(views))]
            for vi in range(len(views)):
                cg.values.update(K.T_BASE_FLANGE_VIEW(vi), gtsam.Pose3(G[vi]))
        if rnd >= 1 and step < 2e-5:
            break
    # final residuals and covariance at the solution
    res, per_view = [], []
    for Gv, p in zip(G, samples):
        A = inv_T(X) @ Gv @ Y
        d, idx = tree.query(p @ A[:3, :3].T + A[:3, 3], distance_upper_bound=cfg.max_distance_m)
        ok = np.isfinite(d)
        r = surface_residual(X, Y, Gv, p[ok], ct_points[idx[ok]], ct_normals[idx[ok]]) if ok.any() else np.zeros(0)
        res.append(r)
        per_view.append(float(np.sqrt(np.mean(r ** 2))) if len(r) else float("nan"))
    r = np.concatenate(res)
    cov = sol.joint_covariance([K.T_BASE_CT, K.T_FLANGE_CAM])
    return JointSolution(X, cov[:6, :6], Y, cov[6:, 6:], float(np.sqrt(np.mean(r ** 2))), len(r), sigma,
                         rnd + 1, bool(sol.converged), float(e0), float(sol.error_final), per_view, G)


def numerical_check(X, Y, F, p, q, n, eps: float = 1e-7) -> tuple[float, float, float]:
    """Max |analytic - numerical| of the Jacobians wrt X, Y and F (for tests)."""
    r0, JX, JY = surface_residual(X, Y, F, p, q, n, jac=True)
    JF = flange_jacobian(X, Y, F, p, n)
    numX, numY, numF = np.zeros_like(JX), np.zeros_like(JY), np.zeros_like(JF)
    for k in range(6):
        xi = np.zeros(6)
        xi[k] = eps
        E = gtsam.Pose3.Expmap(xi).matrix()
        numX[:, k] = (surface_residual(X @ E, Y, F, p, q, n) - r0) / eps
        numY[:, k] = (surface_residual(X, Y @ E, F, p, q, n) - r0) / eps
        numF[:, k] = (surface_residual(X, Y, F @ E, p, q, n) - r0) / eps
    return float(np.abs(numX - JX).max()), float(np.abs(numY - JY).max()), float(np.abs(numF - JF).max())
