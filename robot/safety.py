"""Safety gates a plan must pass before the arm moves, and the speed caps it moves with.

Gates: registration quality (fitness, RMSE), target uncertainty (radius of the 95 % ellipsoid
of each target's position covariance), clearance (IK and descent), a workspace box for every
probe and flange position the motion reaches, joint-limit margins of every waypoint, and the
speeds: joint moves at most `max_speed_frac`, the moves next to the skin at
most `near_patient_speed_frac` (the descent, contact and retreat) and the joint move into the
approach pose at most `approach_speed_frac`. `check_plan` raises `SafetyError` listing every failed gate.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import SafetyError
from .kinematics import arm_model, fk
from .plan import Plan

CHI2_3DOF_95 = 7.814727903251178     # chi-square quantile, 3 degrees of freedom, 0.95


@dataclass
class SafetyGates:
    min_registration_fitness: float = 0.5
    max_registration_rmse_m: float = 0.003
    max_target_radius95_m: float = 0.002
    min_clearance_m: float = 0.020
    workspace_lo_m: np.ndarray = field(default_factory=lambda: np.array([-0.75, -0.75, -0.35]))
    workspace_hi_m: np.ndarray = field(default_factory=lambda: np.array([0.75, 0.75, 0.90]))
    joint_margin_rad: float = float(np.radians(2.0))
    max_speed_frac: float = 0.30          # joint moves away from the patient
    approach_speed_frac: float = 0.10     # the joint move into the approach pose (30 mm above the skin)
    near_patient_speed_frac: float = 0.05  # approach descent, contact, retreat
    allow_refused_targets: bool = False   # move through the planned ones, skipping refused ones


def radius95_m(cov_m2: np.ndarray) -> float:
    """Largest semi-axis of the 95 % confidence ellipsoid of a 3-D Gaussian."""
    return float(np.sqrt(CHI2_3DOF_95 * max(np.linalg.eigvalsh(np.asarray(cov_m2, dtype=float)).max(), 0.0)))


def check_plan(plan: Plan, gates: SafetyGates | None = None) -> list[str]:
    """Raise `SafetyError` naming every failed gate; return the notes of the passed ones."""
    g = gates or SafetyGates()
    fails: list[str] = []
    notes: list[str] = []
    reg = plan.registration
    if not (reg.fitness >= g.min_registration_fitness):
        fails.append(f"registration fitness {reg.fitness:.2f} < {g.min_registration_fitness:.2f}")
    if not (reg.rmse_m <= g.max_registration_rmse_m):
        fails.append(f"registration RMSE {reg.rmse_m * 1e3:.2f} mm > {g.max_registration_rmse_m * 1e3:.2f} mm")
    try:
        model = arm_model(plan.robot)
    except ValueError as e:
        raise SafetyError(f"plan robot: {e}") from None
    lo, hi = model.lower_rad + g.joint_margin_rad, model.upper_rad - g.joint_margin_rad
    planned = [t for t in plan.targets if t.planned]
    if not plan.targets:
        fails.append("the plan has no targets")
    refused = [t for t in plan.targets if not t.planned]
    if refused and not g.allow_refused_targets:
        fails.append("targets not planned: " + ", ".join(f"{t.name} ({t.status}: {t.message or 'no IK yet'})"
                                                        for t in refused))
    if not planned and plan.targets:
        fails.append("no target is planned: run `ugrt plan` first")
    for t in planned:
        r95 = radius95_m(t.cov_m2)
        if r95 > g.max_target_radius95_m:
            fails.append(f"target {t.name}: 95 % uncertainty radius {r95 * 1e3:.2f} mm > "
                         f"{g.max_target_radius95_m * 1e3:.2f} mm")
        for label, c in (("clearance", t.min_clearance_m), ("descent clearance", t.descent_min_clearance_m)):
            if c is None or not (c >= g.min_clearance_m - 1e-6):
                fails.append(f"target {t.name}: {label} "
                             f"{'unknown' if c is None else f'{c * 1e3:.1f} mm'} < {g.min_clearance_m * 1e3:.0f} mm")
        waypoints = [("contact", t.joints_rad), ("approach", t.approach_joints_rad)] + \
            [(f"transit {k}", q) for k, q in enumerate(t.transit_joints_rad)]
        for label, q in waypoints:
            if q is None:
                fails.append(f"target {t.name}: {label} joints missing")
                continue
            if np.any(q < lo) or np.any(q > hi):
                fails.append(f"target {t.name}: {label} joints {np.degrees(q).round(1).tolist()} deg within "
                             f"{np.degrees(g.joint_margin_rad):.1f} deg of a joint limit")
            for what, T in (("flange", fk(model, q)), ("probe tip", fk(model, q, plan.T_flange_probe))):
                p = T[:3, 3]
                if np.any(p < g.workspace_lo_m) or np.any(p > g.workspace_hi_m):
                    fails.append(f"target {t.name}: {label} {what} at {np.round(p, 3).tolist()} m "
                                 "outside the workspace box")
        if t.joints_rad is not None and t.T_base_probe is not None:
            tip = fk(model, t.joints_rad, plan.T_flange_probe)[:3, 3]
            if np.linalg.norm(tip - t.base_m) > 1e-3:
                fails.append(f"target {t.name}: contact joints put the tip "
                             f"{np.linalg.norm(tip - t.base_m) * 1e3:.1f} mm from the target")
        notes.append(f"target {t.name}: r95 {r95 * 1e3:.2f} mm, clearance {t.min_clearance_m * 1e3:.1f} mm")
    if not 0 < g.near_patient_speed_frac <= g.approach_speed_frac <= g.max_speed_frac <= 1:
        fails.append("speed caps: need 0 < near-patient <= approach <= max speed <= 1")
    if fails:
        raise SafetyError("plan refused by the safety gates: " + "; ".join(fails))
    return notes
