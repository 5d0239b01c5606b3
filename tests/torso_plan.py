"""The two-marker plan on the demo torso that the arm tests plan, gate and move, and its scene file."""

from pathlib import Path

import numpy as np

from ugrt.robot.demo_scene import TorsoOnCouch
from ugrt.robot.kinematics import default_probe_tool
from ugrt.robot.plan import Plan, PlanTarget, RegistrationQuality, Tumor

BODY = TorsoOnCouch()
TOOL = default_probe_tool().T_flange_tool


def two_marker_plan(sigma_m: float = 0.3e-3, **plan_fields) -> Plan:
    """Markers R1-1 (flat side) and R2-1 (towards the flank), each with a sigma_m isotropic 1-sigma."""
    targets = []
    for i, (phi, y) in enumerate([(0.15, 0.03), (0.4, -0.04)]):
        p, n = BODY.surface(phi, y)
        targets.append(PlanTarget(f"R{i + 1}-1", p, np.eye(3) * sigma_m ** 2, n, region=i + 1))
    return Plan(TOOL, np.eye(4), np.eye(6) * 1e-8, Tumor(np.array([-0.4, 0.0, -0.1]), np.eye(3) * 1e-6),
                targets, RegistrationQuality(0.92, 0.0008), **plan_fields)


def write_torso_ply(path: Path) -> Path:
    """The torso and couch as a PLY triangle mesh in the base frame (what `--scene` takes)."""
    import open3d as o3d
    V, F = BODY.mesh()
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(V), o3d.utility.Vector3iVector(F))
    o3d.io.write_triangle_mesh(str(path), mesh)
    return path
