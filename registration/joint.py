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

The depth correction D = (s, o), z_true = s z + o, that made the points is shared by every view,
so its error moves the whole scan along the optical axes, which no residual spread can reveal.
With a `DepthPrior` it is an unknown of the graph and the points are re-made from it:
    p = p0 + u ((s - s0) z_raw + (o - o0)),   dr/dD = (m . u) [z_raw, 1],
u the pixel's ray scaled to unit depth, (s0, o0) the correction p0 was made with. The calibration
fitted D after its graph, holding the hand-eye fixed, so D follows the hand-eye: the prior is
    D - D0 - J_Y Log(Y0^-1 Y) ~ N(0, Sigma_D|Y),
and when the surface drags the hand-eye, the depth moves with it. The marginal of T_base_ct then
carries the depth error with its correlation to the hand-eye.

A calibration that measured no depth (pose pairs, `--no-depth`, no station depth images) still
leaves the camera's out-of-box bias in the points: `DepthPrior.unmeasured` then puts the depth
under a D435i's out-of-box prior, not tied to the hand-eye (J = 0), so the surface estimates what
it can against the metric CT and the covariance keeps what it cannot.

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
from ..calib.robust import robust_sigma
from ..calib.station_check import ArmReadingCheck, check_readings
from ..robot.errors import DegenerateError
from ..robot.transforms import bounds, inv_T


@dataclass
class JointConfig:
    rounds: int = 4                      # re-association rounds
    points_per_view: int = 600
    sample_voxel_m: float = 0.006        # spread the points over the view (neighbours are correlated)
    max_distance_m: float = 0.006        # correspondence gate (after the fine ICP the scan is within mm)
    sigma_m: float = 0.0007              # a-priori point-to-plane noise; re-estimated from residuals
    huber_k: float = 2.5                 # in sigmas, per row (Scalar reweighting)
    estimate_noise: bool = True
    # The residuals' spread holds the scan's noise and the CT skin's own error (partial volume,
    # the isosurface's bias where the skin curves) together; the floor keeps a scan with almost no
    # noise from claiming more than the CT skin's accuracy. Measured against the true surface, the
    # phantom CT's skin (0.98 x 0.98 x 2.5 mm voxels, 10 HU noise) lies 0.023 mm RMS off (seeds 0
    # and 1), and the d435i residuals spread 0.07-0.13 mm. A 0.2 mm floor, standing in for a larger
    # CT skin error than that, made the covariances too wide: 100 % of targets inside their 95 %
    # ellipsoids over the 10 bench sessions (mean d2 1.70 against chi2(3)'s 3); at 0.03 mm 94.5 %
    # (2.84), and on the hard profile 99.5 % (2.61; 99.8 % before).
    sigma_floor_m: float = 3e-5
    max_iterations: int = 50
    # Residuals of neighbouring points are correlated (CT surface, smoothed depth): one independent
    # patch per `patch_m` square (the factors' sigma is widened by sqrt(points / patches)).
    patch_m: float = 0.02
    refine_flange: bool = True           # per-view flange poses under the repeatability prior
    depth_in_graph: bool = True          # the depth correction an unknown (given the calibration's DepthPrior)
    flange_sigma_rad: float = FLANGE_SIGMA_RAD    # without joints: the RM65's repeatability, as calib's
    flange_sigma_m: float = FLANGE_SIGMA_M
    default_cov_T_flange_cam: tuple[float, float] = (np.deg2rad(0.1), 0.0005)  # rot (rad), trans (m) sigmas


