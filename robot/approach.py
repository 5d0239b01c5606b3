"""Approach and contact: a stand-off pose out along the normal, a straight descent, safe transits.

The probe comes down its own axis: the approach pose is the contact pose moved `standoff_m`
back along the probe axis (out along the skin normal), with the same orientation. Every
intermediate pose of the straight descent is solved in closed form on the branch that continues
the contact configuration, and must stay inside the joint margins, move the joints smoothly and
keep the clearance; the arm's controller then executes it as one linear move. Joint-space moves
between targets (transits) are checked the same way along the joint-space line the controller
follows.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .analytic_ik import ik_all
from .collision import capsule_segments
from .ik import ProbeIK


@dataclass
class ApproachResult:
    ok: bool
    T_base_probe_approach: np.ndarray
    q_approach: np.ndarray
    descent_q: np.ndarray            # (K,6) from the approach down to the contact
    min_clearance_m: float           # over the descent, contact excluded (the tip touches there)
    message: str


def clearance_at(ik: ProbeIK, q: np.ndarray) -> float:
    segs = capsule_segments(ik.model, ik.collision, q, ik.T_flange_probe)
    return float(ik.scene.capsule_clearances(segs, ik.radii).min())


def clearances_at(ik: ProbeIK, Q: np.ndarray) -> np.ndarray:
    """Smallest exact clearance of each configuration Q (K,6), in one batched check."""
    return ik.scene.capsule_clearances(ik.segments_batch(np.atleast_2d(Q)), ik.radii).min(axis=1)


def plan_approach(ik: ProbeIK, q_contact: np.ndarray, T_base_probe: np.ndarray, standoff_m: float = 0.03,
                  step_m: float = 0.002, max_joint_step_rad: float = np.radians(3.0)) -> ApproachResult:
    q_contact = np.asarray(q_contact, dtype=float)
    T_c = np.asarray(T_base_probe, dtype=float)
    z = T_c[:3, 2]
    n = max(2, int(np.ceil(standoff_m / step_m)) + 1)
    heights = np.linspace(0.0, standoff_m, n)[1:]
    # Every pose of the descent at once: one closed-form call, then one batched clearance check.
    T_all = np.broadcast_to(T_c, (len(heights), 4, 4)).copy()
    T_all[:, :3, 3] = T_c[:3, 3] - heights[:, None] * z
    Q_all, valid_all = ik_all(ik.model, T_all @ ik.T_probe_flange)
    qs = [q_contact]
    fail = None                      # (T, q, message) of the first joint-space failure
    for i, s in enumerate(heights):
        Q = Q_all[i] + 2 * np.pi * np.round((qs[-1] - Q_all[i]) / (2 * np.pi))
        jump = np.max(np.abs(Q - qs[-1]), axis=1) + np.where(valid_all[i], 0.0, np.inf)
        k = int(np.argmin(jump))
        q = Q[k]
        where = f"{s * 1e3:.0f} mm above the contact"
        if not np.isfinite(jump[k]) or jump[k] > max_joint_step_rad:
            fail = (T_all[i], qs[-1], f"the straight descent is not continuously reachable ({where})")
            break
        if np.any(q < ik.lbx) or np.any(q > ik.ubx):
            fail = (T_all[i], q, f"the straight descent leaves the joint-limit margins ({where})")
            break
        qs.append(q)
    steps = np.array(qs[1:])
    clr = clearances_at(ik, steps) if len(steps) else np.zeros(0)
    low = np.nonzero(clr < ik.margin_m)[0]
    if len(low):                     # the first step (from the contact up) too close to the body
        i = int(low[0])
        where = f"{heights[i] * 1e3:.0f} mm above the contact"
        return ApproachResult(False, T_all[i], steps[i], np.array(qs[: i + 1][::-1]), float(clr[: i + 1].min()),
                              f"the straight descent comes within {clr[i] * 1e3:.1f} mm of the body or couch ({where})")
    min_clr = float(clr.min()) if len(clr) else np.inf
    if fail is not None:
        T, q, msg = fail
        return ApproachResult(False, T, q, np.array(qs[::-1]), min_clr, msg)
    return ApproachResult(True, T_all[-1], qs[-1], np.array(qs[::-1]), min_clr, "ok")


def joint_path_clearance(ik: ProbeIK, q_a: np.ndarray, q_b: np.ndarray, step_rad: float = np.radians(2.0)) -> float:
    """Smallest clearance along the joint-space line q_a -> q_b (what `movej` follows).

    Measured against the down-sampled scene and reduced by the IK's sampling allowance, so it
    errs on the safe side; the exact distance is taken at the closest sample.
    """
    q_a, q_b = np.asarray(q_a, dtype=float), np.asarray(q_b, dtype=float)
    n = max(2, int(np.ceil(np.max(np.abs(q_b - q_a)) / step_rad)) + 1)
    Q = q_a + np.linspace(0.0, 1.0, n)[:, None] * (q_b - q_a)
    clr = ik.scene.quick_distances(ik.segments_batch(Q)) - ik.radii[None, :]
    worst = int(np.argmin(clr.min(axis=1)))
    return float(min(clr.min() - ik.config.allowance_m, clearance_at(ik, Q[worst])))
