"""Collision-free perpendicular probe IK: casadi + Ipopt, warm start and multi-start, verified.

For a skin target p with outward normal n, find joints q with
    tip(q) = p                                   (3 equalities)
    z_probe(q) . (-n) >= cos(axis_tol)           (an inequality: `1 + dot = 0` as an equality has
                                                  a vanishing gradient at the solution)
    lower + margin <= q <= upper - margin
    dist(capsule_c(q), s) >= r_c + clearance     for the scene points s nearest each capsule
minimising the weighted joint motion |q - q_current|^2. The spin about the probe axis is free:
the optimiser picks it. The probe head (the end of the tool that touches the skin) has no
capsule, so the tip is excepted.

The NLP is built once per (arm, tool, collision model) and solved with parameters: target,
normal, reference joints and the K scene points nearest each capsule. Points are chosen at the
start configuration; after a solve, the independent check (numpy FK, full-resolution scene)
decides, and when a capsule is too close to points the NLP did not see, the points are chosen
again at the new configuration and the solve repeats (a few rounds at most).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from .collision import CollisionModel, capsule_segments, capsule_segments_sx
from .kinematics import ArmModel, fk, jacobian
from .scene import Scene
from .symbolic import fk_sx
from .transforms import rotation_angle

FAR_M = 100.0   # padding for unused point slots: a point this far never binds


@dataclass
class IKConfig:
    axis_tol_deg: float = 0.5          # probe axis within this angle of the inward normal
    margin_m: float | None = None      # clearance of links, camera, tool body; None: the collision file's
    allowance_m: float = 0.002         # extra clearance inside the NLP for the down-sampled points
    joint_margin_deg: float = 3.0      # stay this far from every joint stop
    points_per_capsule: int = 8
    max_rounds: int = 3                # point re-selection rounds per start
    n_random_starts: int = 12
    spin_starts_deg: tuple[float, ...] = (0.0, 90.0, 180.0, 270.0, 45.0, 135.0, 225.0, 315.0)
    position_tol_m: float = 0.1e-3     # acceptance by the independent check
    joint_weights: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
    max_iter: int = 80
    seed: int = 0


@dataclass
class ProbeIKResult:
    success: bool
    q: np.ndarray
    T_base_probe: np.ndarray
    position_error_m: float
    axis_error_rad: float
    min_clearance_m: float
    clearance_by_capsule: dict[str, float]
    limit_margin_rad: float            # smallest distance of any joint to its stop
    message: str
    starts: int = 0
    solves: int = 0
    time_s: float = 0.0


@dataclass
class _Check:
    ok: bool
    position_error_m: float
    axis_error_rad: float
    clearances: np.ndarray
    limit_margin_rad: float
    why: str


class ProbeIK:
    """One solver for an arm, a probe tool, a collision model and a scene; `solve` per target."""

    def __init__(self, model: ArmModel, T_flange_probe: np.ndarray, collision: CollisionModel,
                 scene: Scene, config: IKConfig | None = None):
        self.model = model
        self.T_flange_probe = np.asarray(T_flange_probe, dtype=float)
        self.collision = collision
        self.scene = scene
        self.config = config or IKConfig()
        c = self.config
        self.margin_m = collision.margin_m if c.margin_m is None else c.margin_m
        self.radii = np.array([cap.radius_m for cap in collision.capsules])
        jm = np.radians(c.joint_margin_deg)
        self.lbx, self.ubx = model.lower_rad + jm, model.upper_rad - jm
        self._rng = np.random.default_rng(c.seed)
        self._build()

    # ---- the NLP -----------------------------------------------------------------------

    def _build(self) -> None:
        c, m = self.config, self.model
        C, K = len(self.collision.capsules), c.points_per_capsule
        q = ca.SX.sym("q", m.dof)
        p_t = ca.SX.sym("p_target", 3)
        n_in = ca.SX.sym("n_in", 3)
        q_ref = ca.SX.sym("q_ref", m.dof)
        pts = ca.SX.sym("points", 3 * C * K)
        T = fk_sx(m, q, self.T_flange_probe)
        w = ca.DM(np.asarray(c.joint_weights, dtype=float))
        f = ca.sum1(w * (q - q_ref) ** 2)
        g = [T[:3, 3] - p_t, ca.dot(T[:3, 2], n_in)]
        segs = capsule_segments_sx(m, self.collision, q, self.T_flange_probe)
        for ci, (a, b) in enumerate(segs):
            ab = b - a
            L2 = float(np.sum((self.collision.capsules[ci].b - self.collision.capsules[ci].a) ** 2))
            for k in range(K):
                s = pts[3 * (ci * K + k): 3 * (ci * K + k) + 3]
                t = ca.fmin(ca.fmax(ca.dot(s - a, ab) / max(L2, 1e-12), 0.0), 1.0) if L2 > 0 else 0.0
                d = s - (a + t * ab)
                g.append(ca.sqrt(ca.dot(d, d) + 1e-12))
        nlp = {"x": q, "p": ca.vertcat(p_t, n_in, q_ref, pts), "f": f, "g": ca.vertcat(*g)}
        opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                "ipopt.max_iter": c.max_iter, "ipopt.tol": 1e-9, "ipopt.constr_viol_tol": 1e-9,
                "ipopt.mu_strategy": "adaptive", "ipopt.linear_solver": "mumps"}
        self._solver = ca.nlpsol("probe_ik", "ipopt", nlp, opts)
        cos_tol = np.cos(np.radians(max(c.axis_tol_deg - 0.01, 0.0)))   # a hair inside the check
        need = self.radii + self.margin_m + c.allowance_m
        self._lbg = np.concatenate([np.zeros(3), [cos_tol], np.repeat(need, K)])
        self._ubg = np.concatenate([np.zeros(3), [np.inf], np.full(C * K, np.inf)])
        self._C, self._K = C, K

    def _points_for(self, q: np.ndarray) -> np.ndarray:
        segs = capsule_segments(self.model, self.collision, q, self.T_flange_probe)
        P = np.full((self._C, self._K, 3), FAR_M)
        for ci in range(self._C):
            near = self.scene.nearest_ik_points(segs[ci, 0], segs[ci, 1], self._K)
            P[ci, : len(near)] = near
        return P

    # ---- checking (independent of the NLP) ---------------------------------------------

    def check(self, q: np.ndarray, p_target: np.ndarray, n_in: np.ndarray) -> _Check:
        c = self.config
        T = fk(self.model, q, self.T_flange_probe)
        pe = float(np.linalg.norm(T[:3, 3] - p_target))
        ae = float(np.arccos(np.clip(T[:3, 2] @ n_in, -1.0, 1.0)))
        lim = float(np.min(np.minimum(q - self.model.lower_rad, self.model.upper_rad - q)))
        segs = capsule_segments(self.model, self.collision, q, self.T_flange_probe)
        clr = np.array([self.scene.segment_clearance(s[0], s[1], r) for s, r in zip(segs, self.radii)])
        why = []
        if pe > c.position_tol_m:
            why.append(f"tip {pe * 1e3:.2f} mm from the target")
        if ae > np.radians(c.axis_tol_deg):
            why.append(f"axis {np.degrees(ae):.2f} deg from the normal")
        if lim < np.radians(c.joint_margin_deg) - 1e-9:
            why.append("a joint within its limit margin")
        bad = clr < self.margin_m
        if np.any(bad):
            names = [self.collision.capsules[i].name for i in np.nonzero(bad)[0]]
            why.append(f"clearance {clr.min() * 1e3:.1f} mm < {self.margin_m * 1e3:.0f} mm ({', '.join(names)})")
        return _Check(not why, pe, ae, clr, lim, "; ".join(why))

    # ---- starts ------------------------------------------------------------------------

    def _spin_start(self, q_from: np.ndarray, p: np.ndarray, n_in: np.ndarray, spin: float) -> np.ndarray | None:
        """A quick damped-least-squares pose IK (no obstacles) for one spin: a warm start."""
        z = n_in
        x = np.cross([0.0, 0.0, 1.0], z) if abs(z[2]) < 0.9 else np.cross([1.0, 0.0, 0.0], z)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        cs, sn = np.cos(spin), np.sin(spin)
        R = np.stack([cs * x + sn * y, -sn * x + cs * y, z], axis=1)
        q = q_from.copy()
        for _ in range(40):
            T = fk(self.model, q, self.T_flange_probe)
            dR = R @ T[:3, :3].T
            ang = float(rotation_angle(dR))
            wv = np.array([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]])
            nw = np.linalg.norm(wv)
            wv = wv * (ang / nw) if nw > 1e-12 else wv * 0.5
            e = np.concatenate([p - T[:3, 3], wv])
            if np.linalg.norm(e[:3]) < 1e-5 and ang < 1e-4:
                break
            J = jacobian(self.model, q, self.T_flange_probe)
            dq = J.T @ np.linalg.solve(J @ J.T + 1e-3 * np.eye(6), e)
            q = np.clip(q + np.clip(dq, -0.5, 0.5), self.lbx, self.ubx)
        return q

    def _starts(self, q_current: np.ndarray, p: np.ndarray, n_in: np.ndarray, seeds):
        c = self.config
        yield np.clip(q_current, self.lbx, self.ubx)
        for s in seeds:
            yield np.clip(np.asarray(s, dtype=float), self.lbx, self.ubx)
        for spin in c.spin_starts_deg:
            yield self._spin_start(q_current, p, n_in, np.radians(spin))
        for _ in range(c.n_random_starts):
            q0 = self._rng.uniform(self.lbx, self.ubx)
            yield self._spin_start(q0, p, n_in, self._rng.uniform(0, 2 * np.pi))

    # ---- solve -------------------------------------------------------------------------

    def solve(self, p_target: np.ndarray, normal_out: np.ndarray, q_current: np.ndarray,
              seeds: list[np.ndarray] | tuple = ()) -> ProbeIKResult:
        t0 = time.perf_counter()
        c = self.config
        p = np.asarray(p_target, dtype=float).reshape(3)
        n = np.asarray(normal_out, dtype=float).reshape(3)
        n_in = -n / np.linalg.norm(n)
        q_ref = np.asarray(q_current, dtype=float).reshape(self.model.dof)
        best: tuple[float, np.ndarray, _Check] | None = None
        starts = solves = 0
        for q0 in self._starts(q_ref, p, n_in, seeds):
            starts += 1
            x0, q_sel = q0, q0
            for _ in range(c.max_rounds):
                P = self._points_for(q_sel)
                sol = self._solver(x0=x0, p=np.concatenate([p, n_in, q_ref, P.reshape(-1)]),
                                   lbx=self.lbx, ubx=self.ubx, lbg=self._lbg, ubg=self._ubg)
                solves += 1
                q = np.asarray(sol["x"]).reshape(-1)
                chk = self.check(q, p, n_in)
                if chk.ok:
                    return self._result(True, q, chk, "ok", starts, solves, t0)
                score = chk.position_error_m + chk.axis_error_rad * 0.1 + max(0.0, self.margin_m - chk.clearances.min())
                if best is None or score < best[0]:
                    best = (score, q, chk)
                pose_ok = chk.position_error_m <= c.position_tol_m and chk.axis_error_rad <= np.radians(c.axis_tol_deg)
                if not pose_ok:
                    break               # this start went to a poor local solution: next start
                x0, q_sel = q, q        # the pose is right: look again at the points near it
        assert best is not None
        _, q, chk = best
        return self._result(False, q, chk, chk.why, starts, solves, t0)

    def _result(self, ok: bool, q: np.ndarray, chk: _Check, msg: str, starts: int, solves: int, t0: float):
        names = self.collision.names()
        return ProbeIKResult(
            success=ok, q=q, T_base_probe=fk(self.model, q, self.T_flange_probe),
            position_error_m=chk.position_error_m, axis_error_rad=chk.axis_error_rad,
            min_clearance_m=float(chk.clearances.min()),
            clearance_by_capsule={k: float(v) for k, v in zip(names, chk.clearances)},
            limit_margin_rad=chk.limit_margin_rad, message=msg, starts=starts, solves=solves,
            time_s=time.perf_counter() - t0)
