"""Fill a plan's targets: collision-free perpendicular probe IK, approach, descent and transits.

Targets are visited in plan order. For each: the probe IK from the previous configuration
(least joint motion), the approach pose `standoff_m` out along the normal with a checked
straight descent, and a checked joint-space transit from the previous configuration (directly,
or through the start configuration when the direct line would sweep through the body). The
final joint move from the last approach back to the start is checked the same way (its clearance
is `plan.extra["return_min_clearance_m"]`, which the safety gates check).

Refusals: a target that is out of reach, reachable only outside the joint margins, only through
the body or couch, or without a clear descent or transit, is marked `status = "refused"` with
the reason in `message`. With `PlannerConfig.on_failure = "raise"` (the default) `plan_targets`
then raises `SafetyError` naming every refused target and why; with `"mark"` it returns the plan
with the refusals marked and listed in `plan.warnings` (`ugrt move` skips no target silently:
it refuses a plan with refused targets unless told to skip them).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .approach import joint_path_clearance, plan_approach
from .collision import CollisionModel, load_collision_model
from .errors import SafetyError
from .ik import IKConfig, ProbeIK
from .kinematics import arm_model
from .plan import Plan
from .scene import Scene
from .simulator import DEFAULT_HOME_RAD


@dataclass
class PlannerConfig:
    ik: IKConfig = field(default_factory=IKConfig)
    standoff_m: float = 0.030
    descent_step_m: float = 0.002
    collision_file: Path | str | None = None      # None: the packaged RM65-6F capsules
    on_failure: str = "raise"                      # "raise" or "mark"
    home_rad: np.ndarray = field(default_factory=lambda: DEFAULT_HOME_RAD.copy())


def _scene(scene_points_base) -> Scene:
    if isinstance(scene_points_base, Scene):
        return scene_points_base
    return Scene.from_points(np.asarray(scene_points_base, dtype=float), source="scene points")


def build_ik(plan: Plan, scene: Scene, config: PlannerConfig, collision: CollisionModel | None = None) -> ProbeIK:
    model = arm_model(plan.robot)
    cm = collision or load_collision_model(config.collision_file)
    return ProbeIK(model, plan.T_flange_probe, cm, scene, config.ik)


def plan_targets(plan: Plan, scene_points_base, config: PlannerConfig | None = None,
                 q_current: np.ndarray | None = None) -> Plan:
    """Return `plan` with every target planned or refused (see the module docstring)."""
    config = config or PlannerConfig()
    if config.on_failure not in ("raise", "mark"):
        raise ValueError(f"on_failure must be 'raise' or 'mark', got {config.on_failure!r}")
    t0 = time.perf_counter()
    scene = _scene(scene_points_base)
    ik = build_ik(plan, scene, config)
    q_start = np.asarray(q_current if q_current is not None else
                         (plan.start_joints_rad if plan.start_joints_rad is not None else config.home_rad), dtype=float)
    plan.start_joints_rad = q_start.copy()
    q_prev = q_start
    refused = []
    ik_times = []
    ik.prepare([(t.base_m, t.normal_base) for t in plan.targets])
    for t in plan.targets:
        _reset(t)
        res = ik.solve(t.base_m, t.normal_base, q_prev)
        ik_times.append(res.time_s)
        if not res.success:
            _refuse(t, f"no collision-free perpendicular probe pose: {res.message}", refused)
            continue
        app = plan_approach(ik, res.q, res.T_base_probe, config.standoff_m, config.descent_step_m)
        if not app.ok:
            _refuse(t, app.message, refused)
            continue
        transit = _transit(ik, q_prev, app.q_approach, q_start)
        if transit is None:
            _refuse(t, "no collision-free joint move to its approach pose (directly or via the start pose)", refused)
            continue
        t.T_base_probe = res.T_base_probe
        t.joints_rad = res.q
        t.approach_T_base_probe = app.T_base_probe_approach
        t.approach_joints_rad = app.q_approach
        t.min_clearance_m = res.min_clearance_m
        t.descent_min_clearance_m = app.min_clearance_m
        t.transit_joints_rad = transit
        t.status, t.message = "planned", (
            f"clearance {res.min_clearance_m * 1e3:.1f} mm, axis {np.degrees(res.axis_error_rad):.2f} deg")
        q_prev = app.q_approach
    # the final joint move back to the start configuration is a transit like the others
    plan.extra.pop("return_min_clearance_m", None)
    if any(t.planned for t in plan.targets):
        c = joint_path_clearance(ik, q_prev, q_start)
        plan.extra["return_min_clearance_m"] = float(c)
        if c < ik.margin_m:
            refused.append(("back to start", f"the joint move from the last approach back to the start configuration "
                                             f"comes within {c * 1e3:.1f} mm of the body or couch"))
    plan.timing_s["plan"] = time.perf_counter() - t0
    if ik_times:
        plan.timing_s["ik_median"] = float(np.median(ik_times))
    plan.warnings = [w for w in plan.warnings if not w.startswith(("target ", "back to start "))] + \
        [f"target {name} refused: {why}" if name != "back to start" else f"back to start refused: {why}"
         for name, why in refused]
    if refused and config.on_failure == "raise":
        raise SafetyError("refused " + "; ".join(f"target {name}: {why}" if name != "back to start"
                                                 else f"back to start: {why}" for name, why in refused))
    return plan


def _reset(t) -> None:
    t.T_base_probe = t.approach_T_base_probe = t.joints_rad = t.approach_joints_rad = None
    t.min_clearance_m = t.descent_min_clearance_m = None
    t.transit_joints_rad = []
    t.status, t.message = "pending", ""


def _refuse(t, why: str, refused: list) -> None:
    t.status, t.message = "refused", why
    refused.append((t.name, why))


def _transit(ik: ProbeIK, q_from: np.ndarray, q_to: np.ndarray, q_via: np.ndarray) -> list[np.ndarray] | None:
    """Joint waypoints ending at q_to whose joint-space lines all keep the clearance."""
    if joint_path_clearance(ik, q_from, q_to) >= ik.margin_m:
        return [q_to.copy()]
    if (joint_path_clearance(ik, q_from, q_via) >= ik.margin_m
            and joint_path_clearance(ik, q_via, q_to) >= ik.margin_m):
        return [q_via.copy(), q_to.copy()]
    return None