@dataclass
class DepthModel:
    """How a view's points were made from its depth pixels: z_true = scale z + offset_m on the pixel
    grid, then `T_cam_grid` into `cam` (identity for depth aligned to the colour grid; T_color_depth
    for depth on the depth camera's own grid)."""
    scale: float
    offset_m: float
    T_cam_grid: np.ndarray = field(default_factory=lambda: np.eye(4))

    def rays(self, p_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per point: the ray u (camera axes) with p = u z_grid, and the raw (uncorrected) depth."""
        T = np.asarray(self.T_cam_grid, float)
        p_grid = (p_cam - T[:3, 3]) @ T[:3, :3]
        z = p_grid[:, 2]
        u = (p_grid / z[:, None]) @ T[:3, :3].T
        return u, (z - self.offset_m) / self.scale


@dataclass
class ViewPoints:
    points_cam: np.ndarray      # N x 3 (already filtered)
    T_base_flange: np.ndarray
    flange_cov6: np.ndarray | None = None   # prior of the reported flange pose (body tangent [rot, trans])
    depth: DepthModel | None = None          # how the points were made (lets the graph re-make them)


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
    depth_in_graph: bool = False       # the depth correction was an unknown: its error is in the covariances
    depth_scale_offset: tuple[float, float] | None = None
    cov_depth: np.ndarray | None = None   # 2x2 marginal of [scale, offset_m] when depth_in_graph
    view_checks: list[ArmReadingCheck] = field(default_factory=list)   # each view's arm reading against its surface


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


# An unmeasured D435i's depth correction (1 sigma). Scale: DESIGN.md's "up to ~2 %" out of the box
# as a 2-sigma bound. Offset: stereo depth is z = f B / d, so an out-of-box error is a focal or
# baseline error (a pure scale) or a disparity offset e, which errs by z^2 e / (f B). Intel's
# datasheet allows 2 % at 2 m; taken as 2 sigma of e alone, e / (f B) ~ 0.005 / m, and over the
# 0.3-0.6 m the body is scanned at z^2 ~ 0.9 z - 0.195 m (least squares), so e shows as 0.45 % of
# scale and 0.195 m x 0.005 / m ~ 1 mm of offset. (Held independent of the scale: the surface
# sorts out their sum.) A shared offset moves the scan along the optical axes, which the skin can
# hardly tell from the pose, so this sigma passes into T_base_ct nearly whole.
UNMEASURED_SCALE_SIGMA = 0.01
UNMEASURED_OFFSET_SIGMA_M = 0.001


@dataclass
class DepthPrior:
    """The calibration's depth correction as a function of its hand-eye (see the module docstring)."""
    scale_offset: np.ndarray      # D0
    J_hand_eye: np.ndarray        # 2 x 6, d D / d Log(Y0^-1 Y)
    cov: np.ndarray               # 2 x 2, Sigma_D|Y
    T_flange_cam: np.ndarray      # Y0
    measured: bool = True         # False: an unmeasured camera's prior (`unmeasured`), not a calibration's fit

    @classmethod
    def unmeasured(cls, T_flange_cam: np.ndarray) -> "DepthPrior":
        """The depth of a camera no calibration measured: the identity under an out-of-box D435i's
        spread, independent of the hand-eye (nothing fitted one to the other)."""
        return cls(np.array([1.0, 0.0]), np.zeros((2, 6)),
                   np.diag([UNMEASURED_SCALE_SIGMA ** 2, UNMEASURED_OFFSET_SIGMA_M ** 2]),
                   np.asarray(T_flange_cam, float), measured=False)

    @classmethod
    def from_calibration(cls, calibration) -> "DepthPrior | None":
        if not calibration.depth_measured and calibration.T_flange_cam is not None:
            return cls.unmeasured(calibration.T_flange_cam)   # scale 1, offset 0 are no measurement
        # read_calibration checked both: a 2 x 6 matrix and a finite symmetric PSD 2 x 2 covariance
        J, C = calibration.depth_fit.sensitivity_hand_eye, calibration.depth_fit.cov_given_hand_eye
        if J is None or C is None or calibration.T_flange_cam is None:
            return None   # an older calibration file, or no depth fit: the depth stays fixed
        C = np.asarray(C, float)
        if not np.any(C):
            return None   # a depth fit without uncertainty: fixed, as it would be without the prior
        # A semi-definite covariance (one direction unmeasured: zero variance) makes GTSAM's noise
        # model infinite; 1 ppm of scale and 1 um of offset are far below any depth fit's error.
        if np.linalg.eigvalsh(C).min() <= 1e-9 * np.abs(C).max():
            C = C + np.diag([1e-6 ** 2, 1e-6 ** 2])
        return cls(np.array([calibration.depth_scale, calibration.depth_offset_m], float), np.asarray(J, float),
                   C, np.asarray(calibration.T_flange_cam, float))

    def factor(self, key_depth: int = K.DEPTH, key_hand_eye: int = K.T_FLANGE_CAM) -> gtsam.CustomFactor:
        Y0i = gtsam.Pose3(self.T_flange_cam).inverse()
        D0, J = self.scale_offset.copy(), self.J_hand_eye.copy()

        def error(this: gtsam.CustomFactor, v: gtsam.Values, H: list[np.ndarray]) -> np.ndarray:
            D, Y = v.atVector(this.keys()[0]), v.atPose3(this.keys()[1])
            Hl = np.zeros((6, 6), order="F")
            xi = gtsam.Pose3.Logmap(Y0i.compose(Y), Hl)
            if H is not None:
                H[0] = np.eye(2)
                H[1] = -J @ Hl
            return D - D0 - J @ xi

        return gtsam.CustomFactor(gtsam.noiseModel.Gaussian.Covariance(self.cov), [key_depth, key_hand_eye], error)


@dataclass
class DepthRays:
    """A factor's points as a function of the depth correction: p = p0 + u ((s - s0) z_raw + (o - o0))."""
    u: np.ndarray          # N x 3
    z_raw: np.ndarray      # N
    scale0: float
    offset0: float

    @classmethod
    def of(cls, p_cam: np.ndarray, model: DepthModel) -> "DepthRays":
        u, z_raw = model.rays(p_cam)
        return cls(u, z_raw, model.scale, model.offset_m)

    def points(self, p0: np.ndarray, so: np.ndarray) -> np.ndarray:
        return p0 + self.u * ((so[0] - self.scale0) * self.z_raw + (so[1] - self.offset0))[:, None]

    def select(self, keep: np.ndarray) -> "DepthRays":
        return DepthRays(self.u[keep], self.z_raw[keep], self.scale0, self.offset0)


def surface_factor(F: np.ndarray, p_cam: np.ndarray, q_ct: np.ndarray, n_ct: np.ndarray, sigma: float,
                   huber_k: float | None, key_ct: int = K.T_BASE_CT, key_hand_eye: int = K.T_FLANGE_CAM,
                   key_flange: int | None = None, depth: DepthRays | None = None,
                   key_depth: int = K.DEPTH) -> gtsam.CustomFactor:
    """One view's point-to-plane factor; with `key_flange` the view's flange pose is an unknown too,
    and with `depth` the depth correction (a Vector2 [scale, offset_m] at `key_depth`)."""
    F = np.asarray(F, float).copy()
    p_cam, q_ct, n_ct = (np.ascontiguousarray(a, float) for a in (p_cam, q_ct, n_ct))
    keys = [key_ct, key_hand_eye] + ([key_flange] if key_flange is not None else []) \
        + ([key_depth] if depth is not None else [])
    i_fl = 2 if key_flange is not None else None
    i_d = len(keys) - 1 if depth is not None else None

    def error(this: gtsam.CustomFactor, v: gtsam.Values, H: list[np.ndarray]) -> np.ndarray:
        ks = this.keys()
        X = v.atPose3(ks[0]).matrix()
        Y = v.atPose3(ks[1]).matrix()
        Fv = v.atPose3(ks[i_fl]).matrix() if i_fl is not None else F
        p = depth.points(p_cam, v.atVector(ks[i_d])) if i_d is not None else p_cam
        if H is None:
            return surface_residual(X, Y, Fv, p, q_ct, n_ct)
        r, JX, JY = surface_residual(X, Y, Fv, p, q_ct, n_ct, jac=True)
        H[0] = JX
        H[1] = JY
        if i_fl is not None:
            H[i_fl] = flange_jacobian(X, Y, Fv, p, n_ct)
        if i_d is not None:
            mu = np.einsum("ij,ij->i", JY[:, 3:], depth.u)     # JY's translation block is m = A_R^T n
            H[i_d] = np.column_stack([mu * depth.z_raw, mu])
        return r

    base = gtsam.noiseModel.Isotropic.Sigma(len(p_cam), sigma)
    noise = base
    if huber_k is not None:
        hub = gtsam.noiseModel.mEstimator.Huber.Create(huber_k, gtsam.noiseModel.mEstimator.Base.ReweightScheme.Scalar)
        noise = gtsam.noiseModel.Robust.Create(hub, base)
    return gtsam.CustomFactor(noise, keys, error)


def _sample_view(points_cam: np.ndarray, voxel_m: float, n_max: int, rng: np.random.Generator) -> np.ndarray:
    if len(points_cam) == 0:
        return points_cam
    key = np.floor(points_cam / voxel_m).astype(np.int64)
    lo, hi = bounds(key)
    key -= lo
    span = hi - lo + 1
    if float(span[0]) * float(span[1]) * float(span[2]) < 2.0 ** 62:
        # one int64 per voxel: a 1-D unique is a plain sort, the row-wise one a slow lexicographic sort
        _, first = np.unique((key[:, 0] * span[1] + key[:, 1]) * span[2] + key[:, 2], return_index=True)
    else:
        _, first = np.unique(key, axis=0, return_index=True)
    p = points_cam[np.sort(first)]
    if len(p) > n_max:
        p = p[rng.choice(len(p), n_max, replace=False)]
    return p


def patch_widening(samples: list[np.ndarray], cfg: JointConfig) -> float:
    """How much the surface factors' sigma is widened: residuals of neighbouring points are
    correlated (CT surface, smoothed depth), so the factors count one independent patch per
    `patch_m` square. Inside the graph, not on the marginal afterwards, so the surface does not
    outweigh the hand-eye and flange priors."""
    extent = np.ptp(np.vstack(samples), axis=0)
    n_patches = max(1.0, float(np.prod(np.sort(extent)[1:]) / cfg.patch_m ** 2) * max(1, len(samples)) / 2)
    return float(np.sqrt(max(1.0, sum(len(p) for p in samples) / n_patches)))


Match = tuple[np.ndarray, np.ndarray, np.ndarray]   # (kept samples, their CT points, CT normals)


def nearest_on_ct(p_cam: np.ndarray, X: np.ndarray, Y: np.ndarray, F: np.ndarray, ct_points: np.ndarray,
                  ct_normals: np.ndarray, tree: cKDTree, max_distance_m: float
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A view's points within `max_distance_m` of the CT surface at the estimate (mask), their
    nearest CT points and normals, and their point-to-plane residuals."""
    A = inv_T(X) @ F @ Y
    d, idx = tree.query(p_cam @ A[:3, :3].T + A[:3, 3], distance_upper_bound=max_distance_m)
    ok = np.isfinite(d)
    q, n = ct_points[idx[ok]], ct_normals[idx[ok]]
    return ok, q, n, surface_residual(X, Y, F, p_cam[ok], q, n)


def match_views(points_cam: list[np.ndarray], X: np.ndarray, Y: np.ndarray, G: list[np.ndarray],
                ct_points: np.ndarray, ct_normals: np.ndarray, tree: cKDTree,
                cfg: JointConfig) -> tuple[list[Match | None], np.ndarray]:
    """Each view's nearest CT surface points at the estimate (None: under 10 within the gate), and
    the point-to-plane residuals of all of them."""
    matches: list[Match | None] = []
    res = []
    for p, Gv in zip(points_cam, G):
        ok, q, n, r = nearest_on_ct(p, X, Y, Gv, ct_points, ct_normals, tree, cfg.max_distance_m)
        if ok.sum() < 10:
            matches.append(None)
            continue
        matches.append((ok, q, n))
        res.append(r)
    n_total = sum(int(m[0].sum()) for m in matches if m is not None)
    if n_total < 30:
        raise DegenerateError(f"only {n_total} scan points lie within {cfg.max_distance_m * 1e3:.0f} mm of the CT "
                              "skin: the coarse registration did not bring the surfaces together")
    return matches, np.concatenate(res)


def view_flange_cov(view: ViewPoints, cfg: JointConfig, flange_sigma_scale: float = 1.0) -> np.ndarray:
    """A view's reported flange pose prior: its joints' noise through the Jacobian where known, else
    the arm's repeatability; scaled by the variance component the calibration measured."""
    if view.flange_cov6 is not None:
        return view.flange_cov6 * flange_sigma_scale ** 2
    return np.diag([cfg.flange_sigma_rad ** 2] * 3 + [cfg.flange_sigma_m ** 2] * 3) * flange_sigma_scale ** 2


def residual_sigma(res: np.ndarray, cfg: JointConfig) -> float:
    """The surface noise the residuals show (their MAD), never below the CT skin's own accuracy."""
    return max(robust_sigma(res, centred=True), cfg.sigma_floor_m)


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
                ct_tree: cKDTree | None = None, depth_prior: DepthPrior | None = None) -> JointSolution:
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
    use_depth = (cfg.depth_in_graph and depth_prior is not None and not cg.values.exists(K.DEPTH)
                 and all(v.depth is not None for v in views))
    if use_depth:
        cg.values.insert(K.DEPTH, depth_prior.scale_offset.copy())
        cg.add_factor(depth_prior.factor())
    rays = [DepthRays.of(p, v.depth) for p, v in zip(samples, views)] if use_depth else None

    def points(vi: int) -> np.ndarray:   # the view's samples under the current depth correction
        return rays[vi].points(samples[vi], cg.values.atVector(K.DEPTH)) if use_depth else samples[vi]

    X, Y = np.asarray(T_base_ct0, float), np.asarray(T_flange_cam0, float)
    G = [np.asarray(v.T_base_flange, float) for v in views]   # the views' flange poses (refined or not)
    view_priors: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    if cfg.refine_flange:
        for vi, v in enumerate(views):
            k = K.T_BASE_FLANGE_VIEW(vi)
            if cg.values.exists(k):
                cg.values.update(k, gtsam.Pose3(G[vi]))
            else:
                cov_f = view_flange_cov(v, cfg, flange_sigma_scale)
                cg.insert_pose(k, G[vi])
                cg.add_pose_prior(k, G[vi], cov_f)
                view_priors[vi] = (G[vi], cov_f)
    sigma = cfg.sigma_m
    widen = patch_widening(samples, cfg)
    slots: dict[int, int] = {}
    sol = None
    e0 = None
    for rnd in range(cfg.rounds):
        # correspondences at the current estimate, then the noise their residuals show, then the
        # factors at that noise: the last round's factors (and so the marginals) carry the sigma reported
        matches, res = match_views([points(vi) for vi in range(len(views))], X, Y, G, ct_points, ct_normals, tree, cfg)
        if cfg.estimate_noise:
            sigma = residual_sigma(res, cfg)
        for vi, (v, m) in enumerate(zip(views, matches)):
            if m is None:
                if vi in slots:  # a view that lost its correspondences: neutralise its old factor
                    cg.graph.remove(slots.pop(vi))
                continue
            ok, q, n = m
            fac = surface_factor(v.T_base_flange, samples[vi][ok], q, n, sigma * widen, cfg.huber_k,
                                 key_flange=K.T_BASE_FLANGE_VIEW(vi) if cfg.refine_flange else None,
                                 depth=rays[vi].select(ok) if use_depth else None)
            if vi in slots:
                cg.graph.replace(slots[vi], fac)
            else:
                slots[vi] = cg.add_factor(fac)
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
        if use_depth:
            cg.values.update(K.DEPTH, sol.vector(K.DEPTH))
        if rnd >= 1 and step < 2e-5:
            break
    # final residuals and covariance at the solution
    res = [nearest_on_ct(points(vi), X, Y, G[vi], ct_points, ct_normals, tree, cfg.max_distance_m)[3]
           for vi in range(len(views))]
    per_view = [float(np.sqrt(np.mean(r ** 2))) if len(r) else float("nan") for r in res]
    r = np.concatenate(res)
    cov = sol.joint_covariance([K.T_BASE_CT, K.T_FLANGE_CAM])
    cov_depth = sol.covariance(K.DEPTH) if use_depth else None
    # the views' priors carry the arm noise the calibration measured: no variance factor of their own
    checks = check_readings(view_priors, K.T_BASE_FLANGE_VIEW, sol, variance_factor=1.0)
    return JointSolution(X, cov[:6, :6], Y, cov[6:, 6:], float(np.sqrt(np.mean(r ** 2))), len(r), sigma,
                         rnd + 1, bool(sol.converged), float(e0), float(sol.error_final), per_view, G, use_depth,
                         tuple(float(x) for x in cg.values.atVector(K.DEPTH)) if use_depth else None, cov_depth,
                         checks)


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
