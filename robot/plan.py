"""`plan.json` (schema ugrt.plan/1): targets in the base frame and how the arm reaches them.

`ugrt localize` writes the targets (position, covariance, normal); `ugrt plan` fills each
target's probe pose, approach pose, joints and clearance; `ugrt move` executes it. Fields
beyond DESIGN.md's contract (status, message, transits, clearances, region, start joints) are
additions; unknown fields of a file are kept and written back (`extra`). The additions ugrt
itself reads are typed fields, written under the same keys, and only when set.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..datasets.io import (FormatError, as_float, as_pose, as_vector, atomic_write_json, check_cov_frame, cov_frame,
                           get, read_json)

PLAN_SCHEMA = "ugrt.plan/1"
# registration.json's: the registration's marginal, plus the depth calibration's share in the same tangent
COV_FRAME = cov_frame("T_base_ct", "ct")
# the 3x3 `cov_m2` of the tumour and of every target: position covariances along the base axes
COV_M2_FRAME = "base"
STATUSES = ("pending", "planned", "refused")


@dataclass
class Tumor:
    base_m: np.ndarray                 # (3,)
    cov_m2: np.ndarray                 # (3,3)


@dataclass
class RegistrationQuality:
    fitness: float
    rmse_m: float


@dataclass
class PlanTarget:
    name: str
    base_m: np.ndarray                         # skin point (3,), base frame
    cov_m2: np.ndarray                         # (3,3) covariance of base_m
    normal_base: np.ndarray                    # outward unit normal (3,)
    T_base_probe: np.ndarray | None = None     # contact pose: tip on base_m, +z along -normal
    approach_T_base_probe: np.ndarray | None = None
    joints_rad: np.ndarray | None = None
    approach_joints_rad: np.ndarray | None = None
    min_clearance_m: float | None = None
    region: int | None = None
    status: str = "pending"                    # pending | planned | refused
    message: str = ""
    transit_joints_rad: list[np.ndarray] = field(default_factory=list)   # joint waypoints before the approach
    descent_min_clearance_m: float | None = None
    ct_m: np.ndarray | None = None             # the target's point in the CT (ct frame), from `ugrt localize`
    approach_head_clearance_m: float | None = None       # the probe head at the approach pose (the planner's)
    transit_min_clearance_m: float | None = None         # the transit's effective clearance (the head counted)
    transit_head_min_clearance_m: float | None = None    # the probe head's smallest clearance along the transit
    extra: dict[str, Any] = field(default_factory=dict)  # fields ugrt does not know, kept as read

    @property
    def planned(self) -> bool:
        return self.status == "planned"


@dataclass
class Plan:
    T_flange_probe: np.ndarray
    T_base_ct: np.ndarray
    cov_T_base_ct: np.ndarray                  # 6x6, tangent [rot, trans], body (ct) frame: COV_FRAME
    tumor: Tumor | None                        # None: the CT has no tumour label (written as null)
    targets: list[PlanTarget]
    registration: RegistrationQuality
    timing_s: dict[str, float] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    robot: str = "RM65-6F"
    start_joints_rad: np.ndarray | None = None  # the configuration the first transit starts from
    registration_converged: bool | None = None  # None: not recorded (the gates take it as converged)
    return_transit_joints_rad: list[np.ndarray] = field(default_factory=list)   # lifts before the move back to start
    return_min_clearance_m: float | None = None  # the move back to start's effective clearance
    extra: dict[str, Any] = field(default_factory=dict)  # fields ugrt does not know, kept as read

    def target(self, name: str) -> PlanTarget:
        for t in self.targets:
            if t.name == name:
                return t
        raise KeyError(f"no target named {name!r}; the plan has {[t.name for t in self.targets]}")


# ---- writing ---------------------------------------------------------------------------

def _opt(x):
    return None if x is None else np.asarray(x, dtype=float)


def _set(d: dict, **fields) -> None:
    """Add the fields that are set: a plan that never had them writes none of their keys."""
    d.update({k: v for k, v in fields.items() if v is not None})


def target_to_json(t: PlanTarget) -> dict:
    d: dict[str, Any] = {
        "name": t.name, "base_m": t.base_m, "cov_m2": t.cov_m2, "normal_base": t.normal_base,
        "T_base_probe": _opt(t.T_base_probe), "approach_T_base_probe": _opt(t.approach_T_base_probe),
        "joints_rad": _opt(t.joints_rad), "approach_joints_rad": _opt(t.approach_joints_rad),
        "min_clearance_m": t.min_clearance_m, "status": t.status, "message": t.message,
        "transit_joints_rad": [np.asarray(q, dtype=float) for q in t.transit_joints_rad],
        "descent_min_clearance_m": t.descent_min_clearance_m,
    }
    _set(d, region=t.region, ct_m=_opt(t.ct_m), approach_head_clearance_m=t.approach_head_clearance_m,
         transit_min_clearance_m=t.transit_min_clearance_m, transit_head_min_clearance_m=t.transit_head_min_clearance_m)
    d.update(t.extra)
    return d


def plan_to_json(plan: Plan) -> dict:
    d: dict[str, Any] = {
        "schema": PLAN_SCHEMA, "robot": plan.robot, "T_flange_probe": plan.T_flange_probe,
        "T_base_ct": plan.T_base_ct, "cov_T_base_ct": plan.cov_T_base_ct, "cov_frame": COV_FRAME,
        "cov_m2_frame": COV_M2_FRAME,
        "tumor": None if plan.tumor is None else {"base_m": plan.tumor.base_m, "cov_m2": plan.tumor.cov_m2},
        "targets": [target_to_json(t) for t in plan.targets],
        "registration": {"fitness": plan.registration.fitness, "rmse_m": plan.registration.rmse_m},
        "timing_s": dict(plan.timing_s), "warnings": list(plan.warnings),
        "start_joints_rad": _opt(plan.start_joints_rad),
    }
    _set(d, registration_converged=plan.registration_converged, return_min_clearance_m=plan.return_min_clearance_m,
         return_transit_joints_rad=[np.asarray(q, dtype=float) for q in plan.return_transit_joints_rad] or None)
    d.update(plan.extra)
    return d


def write_plan(path: Path | str, plan: Plan) -> Path:
    """Atomic write (temporary file + rename)."""
    return atomic_write_json(path, plan_to_json(plan))


# ---- reading ---------------------------------------------------------------------------

def _cov(value: Any, path: Path, name: str, n: int) -> np.ndarray:
    try:
        C = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise FormatError(path, name, f"expected a {n}x{n} nested list of numbers") from None
    if C.shape != (n, n) or not np.all(np.isfinite(C)):
        raise FormatError(path, name, f"expected a finite {n}x{n} covariance, got shape {C.shape}")
    scale = max(float(np.abs(C).max()), 1e-300)
    if not np.allclose(C, C.T, atol=1e-9 * scale) or np.linalg.eigvalsh((C + C.T) / 2).min() < -1e-9 * scale:
        raise FormatError(path, name, "covariance is not symmetric positive semi-definite")
    return (C + C.T) / 2


def _joints(value: Any, path: Path, name: str) -> np.ndarray | None:
    if value is None:
        return None
    q = as_vector(value, path, name, 6)
    if np.any(np.abs(q) > 2 * np.pi + 1e-9):
        raise FormatError(path, name, f"joint angle beyond 2 pi: {q.tolist()} (radians expected, not degrees)")
    return q


def _opt_float(d: dict, key: str, path: Path, pre: str = "") -> float | None:
    return None if d.get(key) is None else as_float(d[key], path, pre + key)


def _target(d: Any, path: Path, i: int) -> PlanTarget:
    pre = f"targets[{i}]."
    if not isinstance(d, dict):
        raise FormatError(path, f"targets[{i}]", "expected an object")
    name = get(d, "name", path, pre)
    if not isinstance(name, str) or not name:
        raise FormatError(path, pre + "name", "expected a non-empty string")
    n = as_vector(get(d, "normal_base", path, pre), path, pre + "normal_base", 3)
    if not 0.9 < np.linalg.norm(n) < 1.1:
        raise FormatError(path, pre + "normal_base", f"expected a unit vector, got length {np.linalg.norm(n):.3f}")
    opt_pose = {k: (None if d.get(k) is None else as_pose(d[k], path, pre + k))
                for k in ("T_base_probe", "approach_T_base_probe")}
    status = d.get("status", "pending")
    if status not in STATUSES:
        raise FormatError(path, pre + "status", f"expected one of {STATUSES}, got {status!r}")
    region = d.get("region")
    if region is not None and (isinstance(region, bool) or not isinstance(region, int)):
        raise FormatError(path, pre + "region", f"expected an integer, got {region!r}")
    transit = d.get("transit_joints_rad") or []
    if not isinstance(transit, list):
        raise FormatError(path, pre + "transit_joints_rad", "expected a list of joint vectors")
    known = {"name", "base_m", "cov_m2", "normal_base", "T_base_probe", "approach_T_base_probe", "joints_rad",
             "approach_joints_rad", "min_clearance_m", "status", "message", "transit_joints_rad",
             "descent_min_clearance_m", "region", "ct_m", "approach_head_clearance_m", "transit_min_clearance_m",
             "transit_head_min_clearance_m"}
    return PlanTarget(
        name=name,
        base_m=as_vector(get(d, "base_m", path, pre), path, pre + "base_m", 3),
        cov_m2=_cov(get(d, "cov_m2", path, pre), path, pre + "cov_m2", 3),
        normal_base=n / np.linalg.norm(n),
        T_base_probe=opt_pose["T_base_probe"], approach_T_base_probe=opt_pose["approach_T_base_probe"],
        joints_rad=_joints(d.get("joints_rad"), path, pre + "joints_rad"),
        approach_joints_rad=_joints(d.get("approach_joints_rad"), path, pre + "approach_joints_rad"),
        min_clearance_m=_opt_float(d, "min_clearance_m", path, pre),
        region=region, status=status, message=str(d.get("message", "")),
        transit_joints_rad=[_joints(q, path, f"{pre}transit_joints_rad[{k}]") for k, q in enumerate(transit)],
        descent_min_clearance_m=_opt_float(d, "descent_min_clearance_m", path, pre),
        ct_m=None if d.get("ct_m") is None else as_vector(d["ct_m"], path, pre + "ct_m", 3),
        approach_head_clearance_m=_opt_float(d, "approach_head_clearance_m", path, pre),
        transit_min_clearance_m=_opt_float(d, "transit_min_clearance_m", path, pre),
        transit_head_min_clearance_m=_opt_float(d, "transit_head_min_clearance_m", path, pre),
        extra={k: v for k, v in d.items() if k not in known},
    )


def read_plan(path: Path | str) -> Plan:
    """Validating reader: names the file and field of anything wrong."""
    path = Path(path)
    d = read_json(path)
    if not isinstance(d, dict):
        raise FormatError(path, None, "expected a JSON object")
    if get(d, "schema", path) != PLAN_SCHEMA:
        raise FormatError(path, "schema", f"expected {PLAN_SCHEMA!r}, got {d.get('schema')!r}")
    tumor = get(d, "tumor", path)
    reg = get(d, "registration", path)
    targets = get(d, "targets", path)
    if not isinstance(targets, list):
        raise FormatError(path, "targets", "expected a list")
    timing = d.get("timing_s") or {}
    warnings = d.get("warnings") or []
    if not isinstance(timing, dict) or not isinstance(warnings, list):
        raise FormatError(path, "timing_s" if not isinstance(timing, dict) else "warnings",
                          "expected an object (timing_s) and a list (warnings)")
    names = [t.get("name") if isinstance(t, dict) else None for t in targets]
    dup = sorted({n for n in names if n is not None and names.count(n) > 1})
    if dup:
        raise FormatError(path, "targets", f"target names must be unique; repeated: {dup}")
    check_cov_frame(d, path, COV_FRAME)
    check_cov_frame(d, path, COV_M2_FRAME, "cov_m2_frame")
    known = {"schema", "robot", "T_flange_probe", "T_base_ct", "cov_T_base_ct", "cov_frame", "cov_m2_frame", "tumor",
             "targets", "registration", "timing_s", "warnings", "start_joints_rad", "registration_converged",
             "return_transit_joints_rad", "return_min_clearance_m"}
    lifts = d.get("return_transit_joints_rad", [])
    # the arm moves through them: as strict as the targets' transits
    if not isinstance(lifts, list) or None in lifts:
        raise FormatError(path, "return_transit_joints_rad", f"expected a list of joint vectors, got {lifts!r}")
    # absent: a plan from before the field (taken as converged); present, it must say which
    conv = d.get("registration_converged")
    if "registration_converged" in d and not isinstance(conv, bool):
        raise FormatError(path, "registration_converged", f"expected true or false, got {conv!r}")
    return Plan(
        T_flange_probe=as_pose(get(d, "T_flange_probe", path), path, "T_flange_probe"),
        T_base_ct=as_pose(get(d, "T_base_ct", path), path, "T_base_ct"),
        cov_T_base_ct=_cov(get(d, "cov_T_base_ct", path), path, "cov_T_base_ct", 6),
        tumor=None if tumor is None else Tumor(as_vector(get(tumor, "base_m", path, "tumor."), path, "tumor.base_m", 3),
                                               _cov(get(tumor, "cov_m2", path, "tumor."), path, "tumor.cov_m2", 3)),
        targets=[_target(t, path, i) for i, t in enumerate(targets)],
        registration=RegistrationQuality(
            as_float(get(reg, "fitness", path, "registration."), path, "registration.fitness", lo=0.0, hi=1.0),
            as_float(get(reg, "rmse_m", path, "registration."), path, "registration.rmse_m", lo=0.0, hi=1.0)),
        timing_s={str(k): float(v) for k, v in timing.items() if isinstance(v, (int, float))},
        warnings=[str(w) for w in warnings],
        robot=str(d.get("robot", "RM65-6F")),
        start_joints_rad=_joints(d.get("start_joints_rad"), path, "start_joints_rad"),
        registration_converged=conv,
        return_transit_joints_rad=[_joints(q, path, f"return_transit_joints_rad[{k}]") for k, q in enumerate(lifts)],
        return_min_clearance_m=_opt_float(d, "return_min_clearance_m", path),
        extra={k: v for k, v in d.items() if k not in known},
    )
